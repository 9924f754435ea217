"""Tests of piezo_hil.stages.compensator and .tracker: the full chain against an independent direct model."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from piezo_hil.errors import ModelError
from piezo_hil.numerics.creep import CreepModel, creep_run
from piezo_hil.numerics.gpi import AsymmetricPIModel
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.stages.compensator import Compensator, _compensator_kernel_py, _transfer_kernel_py, compensator_kernel
from piezo_hil.stages.tracker import Tracker, _tracker_kernel_py, restore_kernel, save_kernel, tracker_kernel

FS = 20000.0
TAU = 3.954801e-4
PI = PIModel(np.arange(15) * 40.0 / 15, np.diff(np.cumsum(np.concatenate(
    ([0.25], np.random.default_rng(5).uniform(-0.01, 0.04, 14)))), prepend=0.0))
ASYM = {"quadratic": AsymmetricPIModel(PI, (0.0015,), (-20.0, 20.0)),
        "quartic": AsymmetricPIModel(PI, (-0.002, 3e-4, 1e-6), (-20.0, 20.0))}
CREEP = CreepModel(fractions=(0.02, 0.01), time_constants_s=(0.01, 0.5))
GAIN = 0.37


def _lag(u, tau, v0=0.0):
    """The amplifier lag, independently: v[k+1] = v[k] + b (u[k] - v[k]), returned from k + 1."""
    b = -np.expm1(-1.0 / (FS * tau))
    v, out = v0, np.empty_like(u)
    for k, uk in enumerate(u):
        v = v + b * (uk - v)
        out[k] = v
    return out


def _direct(u, hyst, creep, lag, z0=None):
    """The actuator's static model on the voltage sent (numerics only): lag, hysteresis, creep."""
    v = _lag(u, lag) if lag else u
    if isinstance(hyst, float):
        s = hyst * v
    else:
        s = hyst.run(v, z0)
    return creep_run(s, 1.0 / FS, creep) if creep else s


def _reference(n=6000, seed=1):
    t = np.arange(n) / FS
    x = 12.0 * np.sin(2 * np.pi * 7.0 * t) * np.exp(-t) + np.cumsum(np.random.default_rng(seed).normal(0, 0.05, n))
    return x


CASES = list(itertools.product(["gain", "pi", "quadratic", "quartic"], [None, CREEP], [None, TAU]))


def _hyst(name):
    return {"gain": GAIN, "pi": PI}.get(name) or ASYM[name]


@pytest.mark.parametrize("name, creep, lag", CASES)
def test_the_direct_model_after_the_compensator_gives_the_lag_models_output(name, creep, lag):
    """Composition: actuator(compensator(x)) = lag(x) (x itself without a lag), to 1e-9 um."""
    x = _reference()
    comp = Compensator(_hyst(name), FS, creep=creep, lag_s=lag)
    u = np.empty_like(x)
    comp.process(x, u)
    want = _lag(x, lag) if lag else x
    np.testing.assert_allclose(_direct(u, _hyst(name), creep, lag), want, rtol=0, atol=1e-9)
    # the tracker is that direct model (it has operators: not for the linear gain)
    tracker = Tracker(PI, FS, asymmetric=ASYM.get(name), creep=creep, lag_s=lag)
    if name != "gain":
        out = np.empty_like(u)
        tracker.process(u, out)
        np.testing.assert_allclose(out, want, rtol=0, atol=1e-9)
        assert tracker.output() == out[-1]


@pytest.mark.parametrize("name, creep, lag", CASES)
def test_the_transfer_makes_the_next_command_the_last_one_exactly(name, creep, lag):
    """Bumpless: matched to a tracker that has seen any voltage, the input returned gives u_last again."""
    rng = np.random.default_rng(7)
    volt = np.cumsum(rng.normal(0.0, 0.8, 3000))
    volt = 38.0 * volt / np.abs(volt).max()
    tracker = Tracker(PI, FS, asymmetric=ASYM.get(name), creep=creep, lag_s=lag)
    tracker.process(volt, np.empty_like(volt))
    comp = Compensator(_hyst(name), FS, creep=creep, lag_s=lag)
    for u_last in (volt[-1], volt[-1] + 0.3):
        x = comp.transfer(tracker, u_last)
        u = np.empty(1)
        comp.process(np.array([x]), u)
        assert abs(u[0] - u_last) < 1e-9, (u[0], u_last)


def test_the_papers_compensator_takes_over_from_a_full_tracker_exactly():
    tracker = Tracker(PI, FS, asymmetric=ASYM["quadratic"], creep=CREEP, lag_s=TAU)
    volt = 30.0 * np.sin(np.linspace(0.0, 9.0, 4000))
    tracker.process(volt, np.empty_like(volt))
    for comp in (Compensator(PI, FS), Compensator(GAIN, FS)):
        x = comp.transfer(tracker, volt[-1])
        u = np.empty(1)
        comp.process(np.array([x]), u)
        assert abs(u[0] - volt[-1]) < 1e-9


@pytest.mark.parametrize("name, creep, lag", [("quartic", CREEP, TAU), ("pi", None, TAU), ("gain", CREEP, None)])
def test_block_equals_sample_by_sample_and_numba_equals_python(name, creep, lag):
    x = _reference(1500)
    whole, single, py = (Compensator(_hyst(name), FS, creep=creep, lag_s=lag) for _ in range(3))
    a, b, c = np.empty_like(x), np.empty_like(x), np.empty_like(x)
    whole.process(x, a)
    for k in range(x.shape[0]):
        single.process(x[k:k + 1], b[k:k + 1])
    np.testing.assert_array_equal(a, b)
    _compensator_kernel_py(x, *py.kernel_args, c)
    np.testing.assert_allclose(a, c, rtol=0, atol=1e-12)
    tr = [Tracker(PI, FS, asymmetric=ASYM.get(name), creep=creep, lag_s=lag) for _ in range(3)]
    ta, tb, tc = np.empty_like(x), np.empty_like(x), np.empty_like(x)
    tr[0].process(a, ta)
    for k in range(x.shape[0]):
        tr[1].process(a[k:k + 1], tb[k:k + 1])
    np.testing.assert_array_equal(ta, tb)
    _tracker_kernel_py(a, *tr[2].kernel_args, tc)
    np.testing.assert_allclose(ta, tc, rtol=0, atol=1e-12)
    # the transfer, numba and Python
    t1, t2 = Compensator(_hyst(name), FS, creep=creep, lag_s=lag), Compensator(_hyst(name), FS, creep=creep, lag_s=lag)
    assert t1.transfer(tr[0], 3.0) == pytest.approx(_transfer_kernel_py(*t2.kernel_args, *tr[0].kernel_args, 3.0),
                                                    abs=1e-12)
    np.testing.assert_allclose(t1.kernel_args[0], t2.kernel_args[0], rtol=0, atol=1e-12)
    assert compensator_kernel is not None and tracker_kernel is not None


def test_save_and_restore_put_the_whole_tracker_back():
    tracker = Tracker(PI, FS, asymmetric=ASYM["quartic"], creep=CREEP, lag_s=TAU)
    tp, trhz = tracker.kernel_args
    tracker.process(np.linspace(0.0, 20.0, 100), np.empty(100))
    buf = np.empty(tracker.save_size)
    save_kernel(tp, trhz, buf)
    before = (tp.copy(), trhz.copy(), tracker.output())
    tracker.process(np.full(50, -10.0), np.empty(50))
    assert not np.array_equal(tp, before[0])
    restore_kernel(tp, trhz, buf)
    np.testing.assert_array_equal(tp, before[0])
    np.testing.assert_array_equal(trhz, before[1])
    assert tracker.output() == before[2]


def test_stage_names_and_bad_parts():
    assert Compensator(ASYM["quadratic"], FS, creep=CREEP, lag_s=TAU).stages == (
        "lag_model", "creep_inverse", "asymmetric_pi_inverse", "lag_inverse")
    assert Compensator(PI, FS).stages == ("pi_inverse",)
    assert Compensator(GAIN, FS, lag_s=TAU).stages == ("lag_model", "gain_inverse", "lag_inverse")
    with pytest.raises(ModelError, match=r"gain_um_per_v: must be finite and > 0, got -1.0"):
        Compensator(-1.0, FS)
    with pytest.raises(ModelError, match=r"hysteresis: expected a gain .* got str"):
        Compensator("pi", FS)
    other = PIModel(PI.thresholds, PI.weights * 1.2)
    with pytest.raises(ModelError, match="tracker asymmetric: expected an AsymmetricPIModel over the tracker's pi"):
        Tracker(other, FS, asymmetric=ASYM["quadratic"])
    with pytest.raises(ModelError, match=r"tracker: 3 operators, the compensator has 15"):
        Compensator(PI, FS).transfer(Tracker(PIModel([0.0, 1.0, 2.0], [0.3, 0.1, 0.1]), FS), 0.0)
