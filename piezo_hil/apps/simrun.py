"""A voltage sequence through a fresh simulated cantilever, block by block, as the daemon drives it."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["sim_response"]


def sim_response(volt: np.ndarray, sample_rate_hz: float, options: dict[str, Any] | None = None,
                 block: int = 2000) -> np.ndarray:
    """Deflection (um) the sim driver measures for ``volt`` (V) from rest.

    Parameters
    ----------
    volt : ndarray
        Voltage per sample (V).
    sample_rate_hz : float
        Sample rate (Hz).
    options : dict, optional
        The sim driver's options (``seed``, the truth's sections); loaded through the driver seam.
    block : int
        Samples per driver block.
    """
    from piezo_hil.edges.driver import load_driver  # the sim driver through the seam, as the daemon loads it

    drv = load_driver("sim", dict(options or {}))
    drv.open(sample_rate_hz, block)
    y = np.empty(len(volt))
    try:
        for k in range(0, len(volt), block):
            drv.write_block(k, np.ascontiguousarray(volt[k:k + block]))
            drv.read_block(k, y[k:k + block])
    finally:
        drv.close()
    return y
