"""piezo-hil: feed-forward compensation of a piezocantilever in a fixed-rate loop."""

__version__ = "0.1.0"
