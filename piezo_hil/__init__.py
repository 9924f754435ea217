"""piezo-hil: feed-forward compensation of a piezocantilever in a fixed-rate loop."""

__version__ = "0.1.0"

from piezo_hil import _moved

_moved.install()  # the module paths before the layers (piezo_hil.config, piezo_hil.daemon, ...) keep working
