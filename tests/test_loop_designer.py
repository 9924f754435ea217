"""The optimised shapers are designed in a worker process (piezo_hil.loop.designer)."""

from __future__ import annotations

import os

import pytest

from piezo_hil.errors import CommandError
from piezo_hil.loop import designer
from piezo_hil.numerics.shaping import shaper

WN, ZETA, LAG = 3092.0, 0.029, 0.395e-3


def _worker_pids() -> set[int]:
    pool = designer._pool
    assert pool is not None, "no worker was started"
    return {p.pid for p in pool._pool}


def test_robust_is_designed_in_a_niced_worker_and_equals_the_design_in_process():
    got = designer.design_shaper("robust", WN, ZETA, lag_s=LAG)
    pids = _worker_pids()
    assert os.getpid() not in pids
    assert all(os.getpriority(os.PRIO_PROCESS, pid) >= designer._WORKER_NICE for pid in pids)
    want = shaper("robust", WN, ZETA, lag_s=LAG)
    assert got.amplitudes == pytest.approx(want.amplitudes, abs=1e-12)
    assert got.times == pytest.approx(want.times, abs=1e-15)
    assert got.residual_percent == pytest.approx(want.residual_percent)


def test_a_failed_design_raises_the_workers_error_and_analytic_shapers_stay_in_process():
    with pytest.raises(Exception, match="omega_band_percent") as info:
        designer.design_shaper("robust", WN, ZETA, lag_s=LAG, omega_band_percent=80.0)
    assert not isinstance(info.value, CommandError)  # the numerics' own refusal, unchanged
    designer.shutdown()
    z = designer.design_shaper("zvd", WN, ZETA)
    assert designer._pool is None and z.amplitudes == pytest.approx(shaper("zvd", WN, ZETA).amplitudes)


def test_a_design_beyond_its_time_is_refused_and_the_next_gets_a_new_worker():
    designer.design_shaper("si", WN, ZETA)  # a worker, warm
    first = _worker_pids()
    with pytest.raises(CommandError, match=r"shaper 'robust': the design took longer than 0.05 s"):
        designer.design_shaper("robust", WN, ZETA, timeout_s=0.05, lag_s=LAG, omega_band_percent=50.0,
                               vibration_percent=0.1, zeta_band=[0.01, 10.0])
    assert designer._pool is None  # the busy worker was killed
    assert designer.design_shaper("si", WN, ZETA).name == "si"
    assert _worker_pids().isdisjoint(first)
