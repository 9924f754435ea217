"""piezo_hil.bluesky.settle: when a move is done, judged on analytic responses fed as telemetry blocks.

The second-order cases are the shipped rig's mode (``omega_n`` 3092 rad/s, ``zeta`` 0.029, the
model file's), unshaped, through the simulated sensor (5 nm Gaussian noise, 10 nm resolution):
the response and its envelope are analytic, the judgement is the watcher's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_hil.bluesky.settle import SettleCriterion, SettleWatcher
from piezo_hil.errors import ConfigError
from piezo_hil.flags import FLAG_ARMED

FS = 20_000.0
OMEGA, ZETA = 3092.0, 0.029


def _blocks(y: np.ndarray, first: int, n: int = 20, flags: int = FLAG_ARMED):
    for i in range(0, y.size, n):
        chunk = y[i:i + n].astype(np.float32)
        yield {"first_sample": first + i, "sample_rate_hz": FS, "deflection_um": chunk,
               "reference_um": np.zeros_like(chunk), "flags": np.full(chunk.size, flags, np.uint8)}


def _settle_sample(watcher: SettleWatcher, y: np.ndarray, first: int, lost: tuple[int, ...] = ()) -> int | None:
    """Feed ``y`` from sample ``first`` in 20-sample blocks (less those starting at ``lost``); where it settled."""
    for block in _blocks(y, first):
        if block["first_sample"] in lost:
            continue
        watcher.add(block)
        if watcher.settled():
            return watcher.settled_sample
    return None


def _second_order(t: np.ndarray, step_um: float) -> np.ndarray:
    """Step response of omega^2 / (s^2 + 2 zeta omega s + omega^2), scaled to ``step_um``."""
    wd = OMEGA * math.sqrt(1.0 - ZETA**2)
    decay = np.exp(-ZETA * OMEGA * t)
    return step_um * (1.0 - decay * (np.cos(wd * t) + ZETA / math.sqrt(1.0 - ZETA**2) * np.sin(wd * t)))


def _envelope(t: float, step_um: float) -> float:
    """Bound of the ringing |y - step| at ``t``."""
    return abs(step_um) * math.exp(-ZETA * OMEGA * t) / math.sqrt(1.0 - ZETA**2)


def _sensor(y: np.ndarray, seed: int) -> np.ndarray:
    noisy = y + np.random.default_rng(seed).normal(0.0, 0.005, y.size)
    return np.round(noisy / 0.01) * 0.01


@pytest.mark.parametrize("target", [5.0, -8.0, 15.0])
def test_a_second_order_step_completes_once_its_ringing_is_below_the_sensors_noise(target):
    """Unshaped, the mode rings for tens of ms; the move completes only once the analytic ringing left is
    within the sensor's noise and the model's accuracy, not at 2 or 3 % of the target."""
    crit = SettleCriterion()
    t = np.arange(int(0.3 * FS)) / FS
    exact = _second_order(t, target)
    w = SettleWatcher(0, target, 0.0, FS, crit)
    done = _settle_sample(w, _sensor(exact, 7), 0)
    assert done is not None, w.describe()
    t_done = done / FS
    static = crit.accuracy * abs(target) + crit.min_band_um
    # what is left of the ringing at completion: below the sensor's noise allowance
    assert _envelope(t_done, target) <= crit.noise_um, (t_done, _envelope(t_done, target))
    # and the analytic response, noise-free, stayed inside the band for the whole window before it
    window = (t > t_done - crit.window_s) & (t <= t_done)
    assert np.max(np.abs(exact[window] - target)) <= static + crit.noise_um
    # no later than the watcher can see it: one window after the envelope is inside, judged every window / 4
    noise_peak = 0.005 * 4.5 + 0.005
    t_inside = math.log(abs(target) / math.sqrt(1 - ZETA**2) / (static + crit.noise_um - noise_peak)) / (ZETA * OMEGA)
    assert t_done <= t_inside + crit.window_s + crit.window_s / 4 + 20 / FS, (t_done, t_inside)
    assert w.band_um == pytest.approx(static + crit.noise_um) and w.static_um == pytest.approx(static)


@pytest.mark.parametrize("rest_percent, settles", [(+0.1, True), (-0.1, True), (+0.4, False), (-0.4, False)])
def test_a_rig_resting_off_the_target_settles_only_within_the_models_accuracy(rest_percent, settles):
    """The full chain rests within about 0.1 % of a target; a rig resting 0.4 % off has not reached it
    (the default static band at 10 um is 0.1 % + 0.015 um, 0.25 %), though every sample is within 2 %
    of the step."""
    crit = SettleCriterion()
    target = 10.0
    t = np.arange(int(0.3 * FS)) / FS
    rests_at = target * (1.0 + rest_percent / 100.0)
    w = SettleWatcher(0, target, 0.0, FS, crit)
    done = _settle_sample(w, _sensor(_second_order(t, rests_at), 11), 0)
    assert (done is not None) == settles, (rest_percent, w.describe())
    if not settles:
        assert f"mean {rest_percent / 100 * target:+.2g} um" in w.describe(), w.describe()


def test_a_first_order_step_settles_a_window_after_its_band_time():
    """5 um step, y = 5 (1 - exp(-t/tau)), noise-free: inside the 0.1 um band from tau ln 50; settled a window later."""
    tau, window = 2e-3, 0.01
    crit = SettleCriterion(accuracy=0.0, min_band_um=0.05, noise_um=0.05, window_s=window)  # band 0.1 um
    k = np.arange(int(0.1 * FS))
    y = 5.0 * (1.0 - np.exp(-(k / FS) / tau))
    w = SettleWatcher(1000, 5.0, 0.0, FS, crit)
    done = _settle_sample(w, y, 1000)
    expected = 1000 + (tau * math.log(50.0) + window) * FS
    # judged every window / 4 (50 samples), rounded up to a 20-sample block
    assert done is not None and expected <= done <= expected + 50 + 20, (done, expected)
    assert w.band_um == pytest.approx(0.1)


def test_the_band_is_the_models_accuracy_plus_the_sensors_noise():
    crit = SettleCriterion(accuracy=0.001, min_band_um=0.015, noise_um=0.03)
    assert crit.static_um(5.0) == pytest.approx(0.02)       # 0.1 % of 5 um + 0.015 um
    assert crit.static_um(-15.0) == pytest.approx(0.03)
    assert crit.static_um(0.0) == pytest.approx(0.015)      # a 0 um target: the model's floor
    assert crit.band_um(-15.0) == pytest.approx(0.06)       # per sample: the noise on top


def test_a_zero_step_settles_inside_the_band_and_not_outside_it():
    crit = SettleCriterion(min_band_um=0.01, noise_um=0.04, window_s=0.005)
    rng = np.random.default_rng(3)
    inside = 2.0 + rng.uniform(-0.04, 0.04, 2000)
    assert _settle_sample(SettleWatcher(0, 2.0, 2.0, FS, crit), inside, 0) is not None
    outside = inside + 0.07 * np.sign(np.sin(np.arange(2000) * 2 * np.pi / 40))  # +-0.07 um square wave
    assert _settle_sample(SettleWatcher(0, 2.0, 2.0, FS, crit), outside, 0) is None


def test_invalid_or_lost_samples_restart_the_window_and_a_disarm_fails_the_move():
    crit = SettleCriterion(window_s=0.005)
    y = np.full(1000, 1.0)
    y[80] = np.nan  # sensor invalid at sample 80, before a window is complete: it starts again after it
    done = _settle_sample(SettleWatcher(0, 1.0, 1.0, FS, crit), y, 0)
    assert done is not None and done >= 81 + crit.window_s * FS - 1
    y[80] = 1.0
    assert _settle_sample(SettleWatcher(0, 1.0, 1.0, FS, crit), y, 0) < 81 + crit.window_s * FS - 1
    w = SettleWatcher(0, 1.0, 1.0, FS, crit)  # a lost block (samples 60..79) restarts it too
    done = _settle_sample(w, np.full(1000, 1.0), 0, lost=(60,))
    assert done is not None and done >= 80 + crit.window_s * FS - 1
    w = SettleWatcher(0, 1.0, 0.0, FS, crit)
    for block in _blocks(np.full(40, 0.5), 0, flags=0):
        w.add(block)
    assert w.failure is not None and "left the armed state at sample 0" in w.failure


def test_samples_before_the_step_are_not_judged():
    crit = SettleCriterion(window_s=0.005)
    w = SettleWatcher(400, 1.0, 0.0, FS, crit)
    for block in _blocks(np.full(400, 1.0), 0):  # in band, but before the step
        w.add(block)
    assert not w.settled() and w.samples == 0


@pytest.mark.parametrize("field, value, words", [("accuracy", 1.5, "outside [0, 1)"), ("accuracy", -0.1, "outside [0, 1)"),
                                                 ("noise_um", 0.0, "must be finite and > 0"),
                                                 ("window_s", 0.0, "must be finite and > 0"),
                                                 ("timeout_s", 0.001, "must exceed window_s")])
def test_a_bad_criterion_is_refused_naming_field_and_value(field, value, words):
    with pytest.raises(ConfigError, match=rf"{field} = {value!r}.*{words}".replace("(", r"\(").replace(")", r"\)")
                       .replace("[", r"\[")):
        SettleCriterion(**{field: value})
