"""Optimised shaper designs in a worker process, so that no command can starve the loop.

``robust`` and ``si`` are designed by linear programming: 0.3 s for the default options, but a
client may ask for a band that takes seconds (``omega_band_percent = 50`` with a wide
``zeta_band`` and ``vibration_percent = 0.1``: 7.6 s and 11 s of CPU on two cores). Run on the
command's thread, that design held the GIL and both CPUs long enough for a paced loop to fall
24 ms behind, past its overrun buffer: one well-formed command faulted the rig.

Here they run in one long-lived worker process (``spawn``: the daemon has Zenoh threads, so it
is never forked), at nice 19 and with one BLAS/OpenMP thread, so the loop's thread keeps its CPU;
a design that takes longer than ``timeout_s`` is refused and its worker killed (the next design
starts a new one). The worker keeps its designs memoised, so the same model and options cost
one round trip. The analytic shapers (and the EI family, tens of ms) are designed in the calling
thread as before.
"""

from __future__ import annotations

import atexit
import logging
import multiprocessing
import os
import threading
from typing import Any

from piezo_hil.errors import CommandError
from piezo_hil.numerics.shaping import shaper

__all__ = ["OPTIMISED", "design_shaper", "shutdown"]

OPTIMISED = frozenset({"robust", "si"})
"""The shapers designed in the worker process."""

TIMEOUT_S = 30.0
"""Longest a design may take before it is refused (s)."""

_WORKER_NICE = 19
_ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
_log = logging.getLogger("piezo_hil.loop")
_lock = threading.Lock()
_pool = None


def _init_worker() -> None:
    try:
        os.nice(_WORKER_NICE)
    except OSError:  # pragma: no cover - nice only ever lowers priority
        pass


def _new_pool():
    saved = {k: os.environ.get(k) for k in _ONE_THREAD}
    os.environ.update(_ONE_THREAD)  # the worker is started now, inheriting these
    try:
        pool = multiprocessing.get_context("spawn").Pool(1, initializer=_init_worker)
        atexit.unregister(shutdown)  # once: before the interpreter tears modules down (the pool's __del__ needs them)
        atexit.register(shutdown)
        return pool
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def shutdown() -> None:
    """Stop the worker process (a later design starts a new one)."""
    global _pool
    with _lock:
        pool, _pool = _pool, None
    if pool is not None:
        pool.terminate()
        pool.join()


def design_shaper(name: str, omega_n: float, zeta: float, timeout_s: float = TIMEOUT_S, **options: Any):
    """:func:`piezo_hil.numerics.shaping.shaper`, in the worker process for :data:`OPTIMISED` names.

    Parameters
    ----------
    name, omega_n, zeta, **options
        As :func:`~piezo_hil.numerics.shaping.shaper`.
    timeout_s : float
        Longest the design may take (s); the worker is then killed.

    Returns
    -------
    Shaper or DesignedShaper
        The design, as :func:`~piezo_hil.numerics.shaping.shaper` returns it.

    Raises
    ------
    CommandError
        The design took longer than ``timeout_s``.
    ModelError
        The design failed (as raised by the worker).
    """
    global _pool
    if name not in OPTIMISED:
        return shaper(name, omega_n, zeta, **options)
    with _lock:
        if _pool is None:
            _pool = _new_pool()
        pool = _pool
    job = pool.apply_async(shaper, (name, omega_n, zeta), options)
    try:
        return job.get(timeout_s)
    except multiprocessing.TimeoutError:
        _log.warning("shaper %r design took longer than %g s: worker stopped", name, timeout_s)
        shutdown()
        raise CommandError(f"shaper {name!r}: the design took longer than {timeout_s:g} s (options {options}); "
                           f"narrow omega_band_percent / zeta_band or raise vibration_percent") from None
