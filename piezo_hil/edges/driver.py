"""The driver seam: one small Protocol every I/O backend implements.

A driver moves blocks of samples between the loop and the rig. The loop owns
timing; a driver with its own sample clock (``self_clocked = True``, e.g. a DAQ
board) blocks in :meth:`Driver.read_block` until the block's samples exist, and
the loop is paced by it. A driver without one (the simulated cantilever) is
paced by the loop's software clock, or runs as fast as possible (``--no-pace``).

Sample convention per block of ``n`` samples starting at sample ``k``:
``write_block(k, voltage_v)`` hands the actuator voltages for samples
``k .. k+n-1`` to the rig, then ``read_block(k, out)`` fills ``out`` with the
deflection measured at those same samples (um). Voltages are the actuator
voltage ``U`` (after the amplifier's nominal gain), so the compensation never
knows about DAC scaling; a board driver converts.

Drivers are found by name through the ``piezo_hil.drivers`` entry-point group;
each entry point is a factory ``create(options: dict) -> Driver`` that
validates its own options (raising :class:`~piezo_hil.errors.ConfigError`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from piezo_hil.errors import ConfigError

__all__ = ["Driver", "DriverHealth", "load_driver", "available_drivers", "ENTRY_POINT_GROUP"]

ENTRY_POINT_GROUP = "piezo_hil.drivers"


@dataclass(frozen=True)
class DriverHealth:
    """A driver's view of itself, polled by the loop a few times a second.

    Attributes
    ----------
    ok : bool
        False when the driver knows it cannot continue (the loop faults).
    message : str
        Human-readable cause when not ok, or a short state description.
    details : dict
        Driver-specific counters (e.g. ``{"late_blocks": 0}``), published in status.
    """

    ok: bool = True
    message: str = ""
    details: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Driver(Protocol):
    """Block I/O between the loop and a rig (real, remote or simulated).

    Errors are reported by raising :class:`~piezo_hil.errors.DriverError`.
    """

    name: str
    self_clocked: bool

    def open(self, sample_rate_hz: float, block_size: int) -> None:
        """Prepare the I/O at this sample rate and block size (samples)."""

    def close(self) -> None:
        """Release the hardware; the output must be left at 0 V."""

    def write_block(self, first_sample: int, voltage_v: np.ndarray) -> None:
        """Output one block of actuator voltages (float64, shape ``(n,)``)."""

    def read_block(self, first_sample: int, out: np.ndarray) -> None:
        """Fill ``out`` (float64, shape ``(n,)``) with the measured deflection in um.

        A sample the sensor could not measure is ``nan``.
        """

    def health(self) -> DriverHealth:
        """Current health; cheap, called between blocks."""


def available_drivers() -> dict[str, Callable[[dict], Driver]]:
    """Driver factories registered in the ``piezo_hil.drivers`` entry-point group."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}  # type: ignore[misc]


def load_driver(name: str, options: dict | None = None) -> Driver:
    """Create the driver registered as ``name`` with its ``options``.

    Raises
    ------
    ConfigError
        If no driver of that name is registered, or its options are invalid.
    """
    eps = available_drivers()
    if name not in eps:
        raise ConfigError(
            f"driver.name: unknown driver {name!r}; registered drivers are {sorted(eps)} "
            f"(entry-point group {ENTRY_POINT_GROUP!r})"
        )
    factory = eps[name].load()  # type: ignore[attr-defined]
    return factory(dict(options or {}))
