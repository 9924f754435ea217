"""Diagnostics through the standard :mod:`logging` module: one logger per layer.

=====================  =====================================================================
logger                 what logs to it
=====================  =====================================================================
``piezo_hil.service``  the daemon, its sink, the plant server, security, Zenoh sessions
``piezo_hil.loop``     the control loop (pacing, commands, runs, faults)
``piezo_hil.drivers``  the drivers in :mod:`drivers`
=====================  =====================================================================

Library code only takes a logger (``logging.getLogger(SERVICE)``) and logs; it never adds
a handler or sets a level. The command line (``piezo-hil serve`` and ``piezo-hil plant``,
``--log-level``) calls :func:`configure_logging` once, which writes ``piezo_hil.*`` records to
stderr; a lab routes them elsewhere (journald, a file) with its own handler instead.

What the daemon reports on ``status`` and records in runs does not go through logging.

Examples
--------
>>> import logging
>>> log = logging.getLogger(SERVICE)
>>> throttle = Throttle(interval_s=10.0)
>>> throttle.log(log, logging.WARNING, "reply failed: %s", "timeout")  # logged
True
>>> throttle.log(log, logging.WARNING, "reply failed: %s", "timeout")  # within 10 s: counted only
False
>>> throttle.suppressed
1
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from typing import IO

__all__ = ["SERVICE", "LOOP", "DRIVERS", "LEVELS", "FORMAT", "Throttle", "configure_logging"]

SERVICE = "piezo_hil.service"
"""Logger of the service layer: daemon, sink, plant server, security, Zenoh sessions."""
LOOP = "piezo_hil.loop"
"""Logger of the control loop."""
DRIVERS = "piezo_hil.drivers"
"""Logger of the drivers."""

LEVELS = ("debug", "info", "warning", "error", "critical")
"""The values of ``--log-level``."""
FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
"""Format of the stderr handler :func:`configure_logging` installs."""


class Throttle:
    """At most one record per ``interval_s`` for a message that could flood the log.

    The next record that passes says how many were suppressed since the last one.

    Parameters
    ----------
    interval_s : float
        Shortest time between two records passed on (s).
    """

    def __init__(self, interval_s: float = 5.0) -> None:
        self.interval_s = float(interval_s)
        self.suppressed = 0
        self._next = -float("inf")
        self._lock = threading.Lock()

    def log(self, logger: logging.Logger, level: int, msg: str, *args: object) -> bool:
        """Log ``msg % args`` at ``level`` unless one passed less than ``interval_s`` ago.

        Returns
        -------
        bool
            True if the record was passed to ``logger``, False if it was counted as suppressed
            (or ``logger`` does not log ``level``).
        """
        if not logger.isEnabledFor(level):
            return False
        now = time.monotonic()
        with self._lock:
            if now < self._next:
                self.suppressed += 1
                return False
            self._next = now + self.interval_s
            suppressed, self.suppressed = self.suppressed, 0
        if suppressed:
            msg += " (%d more like this suppressed)"
            args = (*args, suppressed)
        logger.log(level, msg, *args)
        return True


def configure_logging(level: str, stream: IO[str] | None = None) -> None:
    """Send ``piezo_hil.*`` records at ``level`` and above to ``stream`` (default stderr).

    Called by the command line entry point only, once per process.

    Raises
    ------
    ValueError
        If ``level`` is not one of :data:`LEVELS`.
    """
    if level not in LEVELS:
        raise ValueError(f"log level {level!r} is not one of {', '.join(LEVELS)}")
    handler = logging.StreamHandler(sys.stderr if stream is None else stream)
    handler.setFormatter(logging.Formatter(FORMAT))
    root = logging.getLogger("piezo_hil")
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    root.propagate = False
