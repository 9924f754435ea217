"""Tests for piezo_hil.stages.shaper: kernel and stage."""

import numpy as np
import pytest

from piezo_hil.errors import ModelError
from piezo_hil.numerics.shaping import Shaper
from piezo_hil.numerics.shaping import discretize_shaper
from piezo_hil.numerics.shaping import shaper
from piezo_hil.stages import ShaperStage
from piezo_hil.stages.shaper import _shaper_kernel_py, shaper_kernel

WN, ZETA, FS = 3092.0, 0.029, 20_000.0


def _taps(stage):
    h = np.zeros(stage.delays[-1] + 1)
    h[stage.delays] = stage.weights
    return h


def _signal(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=n)) + 3.0 * np.sin(np.arange(n) * 0.01)


@pytest.mark.parametrize("name", ["zv", "zvd", "zvdd", "ei", "3hump_ei"])
def test_block_equals_per_sample_and_convolution(name):
    x = _signal(3000)
    block = ShaperStage(shaper(name, WN, ZETA), FS)
    single = ShaperStage(shaper(name, WN, ZETA), FS)
    out_block = np.empty_like(x)
    block.process(x, out_block)
    out_single = np.empty_like(x)
    one = np.empty(1)
    for i in range(x.size):
        single.process(x[i : i + 1], one)
        out_single[i] = one[0]
    np.testing.assert_array_equal(out_block, out_single)
    reference = np.convolve(x, _taps(block))[: x.size]
    np.testing.assert_allclose(out_block, reference, rtol=0, atol=1e-12 * np.max(np.abs(x)))
    np.testing.assert_array_equal(block.state, single.state)


def test_20_sample_blocks_equal_one_block():
    x = _signal(4000, seed=1)
    a = ShaperStage(shaper("zvd", WN, ZETA), FS, history=128)  # ring wraps many times
    b = ShaperStage(shaper("zvd", WN, ZETA), FS, history=128)
    out_a = np.empty_like(x)
    a.process(x, out_a)
    out_b = np.empty_like(x)
    chunk = np.empty(20)
    for start in range(0, x.size, 20):
        b.process(x[start : start + 20], chunk)
        out_b[start : start + 20] = chunk
    np.testing.assert_array_equal(out_a, out_b)


def test_python_kernel_equals_jitted_kernel():
    delays, weights = discretize_shaper(shaper("zvdd", WN, ZETA), FS)
    x = _signal(500, seed=2)
    results = []
    for kernel in (_shaper_kernel_py, shaper_kernel):
        ring = np.zeros(100)
        pos = np.zeros(1, dtype=np.int64)
        out = np.empty_like(x)
        kernel(x, delays, weights, ring, pos, out)
        results.append((out, ring, pos[0]))
    np.testing.assert_allclose(results[0][0], results[1][0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(results[0][1], results[1][1])
    assert results[0][2] == results[1][2] == 500 % 100  # first write goes to index 1


def test_kernel_output_may_alias_input():
    stage = ShaperStage(shaper("zv", WN, ZETA), FS)
    x = _signal(300, seed=3)
    expected = np.convolve(x, _taps(stage))[: x.size]
    buf = x.copy()
    stage.process(buf, buf)
    np.testing.assert_allclose(buf, expected, atol=1e-12 * np.max(np.abs(x)))


def test_step_through_zvd_is_a_staircase():
    s = shaper("zvd", WN, ZETA)
    stage = ShaperStage(s, FS, method="nearest")
    x = np.full(100, 15.0)  # um
    out = np.empty_like(x)
    stage.process(x, out)
    d = stage.delays  # three steps: 0, round(T_d fs), round(2 T_d fs) = 0, 20, 41
    np.testing.assert_array_equal(d, np.rint(np.array(s.times) * FS).astype(int))
    levels = 15.0 * np.cumsum(s.amplitudes)
    np.testing.assert_allclose(out[: d[1]], levels[0], rtol=1e-14)
    np.testing.assert_allclose(out[d[1] : d[2]], levels[1], rtol=1e-14)
    np.testing.assert_allclose(out[d[2] :], 15.0, rtol=1e-14)
    # With the exact (default) split the staircase has the same plateaus, each step split
    # over two samples.
    exact = ShaperStage(s, FS)
    exact.process(x, out)
    dd = exact.delays
    assert len(dd) == 5 and list(dd[[1, 3]]) == [20, 40]
    plateaus = [out[0], out[dd[2] + 2], out[-1]]
    assert np.all(np.diff(out) >= -1e-12), "monotone staircase"
    assert len(np.unique(np.round(out, 9))) == len(dd)
    assert plateaus[-1] == pytest.approx(15.0, abs=1e-12)


def test_reset_gives_bumpless_start_at_setpoint():
    stage = ShaperStage(shaper("zvdd", WN, ZETA), FS)
    stage.reset(12.5)
    x = np.full(40, 12.5)
    out = np.empty_like(x)
    stage.process(x, out)
    np.testing.assert_allclose(out, 12.5, rtol=1e-14)
    np.testing.assert_array_equal(stage.state, 12.5)
    stage.reset()
    stage.process(np.zeros(5), out[:5])
    np.testing.assert_array_equal(out[:5], 0.0)
    with pytest.raises(ModelError, match="reset value = nan must be finite"):
        stage.reset(float("nan"))


def test_with_shaper_is_bumpless_after_constant_input():
    stage = ShaperStage(shaper("zv", WN, ZETA), FS)
    x = np.concatenate((np.zeros(10), np.full(200, 7.0)))
    out = np.empty_like(x)
    stage.process(x, out)
    assert out[-1] == pytest.approx(7.0, abs=1e-12)
    for name in ("zvdd", "3hump_ei", "none"):
        new = stage.with_shaper(shaper(name, WN, ZETA))
        tail = np.empty(50)
        new.process(np.full(50, 7.0), tail)
        np.testing.assert_allclose(tail, 7.0, atol=1e-12)
        assert new.shaper.name == name
        assert new.sample_rate_hz == FS and new.method == stage.method
    np.testing.assert_array_equal(stage.state[-200:], 7.0)  # original unchanged


def test_with_shaper_keeps_history_of_varying_input():
    x = _signal(2000, seed=4)
    a = ShaperStage(shaper("zv", WN, ZETA), FS, history=256)
    first = np.empty(1200)
    a.process(x[:1200], first)
    b = a.with_shaper(shaper("zvdd", WN, ZETA))
    rest = np.empty(800)
    b.process(x[1200:], rest)
    fresh = ShaperStage(shaper("zvdd", WN, ZETA), FS, history=256)
    full = np.empty_like(x)
    fresh.process(x, full)
    np.testing.assert_allclose(rest, full[1200:], atol=1e-12 * np.max(np.abs(x)))


def test_with_shaper_grows_history_when_needed():
    stage = ShaperStage(shaper("zv", WN, ZETA), FS, history=32)
    stage.reset(2.0)
    new = stage.with_shaper(shaper("zvdd", WN, ZETA))  # needs 62 samples
    assert new.history > 61
    out = np.empty(10)
    new.process(np.full(10, 2.0), out)
    np.testing.assert_allclose(out, 2.0, atol=1e-13)


def test_properties_are_copies():
    stage = ShaperStage(shaper("zvd", WN, ZETA), FS, history=64)
    d = stage.delays
    d[0] = 99
    w = stage.weights
    w[:] = 0
    s = stage.state
    s[:] = 5.0
    assert stage.delays[0] == 0 and stage.weights.sum() == pytest.approx(1.0)
    assert np.all(stage.state == 0.0)
    assert stage.history == 64
    assert stage.delay_s == pytest.approx(stage.delays[-1] / FS)
    assert "zvd" in repr(stage)


def test_state_is_oldest_first():
    stage = ShaperStage(shaper("zv", WN, ZETA), FS, history=30)
    x = np.arange(1.0, 46.0)
    stage.process(x, np.empty_like(x))
    np.testing.assert_array_equal(stage.state, np.arange(16.0, 46.0))


def test_stage_errors():
    with pytest.raises(ModelError, match="history = 16 samples must exceed the largest delay 41"):
        ShaperStage(shaper("zvd", WN, ZETA), FS, history=16)
    with pytest.raises(ModelError, match="history = 2.5 must be an integer"):
        ShaperStage(shaper("zv", WN, ZETA), FS, history=2.5)
    with pytest.raises(ModelError, match="sample_rate_hz = 0.0 Hz must be a finite value > 0"):
        ShaperStage(shaper("zv", WN, ZETA), 0.0)
    with pytest.raises(ModelError, match="method = 'spline'"):
        ShaperStage(shaper("zv", WN, ZETA), FS, method="spline")
    with pytest.raises(ModelError, match="shaper must be a Shaper, got str"):
        ShaperStage("zv", FS)
    with pytest.raises(ModelError, match="needs the design mode"):
        ShaperStage(Shaper("x", (0.5, 0.5), (0.0, 1e-3)), FS)
    stage = ShaperStage(Shaper("x", (0.5, 0.5), (0.0, 1e-3)), FS, method="linear")
    with pytest.raises(ModelError, match="new_shaper must be a Shaper"):
        stage.with_shaper(None)


# ----------------------------------------------------------------------------- every index inside the ring (issue 9)


@pytest.mark.parametrize("omega", [1e-300, 1e-15, 1e-9])
def test_overflowing_delays_are_refused_before_any_cast(omega):
    """On main, omega_n = 1e-300 gave delays of INT64_MIN that passed the history check."""
    s = shaper("zvd", omega, ZETA)
    for method in ("vector", "linear", "nearest"):
        with pytest.raises(ModelError, match=r"shaper 'zvd': duration .* samples at 20000.0 Hz, more than 16777216"):
            discretize_shaper(s, FS, method)
        with pytest.raises(ModelError, match=r"more than 16777216 samples"):
            ShaperStage(s, FS, method=method)


def test_a_shaper_lasting_longer_than_its_ring_is_refused():
    s = shaper("zvd", 0.001, ZETA)  # 6,283 s: 125 million samples, a 1 GB ring on main
    with pytest.raises(ModelError, match="more than 16777216 samples"):
        ShaperStage(s, FS, history=4096)
    with pytest.raises(ModelError, match="more than 16777216 samples"):
        ShaperStage(shaper("zv", WN, ZETA), FS).with_shaper(s)
    with pytest.raises(ModelError, match=r"history = 4194305 samples is outside \[1, 4194304\]"):
        ShaperStage(shaper("zv", WN, ZETA), FS, history=(1 << 22) + 1)
    with pytest.raises(ModelError, match=r"history = 0 samples is outside"):
        ShaperStage(shaper("none", WN, ZETA), FS, history=0)


def test_taps_the_kernel_could_not_index_are_refused(monkeypatch):
    import piezo_hil.stages.shaper as mod

    bad = [
        (np.array([0, -5], np.int64), np.array([0.5, 0.5]), r"delays \[0, -5\] must be >= 0 and strictly increasing"),
        (np.array([-9223372036854775808], np.int64), np.array([1.0]), "must be >= 0"),
        (np.array([0, 3, 3], np.int64), np.array([0.3, 0.3, 0.4]), "strictly increasing"),
        (np.array([0, 64], np.int64), np.array([0.5, 0.5]), "history = 64 samples must exceed the largest delay 64"),
        (np.array([0, 1], np.int64), np.array([0.5, np.nan]), "weights .* must be finite"),
        (np.array([0.0, 1.0]), np.array([0.5, 0.5]), "int64 / float64 arrays"),
    ]
    for delays, weights, match in bad:
        monkeypatch.setattr(mod, "discretize_shaper", lambda *a, d=delays, w=weights: (d, w))
        with pytest.raises(ModelError, match=match):
            ShaperStage(shaper("zv", WN, ZETA), FS, history=64)


@pytest.mark.parametrize("name", ["none", "zv", "zvd", "zvdd", "mzv", "ei", "2hump_ei", "3hump_ei"])
@pytest.mark.parametrize("ratio", [0.25, 1.0, 4.0])
def test_every_tap_of_every_bounded_design_is_inside_the_ring(name, ratio):
    stage = ShaperStage(shaper(name, WN * ratio, ZETA), FS, history=327)  # the loop's default history
    d = stage.delays
    assert d[0] == 0 and np.all(np.diff(d) > 0) and d[-1] < stage.history
    x = _signal(1000)
    out = np.empty_like(x)
    stage.process(x, out)
    assert np.all(np.isfinite(out))


def test_take_history_copies_in_place_and_switches_bumplessly():
    a = ShaperStage(shaper("zv", WN, ZETA), FS, history=128)
    x = _signal(300, seed=5)
    a.process(x, np.empty_like(x))
    b = ShaperStage(shaper("zvdd", WN, ZETA), FS, history=128)
    ring = b.kernel_args[1]
    b.take_history(a)
    assert b.kernel_args[1] is ring, "the arrays the fused kernel holds are kept"
    np.testing.assert_array_equal(b.state, a.state)
    np.testing.assert_array_equal(b.state, a.with_shaper(shaper("zvdd", WN, ZETA)).state)
    c = ShaperStage(shaper("zvdd", WN, ZETA), FS, history=64)  # another length: the newest inputs that fit
    c.take_history(a)
    np.testing.assert_array_equal(c.state, a.state[-64:])
