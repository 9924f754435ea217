"""The loop's compensation chains (piezo_hil.loop.compensation) on the simulated cantilever.

A truth with the shipped asymmetry and ten times its creep, a model identified from a sweep of
it (asymmetric PI) with the creep and the lag set to the truth's: the full chain ends a 15 um
step where it was asked to go, the paper's chain does not; switching between them while armed
is bumpless; the limiter holds with the lag inverse's gain; a non-finite parameter faults.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.sim import create as create_sim
from piezo_hil.edges import telemetry as T
from piezo_hil.edges.commands import parse_command
from piezo_hil.errors import CommandError, ConfigError
from piezo_hil.edges.modelfile import CompensationModel, load_model
from piezo_hil.numerics.creep import CreepModel
from piezo_hil.numerics.gpi import identify_asymmetric_pi
from piezo_hil.paths import config_path
from tests.test_loop import FS, assert_within_limits, make_loop, running, send

TRUTH_LAG_S = 3.954801e-4  # configs/sim_cantilever.toml
CREEP_10X = {"fractions": [0.01, 0.01], "time_constants_s": [1.0, 20.0]}
RELAXED = {"watchdog": {"io_timeout_ms": 30_000.0}}  # unpaced, on a loaded test machine: no watchdog faults


def _loop(config: dict, **kwargs):
    return make_loop({**RELAXED, **config}, **kwargs)


def _truth(quadratic: float) -> dict:
    return {"hysteresis": {"quadratic_per_um": quadratic}, "creep": CREEP_10X}


def _model_for(quadratic: float) -> CompensationModel:
    """Identify the asymmetric PI from a +-40 V 1 Hz sweep of the truth (creep off for the sweep), set the rest."""
    t = np.arange(int(2.25 * FS)) / FS
    u = 40.0 * np.sin(2 * np.pi * t)
    drv = create_sim({"hysteresis": {"quadratic_per_um": quadratic}, "creep": {"enabled": False}, "seed": 3})
    drv.open(FS, u.shape[0])
    drv.write_block(0, u)
    y = np.empty_like(u)
    drv.read_block(0, y)
    asym = identify_asymmetric_pi(u[::10], y[::10])
    shipped = load_model(config_path("model_sim.json"))
    return CompensationModel(pi=asym.pi, dynamics=shipped.dynamics, input_range_v=(-40.0, 40.0),
                             output_range_um=(float(y.min()), float(y.max())),
                             gain_um_per_v=float(np.ptp(y) / np.ptp(u)), provenance={"tool": "tests"},
                             amplifier_lag_s=TRUTH_LAG_S, asymmetric=asym, creep=CreepModel(**CREEP_10X))


@pytest.fixture(scope="module")
def shipped_asymmetry_model() -> CompensationModel:
    return _model_for(0.0015)


def _step_error_percent(model, truth, chain, target=15.0, hold_s=2.0):
    loop, sink = _loop({"compensation": {"chain": chain, "shaper": "zvd"}}, model=model, driver=create_sim(truth))
    n = int(hold_s * FS)
    with running(loop):
        send(loop, {"type": "arm"})
        k0 = send(loop, {"type": "step", "target_um": target})["sample"]
        sink.wait_for_sample(k0 + n)
    sig = sink.signals()
    i0 = int(np.searchsorted(sig["sample"], k0))
    assert_within_limits(sig)
    final = float(np.mean(sig["deflection_um"][i0 + n - 2000:i0 + n]))
    return 100.0 * (final - target) / target


def test_the_full_chain_ends_a_step_within_half_a_percent_where_the_papers_ends_two_off(shipped_asymmetry_model):
    truth = _truth(0.0015)
    full = _step_error_percent(shipped_asymmetry_model, truth, "full")
    paper = _step_error_percent(shipped_asymmetry_model, truth, "paper")
    assert abs(full) < 0.5, f"full chain: {full:+.3f} % of the 15 um step"
    assert paper > 1.5, f"paper chain: {paper:+.3f} % (asymmetry and creep left uncompensated)"


def test_the_full_chain_holds_on_seven_times_the_asymmetry():
    model = _model_for(0.0105)
    full = _step_error_percent(model, _truth(0.0105), "full")
    assert abs(full) < 0.5, f"full chain: {full:+.3f} %"


def test_switching_paper_and_full_while_moving_is_bumpless(shipped_asymmetry_model):
    loop, sink = _loop({"compensation": {"chain": "paper", "shaper": "zvd"}}, model=shipped_asymmetry_model,
                           driver=create_sim(_truth(0.0015)))
    with running(loop):
        send(loop, {"type": "arm"})
        sine = send(loop, {"type": "sine", "amplitude_um": 10.0, "frequency_hz": 2.0, "cycles": 40})
        sink.wait_for_sample(sine["sample"] + 13000)
        to_full = send(loop, {"type": "hysteresis_compensation", "enabled": True, "chain": "full"})
        assert to_full["ok"], to_full
        sink.wait_for_sample(to_full["sample"] + 12000)
        to_paper = send(loop, {"type": "hysteresis_compensation", "enabled": True, "chain": "paper"})
        assert to_paper["ok"], to_paper
        sink.wait_for_sample(to_paper["sample"] + 12000)
        status = loop.status()
    assert to_paper["sample"] + 1000 < sine["end_sample"]
    assert to_full["chain"] == "full" and to_full["stages"] == ["lag_model", "creep_inverse", "asymmetric_pi_inverse",
                                                                 "lag_inverse"]
    assert to_paper["stages"] == ["pi_inverse"] and status["chain"] == {"name": "paper", "stages": ["pi_inverse"]}
    assert to_full["transfer_samples"] == 400 and to_full["transfer_offset_um"] != 0.0  # the chains disagree
    sig = sink.signals()
    v = sig["voltage_v"]
    for switch in (to_full, to_paper):
        i = int(np.searchsorted(sig["sample"], switch["sample"]))
        usual = np.abs(np.diff(v[i - 200:i])).max()  # one sample's change on the sine, just before
        first = np.abs(np.diff(v[i - 1:i + 5]))
        assert first.max() <= 1.25 * usual, (first, usual)  # no jump: about the usual change
        # then the fade bends the voltage smoothly: no more than the same chain bends it one sine period
        # later, with no switch (a reversal of the sine inside the window bends both: the PI inverse's cusp).
        # The fading offset moves the chain input's reversal by up to offset rate / (A w^2): 76 samples for
        # 0.12 um over 400 samples on this 10 um, 2 Hz sine, so a reversal just past the window can be pulled
        # into it; the window one period later is widened by that much on both sides
        curvature = np.abs(np.diff(v[i + 3:i + 400], 2)).max()
        period, moved = 10_000, 200  # samples of the 2 Hz sine; of a reversal's shift, with margin
        later = np.abs(np.diff(v[i + 3 + period - moved:i + 400 + period + moved], 2)).max()
        fastest = np.abs(np.diff(v[i - period:i])).max()  # the sine's largest change per sample
        assert curvature <= 0.05 * fastest + 2.0 * later, (curvature, later, fastest)  # a reversal inside the fade bends a little more


def test_the_limiter_bounds_voltage_and_slew_with_the_lag_inverse_gain(shipped_asymmetry_model):
    """An unshaped 15 um step: the lag inverse asks for ~8x the first increment; the limiter still holds."""
    loop, sink = _loop({"compensation": {"chain": "full", "shaper": "none"},
                            "limits": {"v_min": -45.0, "v_max": 45.0, "slew_v_per_s": 200_000.0}},
                           model=shipped_asymmetry_model, driver=create_sim(_truth(0.0015)))
    with running(loop):
        send(loop, {"type": "arm"})
        k0 = send(loop, {"type": "step", "target_um": 15.0})["sample"]
        sink.wait_for_sample(k0 + 4000)
        k1 = send(loop, {"type": "step", "target_um": -14.0})["sample"]
        sink.wait_for_sample(k1 + 4000)
    sig = sink.signals()
    assert_within_limits(sig, slew=200_000.0)
    vcmd_clamped = sig["flags"] & T.FLAG_VOLTAGE_CLAMPED
    assert vcmd_clamped.any() and (sig["flags"] & T.FLAG_SLEW_LIMITED).any()
    assert loop.state != "fault"


def test_a_non_finite_model_parameter_faults_to_zero_volts(shipped_asymmetry_model):
    loop, sink = _loop({"safety": {"ramp_ms": 10.0}}, model=shipped_asymmetry_model,
                           driver=create_sim(_truth(0.0015)))
    with running(loop):
        send(loop, {"type": "arm"})
        k0 = send(loop, {"type": "step", "target_um": 10.0})["sample"]
        sink.wait_for_sample(k0 + 400)
        cp = loop._comp.active.kernel_args[0]
        o = int(cp[4])  # the creep inverse's part: [f, r, c]
        cp[o + 2] = np.nan  # the first element's rate
        deadline = time.monotonic() + 20
        while loop.state != "fault" and time.monotonic() < deadline:
            time.sleep(0.002)
        assert loop.state == "fault"
        fault = sink.faults[0]
        sink.wait_for_sample(fault["sample"] + 1000)
    assert fault["kind"] == "non_finite" and fault["cause"].startswith("commanded voltage = nan"), fault
    sig = sink.signals()
    assert np.all(np.isfinite(sig["voltage_v"]))
    i_f = int(np.searchsorted(sig["sample"], fault["sample"]))
    assert np.all(sig["voltage_v"][i_f + 200:] == 0.0)


def test_a_chain_that_is_not_one_is_refused_and_the_config_chooses_the_default():
    loop, _ = _loop({})
    with pytest.raises(CommandError, match=r"hysteresis_compensation: chain: Input should be 'paper' or 'full' "
                                           r"\(got 'fast'\)"):
        parse_command(b'{"type": "hysteresis_compensation", "enabled": true, "chain": "fast"}', loop.command_limits)
    assert loop.status()["chain"] == {"name": "full", "stages": ["pi_inverse"]}  # make_model: a PI, nothing more
    with pytest.raises(ConfigError, match=r"compensation.chain: Input should be 'paper' or 'full'"):
        _loop({"compensation": {"chain": "fast"}})
