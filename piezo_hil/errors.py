"""Domain exceptions, one per layer.

Numerics raise :class:`ModelError`; configuration and command validation at the
edges raise :class:`ConfigError` / :class:`CommandError`; drivers raise
:class:`DriverError`; the recorder raises :class:`RecordingError`. The service
layer translates them into replies and faults, so numerics never know who called.
"""

__all__ = ["PiezoHilError", "ModelError", "ConfigError", "CommandError", "DriverError", "RecordingError"]


class PiezoHilError(Exception):
    """Base of every error piezo-hil raises on purpose."""


class ModelError(PiezoHilError, ValueError):
    """An invalid model or numeric parameter (PI weights, shaper, dynamics)."""


class ConfigError(PiezoHilError, ValueError):
    """A configuration file or value that fails validation."""


class CommandError(PiezoHilError, ValueError):
    """A remote command that fails validation or cannot be executed now."""


class DriverError(PiezoHilError, RuntimeError):
    """An I/O driver failure (open, read, write, health)."""


class RecordingError(PiezoHilError, OSError):
    """A run file that cannot be written or read."""
