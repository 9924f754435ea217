"""settling_bound: the witness checked by an independent integrator, the bound's tightness by one
sample less, the classic shapers never beating it, and the bad arguments."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from piezo_hil.analysis.settling_bound import model_reach, plant_box, settling_bound
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.errors import ModelError
from piezo_hil.numerics.dynamics import SecondOrder
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.numerics.shaping import shaper
from piezo_hil.stages import ShaperStage

WN, ZETA, LAG = 3092.0, 0.029, 3.954801e-4
FS = 20_000.0
# a coarse box (the corners of omega_n and zeta, the lag +10 %) and a short horizon
BOX = plant_box(WN, ZETA, LAG, (0.9, 1.1), (0.5, 2.0), (1.1,))
SHORT = {"max_settle_s": 4e-3, "horizon_s": 3e-3}


def simulate(levels: np.ndarray, omega_n: float, zeta: float, lag_s: float, fs: float) -> np.ndarray:
    """``y`` at the samples of the staircase ``levels`` through ``D(s) / (lag s + 1)``: scipy's ZOH
    discretisation of its state space (lag output p, y, y') and dlsim (independent of lagged_step)."""
    w2 = omega_n ** 2
    a = np.array([[-1.0 / lag_s, 0.0, 0.0], [0.0, 0.0, 1.0], [w2, -w2, -2.0 * zeta * omega_n]])
    b = np.array([[1.0 / lag_s], [0.0], [0.0]])
    c = np.array([[0.0, 1.0, 0.0]])
    ad, bd, cd, dd, dt = signal.cont2discrete((a, b, c, np.zeros((1, 1))), 1.0 / fs, method="zoh")
    _, y, _ = signal.dlsim((ad, bd, cd, dd, dt), np.append(levels, levels[-1]))
    return np.ravel(y)  # y[k]: sample k, the step at sample 0


def settled_from(y: np.ndarray, band: float) -> int:
    outside = np.nonzero(np.abs(y - 1.0) > band)[0]
    return int(outside[-1]) + 1 if outside.size else 0


@pytest.fixture(scope="module")
def bound():
    return settling_bound(BOX, FS, overshoot_percent=1.0, input_range=(-0.2, 1.15), max_increment=0.5, **SHORT)


def test_witness_meets_every_constraint_on_every_corner_independently_simulated(bound):
    levels = np.cumsum(bound.increments)
    assert levels.size == bound.horizon_samples
    assert levels[-1] == pytest.approx(1.0, abs=1e-9)
    assert levels.min() >= -0.2 - 1e-9 and levels.max() <= 1.15 + 1e-9, levels
    assert np.max(np.abs(bound.increments)) <= 0.5 + 1e-9
    assert bound.peak == pytest.approx(np.max(np.abs(levels)), abs=1e-12)
    for w, z, t in BOX:
        y = simulate(levels, w, z, t, FS)[1:bound.horizon_samples + 1]
        assert y.max() <= 1.01 + 1e-7, (w, z, t, y.max())
        tail = y[bound.settle_samples - 1:]
        assert np.max(np.abs(tail - 1.0)) <= 0.02 + 1e-7, (w, z, t)


def test_one_sample_shorter_is_infeasible(bound):
    n = bound.settle_samples
    assert 10 < n < 80, n  # a 15 um step settles in a resonance period or two, not at once
    # the same samples checked (horizon_samples), settling one sample earlier: no input at all
    with pytest.raises(ModelError, match="no input settles within max_settle_s"):
        settling_bound(BOX, FS, overshoot_percent=1.0, input_range=(-0.2, 1.15), max_increment=0.5,
                       max_settle_s=(n - 1) / FS, horizon_s=(bound.horizon_samples - n + 1) / FS)


def test_a_looser_overshoot_or_signed_changes_settle_no_later(bound):
    looser = settling_bound(BOX, FS, overshoot_percent=2.0, input_range=(-0.2, 1.15), max_increment=0.5, **SHORT)
    positive = settling_bound(BOX, FS, overshoot_percent=1.0, input_range=(-0.2, 1.15), max_increment=0.5,
                              positive=True, **SHORT)
    assert looser.settle_samples <= bound.settle_samples <= positive.settle_samples
    assert np.all(positive.increments >= -1e-9)


@pytest.mark.parametrize("name", ["zv", "zvd"])
def test_zv_and_zvd_settle_no_earlier_than_the_nominal_bound(name):
    n = 400
    step = np.ones(n)
    levels = np.empty(n)
    ShaperStage(shaper(name, WN, ZETA), FS).process(step, levels)
    y = simulate(levels, WN, ZETA, LAG, FS)[:n]
    over = 100.0 * max(0.0, float(y.max()) - 1.0)
    own = settled_from(y, 0.02)
    nominal = settling_bound([(WN, ZETA, LAG)], FS, overshoot_percent=max(over, 0.0) + 1e-3, input_range=(0.0, 1.0),
                             max_settle_s=6e-3, horizon_s=(n - 1) / FS - 6e-3)
    assert own >= nominal.settle_samples, (name, own, nominal.settle_samples)
    assert own > 0.5 * shaper(name, WN, ZETA).duration * FS  # the shaper's settling was really measured


def test_model_reach_of_a_two_operator_model():
    # y = z0 + 0.5 z1 (play operators r = 0, 10): from rest up to 20 V z = (20, 10): 25 um; down to
    # -20 V z = (-20, -10): -25 um; both operators moving: slope 1.5 um/V
    model = CompensationModel(PIModel([0.0, 10.0], [1.0, 0.5]), SecondOrder(WN, ZETA), (-20.0, 20.0), (-25.0, 25.0),
                              1.0)
    got = model_reach(model, -20.0, 20.0)
    assert got.low_um == pytest.approx(-25.0, abs=1e-9)
    assert got.high_um == pytest.approx(25.0, abs=1e-9)
    assert got.slope_um_per_v == pytest.approx(1.5, rel=1e-6)


@pytest.mark.parametrize("kwargs, match", [
    ({"plants": []}, "plants is empty"),
    ({"plants": [(WN, 1.5, LAG)]}, r"zeta = 1.5 must satisfy 0 < zeta <= 0.999"),
    ({"sample_rate_hz": 0.0}, r"sample_rate_hz = 0.0 must satisfy 0 < sample_rate_hz"),
    ({"overshoot_percent": -1.0}, r"overshoot_percent = -1.0 must satisfy 0 < overshoot_percent <= 100"),
    ({"band_percent": math.nan}, r"band_percent = nan must satisfy"),
    ({"input_range": (0.5, 2.0)}, r"input_range = \(0.5, 2.0\) must contain \[0, 1\]"),
    ({"max_increment": 0.0}, r"max_increment = 0.0 must satisfy 0 < max_increment"),
    ({"max_settle_s": 1e-4, "horizon_s": 1e-3}, r"no input settles within max_settle_s = 0.0001 s"),
    ({"sample_rate_hz": 1e6}, r"samples is above 4000"),
])
def test_bad_arguments_name_the_field_the_value_and_the_bound(kwargs, match):
    args = {"plants": BOX, "sample_rate_hz": FS, **kwargs}
    with pytest.raises(ModelError, match=match):
        settling_bound(args.pop("plants"), args.pop("sample_rate_hz"), **args)


def test_model_reach_refuses_a_range_without_zero():
    with pytest.raises(ModelError, match=r"\[v_min, v_max\] = \[5.0, 10.0\] V must be finite, contain 0 V"):
        model_reach(None, 5.0, 10.0)
