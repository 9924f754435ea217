"""Tests of the simulated-cantilever driver (drivers/sim.py): Protocol, options, continuity, faults."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers._cantilever import CantileverPlant, load_cantilever_config
from drivers.sim import SimDriver, create
from piezo_hil.edges.driver import Driver
from piezo_hil.edges.driver import DriverHealth
from piezo_hil.edges.driver import load_driver
from piezo_hil.edges.modelfile import save_model
from piezo_hil.edges.runfile import RunFile
from piezo_hil.errors import ConfigError, DriverError
from piezo_hil.paths import config_path
from piezo_hil.service.plant import load_plant_options
from piezo_hil.testing import DaemonProcess, free_port, make_model

FS = 20_000.0
BLOCK = 20


def _open(options: dict | None = None, block: int = BLOCK) -> SimDriver:
    drv = create(options or {})
    drv.open(FS, block)
    return drv


def _run(drv: SimDriver, u: np.ndarray, first: int = 0, block: int = BLOCK) -> np.ndarray:
    y = np.empty_like(u)
    for i in range(0, len(u), block):
        drv.write_block(first + i, u[i:i + block])
        drv.read_block(first + i, y[i:i + block])
    return y


def _drive(n: int) -> np.ndarray:
    return 30.0 * np.sin(2 * np.pi * 50 * np.arange(n) / FS)


# ----------------------------------------------------------------------------- protocol and options


def test_honours_the_driver_protocol_and_entry_point():
    drv = load_driver("sim", {"seed": 4})
    assert isinstance(drv, SimDriver) and isinstance(drv, Driver)
    assert drv.name == "sim" and drv.self_clocked is False
    assert isinstance(drv.health(), DriverHealth) and not drv.health().ok  # not open yet
    drv.open(FS, BLOCK)
    assert drv.health().ok
    assert drv.health().message == "simulated cantilever at 20000 Hz, hysteresis law operators"
    drv.close()
    assert not drv.health().ok


def test_blocks_measure_what_the_plant_measures():
    params, seed = load_cantilever_config(config_path("sim_cantilever.toml"))
    u = _drive(1000)
    expected = CantileverPlant(params, FS, seed=seed).trace(u)
    drv = _open()
    y = np.empty_like(u)
    true = np.empty_like(u)
    for i in range(0, 1000, BLOCK):
        drv.write_block(i, u[i:i + BLOCK])
        drv.read_block(i, y[i:i + BLOCK])
        true[i:i + BLOCK] = drv.last_true_deflection_um
    np.testing.assert_array_equal(y, expected.measured_um)
    np.testing.assert_array_equal(true, expected.true_um)
    h = drv.health()
    assert h.details["samples"] == 1000 and h.details["blocks"] == 50


def test_seed_option_and_reopen_from_rest():
    u = _drive(400)
    a = _run(_open({"seed": 5}), u)
    b = _run(_open({"seed": 5}), u)
    c = _run(_open({"seed": 6}), u)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    drv = _open({"seed": 5})
    _run(drv, u)
    drv.close()
    drv.open(FS, BLOCK)  # back to rest, same noise stream
    np.testing.assert_array_equal(_run(drv, u), a)


def test_parameter_overrides_sections_and_dotted_keys():
    drv = create({"amplifier": {"gain_v_per_v": 1.1}, "sensor.noise_sigma_um": 0.0, "dynamics.zeta": 0.05})
    assert drv.params.amplifier.gain_v_per_v == 1.1
    assert drv.params.sensor.noise_sigma_um == 0.0
    assert drv.params.dynamics.zeta == 0.05
    assert drv.params.dynamics.omega_n_rad_s == 3092.0  # the rest still from the config file


def test_hysteresis_law_and_its_parameters_from_options():
    ops = create({"hysteresis.operators.alpha": 0.5, "seed": 2})
    assert ops.params.hysteresis.law == "operators" and ops.params.hysteresis.operators.alpha == 0.5
    bw = create({"hysteresis": {"law": "bouc_wen", "bouc_wen": {"beta_per_v": 0.04}}, "seed": 2})
    assert bw.params.hysteresis.law == "bouc_wen" and bw.params.hysteresis.bouc_wen.beta_per_v == 0.04
    # the shipped Bouc-Wen section keeps its own tuning (d, alpha)
    assert bw.params.hysteresis.bouc_wen.alpha == pytest.approx(0.412314)
    u = 40.0 * np.sin(2 * np.pi * 5 * np.arange(4000) / FS)
    for drv in (ops, bw):
        drv.open(FS, BLOCK)
    y_ops, y_bw = _run(ops, u), _run(bw, u)
    assert ops.plant.state["operators_v"] != (0.0,) * 32 and bw.plant.state["operators_v"] == ()
    # both are hysteretic cantilevers of similar amplitude, but different laws
    assert np.ptp(y_ops) > 20.0 and np.ptp(y_bw) > 20.0
    assert np.max(np.abs(y_ops - y_bw)) > 0.5


def test_config_option_reads_another_file(tmp_path):
    cfg = tmp_path / "mine.toml"
    cfg.write_text("seed = 9\n[amplifier]\nv_max_v = 20.0\n[sensor]\nnoise_sigma_um = 0.0\n")
    drv = _open({"config": str(cfg)})
    assert drv.params.amplifier.v_max_v == 20.0
    # a field the file leaves out takes the model default
    assert drv.params.hysteresis.law == "operators" and drv.params.hysteresis.operators.alpha == 0.3
    _run(drv, np.full(2000, 40.0))
    assert drv.last_voltage_v.max() == pytest.approx(20.0)
    assert drv.health().details["amplifier_limited_samples"] == 2000


@pytest.mark.parametrize(("options", "match"), [
    ({"amplifier": {"gain_v_per_v": 5}}, r"amplifier\.gain_v_per_v: Input should be less than or equal to 2 \(got 5\)"),
    ({"amplifier.slew_v_per_s": -1.0}, r"amplifier\.slew_v_per_s: .*greater than 0 \(got -1\.0\)"),
    ({"sensor.noise_sigma": 1.0}, r"sensor\.noise_sigma: unknown field; valid fields are noise_sigma_um"),
    ({"amplifier..x": 1.0}, r"sim\.amplifier\.\.x: parameters are 'section\.field' or 'section\.table\.field'"),
    ({"amplifier.gain.x": 1.0}, r"amplifier\.gain: unknown field; valid fields are enabled, gain_v_per_v"),
    ({"hysteresis.law": "preisach"}, r"hysteresis\.law: Input should be 'operators' or 'bouc_wen'"),
    ({"hysteresis.operators.n_operators": 0},
     r"hysteresis\.operators\.n_operators: Input should be greater than or equal to 1 \(got 0\)"),
    ({"hysteresis": 3}, r"sim\.hysteresis: expected a table of parameters \(got 3\)"),
    ({"dynamics": {"omega_n_rad_s": 1e6}},
     r"dynamics\.omega_n_rad_s: Input should be less than or equal to 100000 \(got 1000000\.0\)"),
    ({"dynamics": {"omega_nn": 5000.0}}, r"dynamics\.omega_nn: unknown field; valid fields are omega_n_rad_s, zeta"),
    ({"creep": {"fractions": [0.1, 0.001]}}, r"creep: fractions\[0\]=0\.1 is outside \[0, 0\.05\]"),
    ({"creep.time_constants_s": [1.0]}, r"creep: fractions has 2 elements but time_constants_s has 1"),
    ({"amplifier.time_constant_s": 0.0}, r"amplifier\.time_constant_s: Input should be greater than 0 \(got 0\.0\)"),
    ({"hysteresis.quadratic_per_um": 0.04},
     r"hysteresis\.quadratic_per_um=0\.04 and cubic_per_um2=0\.0 make the static curve decrease .*bound > 0"),
    ({"sample_rate": 1}, r"sim\.sample_rate: unknown field; valid fields are amplifier, config, creep"),
    ({"seed": -2}, r"sim\.seed: Input should be greater than or equal to 0 \(got -2\)"),
    ({"faults": [{"kind": "laser_fire"}]}, r"sim\.faults\.0\.kind: Input should be 'sensor_dropout'"),
    ({"faults": [{"kind": "sensor_stuck", "probability": 2}]},
     r"sim\.faults\.0\.probability: .*less than or equal to 1 \(got 2\)"),
    ({"config": "/nonexistent/sim.toml"}, r"/nonexistent/sim\.toml: cannot read the cantilever config"),
])
def test_bad_options_raise_config_error(options, match):
    with pytest.raises(ConfigError, match=match):
        create(options)


@pytest.mark.parametrize(("rate", "block", "match"), [
    (100.0, BLOCK, r"sample_rate_hz=100\.0 is outside \[1000, 1e\+06\] Hz"),
    (FS, 0, r"block_size=0 must be an integer in \[1, 1048576\]"),
    (FS, 2.5, r"block_size=2\.5 must be an integer"),
])
def test_open_rejects_bad_rate_and_block(rate, block, match):
    with pytest.raises(DriverError, match=match):
        create({}).open(rate, block)


# ----------------------------------------------------------------------------- rehearsing another actuator
# The truth is configured through the driver's options (sections or dotted keys, merged over the
# TOML and validated by CantileverParams), so a lab can rehearse its own actuator.


def _true_response(options: dict, u: np.ndarray, block: int = 1000) -> np.ndarray:
    """Noiseless deflection (um) of the truth the options make, driven by ``u`` (V)."""
    drv = _open(options, block)
    out = np.empty_like(u)
    y = np.empty(block)
    for i in range(0, len(u), block):
        drv.write_block(i, u[i:i + block])
        drv.read_block(i, y[:len(u[i:i + block])])
        out[i:i + block] = drv.last_true_deflection_um
    return out


def test_truth_asymmetry_option_scales_the_static_asymmetry():
    # 1 Hz +-40 V sine, two cycles, the second is the steady loop: s = q + a q^2 with the
    # symmetric loop's tips +-q, so the tips' centre is a q^2 and their half-difference q
    u = 40.0 * np.sin(2 * np.pi * np.arange(2 * 20_000) / FS)
    centre, a_measured = {}, {}
    for a in (0.0015, 7 * 0.0015):
        y = _true_response({"hysteresis": {"quadratic_per_um": a}}, u)[20_000:]
        top, bottom = y.max(), y.min()
        q = (top - bottom) / 2
        centre[a] = (top + bottom) / 2
        a_measured[a] = centre[a] / q ** 2
        assert q == pytest.approx(15.0, rel=0.01)
    assert a_measured[0.0015] == pytest.approx(0.0015, rel=0.03)
    assert a_measured[0.0105] == pytest.approx(0.0105, rel=0.03)
    assert centre[0.0105] > 2.0 and centre[0.0015] < 0.4  # +2.4 um against the shipped +0.34 um


def test_truth_creep_option_scales_the_drift_over_a_hold():
    # a 30 V step held 5 s: the drift from 0.2 s to 5 s is s sum_j f_j (exp(-0.2/tau_j) - exp(-5/tau_j))
    n = int(5.0 * FS)
    u = np.full(n, 30.0)
    i0 = int(0.2 * FS)
    drift = {}
    for scale in (1, 10):
        y = _true_response({"creep": {"fractions": [scale * 0.001, scale * 0.001],
                                      "time_constants_s": [1.0, 20.0]}}, u, block=5000)
        drift[scale] = y[-1] - y[i0]
        s = y[i0] / (1 + scale * 0.001 * sum(-np.expm1(-0.2 / tau) for tau in (1.0, 20.0)))
        expected = s * scale * 0.001 * sum(np.exp(-0.2 / tau) - np.exp(-5.0 / tau) for tau in (1.0, 20.0))
        assert drift[scale] == pytest.approx(expected, rel=0.02)
    assert drift[10] / drift[1] == pytest.approx(10.0, rel=0.01)
    no_creep = _true_response({"creep.enabled": False}, u, block=5000)
    assert abs(no_creep[-1] - no_creep[i0]) < 1e-3 * abs(drift[1])


@pytest.mark.parametrize(("omega_n", "zeta"), [(3092.0, 0.029), (8000.0, 0.02), (1500.0, 0.05)])
def test_truth_dynamics_option_sets_the_step_ringing_frequency(omega_n, zeta):
    # a 20 V step: after the amplifier lag has died out (3 ms = 7.6 tau) the ringing crosses its
    # final value at the damped frequency omega_n sqrt(1 - zeta^2)
    u = np.full(int(0.4 * FS), 20.0)
    y = _true_response({"dynamics": {"omega_n_rad_s": omega_n, "zeta": zeta}, "creep.enabled": False}, u)
    e = y - y[-2000:].mean()
    t = np.arange(len(e)) / FS
    lo, hi = int(3e-3 * FS), int(4.0 / (zeta * omega_n) * FS)  # 4 decay times: e^-4 of the amplitude left
    k = np.nonzero(np.sign(e[lo:hi - 1]) != np.sign(e[lo + 1:hi]))[0] + lo
    crossings = t[k] - e[k] / (e[k + 1] - e[k]) / FS  # linear interpolation between samples
    half_periods = len(crossings) - 1
    assert half_periods >= 8
    measured = np.pi * half_periods / (crossings[-1] - crossings[0])
    # each crossing time is off by less than one sample period
    tol = 2.0 / FS / (crossings[-1] - crossings[0])
    assert measured == pytest.approx(omega_n * np.sqrt(1 - zeta ** 2), rel=tol)


def test_truth_amplifier_lag_option_slows_the_rise():
    # a linear static curve (no hysteresis, no asymmetry) and the resonance far away (omega_n
    # 1e5 rad/s, critically damped): the step's rise is the amplifier's first-order lag, 63 % of
    # the final value at t = tau
    u = np.full(4000, 5.0)
    for tau in (2e-4, 1e-3):
        y = _true_response({"amplifier": {"time_constant_s": tau}, "creep.enabled": False,
                            "hysteresis": {"quadratic_per_um": 0.0, "operators": {"alpha": 0.0}},
                            "dynamics": {"omega_n_rad_s": 1e5, "zeta": 1.0}}, u)
        k63 = np.argmax(y >= (1 - np.exp(-1)) * y[-1])
        assert k63 / FS == pytest.approx(tau, abs=2.0 / FS + 2.0 / 1e5)


def test_plant_config_file_carries_the_truth_sections(tmp_path):
    # `piezo-hil plant --config FILE`: the file's sections are sim options, over the shipped truth
    f = tmp_path / "my_actuator.toml"
    f.write_text("seed = 3\n[dynamics]\nomega_n_rad_s = 5000.0\n[creep]\nfractions = [0.01, 0.01]\n")
    drv = create(load_plant_options(f))
    assert drv.params.dynamics.omega_n_rad_s == 5000.0 and drv.params.creep.fractions == (0.01, 0.01)
    assert drv.params.dynamics.zeta == 0.029 and drv.params.hysteresis.quadratic_per_um == 0.0015


# ----------------------------------------------------------------------------- sample continuity


def test_sample_continuity_and_block_checks():
    drv = create({})
    with pytest.raises(DriverError, match=r"not open"):
        drv.write_block(0, np.zeros(BLOCK))
    drv.open(FS, BLOCK)
    out = np.empty(BLOCK)
    with pytest.raises(DriverError, match=r"first_sample=0 is not the last written block.*write_block comes first"):
        drv.read_block(0, out)
    drv.write_block(100, np.zeros(BLOCK))  # the first block may start anywhere
    drv.read_block(100, out)
    drv.read_block(100, out)  # reading twice is harmless
    with pytest.raises(DriverError, match=r"first_sample=140 does not follow the previous block \(expected 120\)"):
        drv.write_block(140, np.zeros(BLOCK))
    with pytest.raises(DriverError, match=r"first_sample=100 does not follow"):
        drv.write_block(100, np.zeros(BLOCK))
    with pytest.raises(DriverError, match=r"21 samples, must be in \[1, block_size=20\]"):
        drv.write_block(120, np.zeros(BLOCK + 1))
    with pytest.raises(DriverError, match=r"1-D float64 ndarray"):
        drv.write_block(120, np.zeros(BLOCK, dtype=np.float32))
    bad = np.zeros(BLOCK)
    bad[7] = np.nan
    with pytest.raises(DriverError, match=r"voltage_v\[7\] = nan at sample 127 is not finite"):
        drv.write_block(120, bad)
    drv.write_block(120, np.zeros(5))  # a short last block is fine
    with pytest.raises(DriverError, match=r"out has shape \(20,\), expected \(5,\)"):
        drv.read_block(120, out)
    with pytest.raises(DriverError, match=r"first_sample=100 is not the last written block \(expected 120"):
        drv.read_block(100, out[:5])
    drv.close()
    with pytest.raises(DriverError, match=r"not open"):
        drv.read_block(120, out[:5])


# ----------------------------------------------------------------------------- faults


def _quiet() -> dict:
    return {"sensor": {"noise_sigma_um": 0.0}}


def test_sensor_dropout_window():
    u = np.full(200, 10.0)
    clean = _run(_open(_quiet()), u)
    drv = _open(_quiet())
    drv.inject("sensor_dropout", start_sample=35, duration_samples=50)
    y = _run(drv, u)
    hit = np.zeros(200, bool)
    hit[35:85] = True
    np.testing.assert_array_equal(np.isnan(y), hit)
    np.testing.assert_array_equal(y[~hit], clean[~hit])
    assert drv.health().details["nan_samples"] == 50
    assert drv.health().details["faults"] == []  # expired windows are dropped


def test_sensor_dropout_probability():
    drv = _open({**_quiet(), "faults": [{"kind": "sensor_dropout", "probability": 0.25}]})
    y = _run(drv, np.full(4000, 10.0))
    frac = np.isnan(y).mean()
    assert 0.2 < frac < 0.3  # binomial(4000, 0.25): sigma 0.7 %
    assert drv.health().details["faults"] == ["sensor_dropout"]


def test_sensor_out_of_range_fault():
    drv = _open(_quiet())
    _run(drv, np.full(40, 10.0))
    drv.inject("sensor_out_of_range", duration_samples=30)  # from the next sample, 40
    y = _run(drv, np.full(100, 10.0), first=40)
    assert np.isnan(y[:30]).all() and not np.isnan(y[30:]).any()
    d = drv.health().details
    assert d["out_of_range_samples"] == 30 and d["nan_samples"] == 30


def test_sensor_stuck_repeats_the_last_value():
    drv = _open(_quiet())
    ramp = np.linspace(0.0, 20.0, 200)
    y0 = _run(drv, ramp[:60])
    drv.inject("sensor_stuck", start_sample=70, duration_samples=45)
    y = _run(drv, ramp[60:], first=60)
    full = np.concatenate((y0, y))
    assert np.all(full[70:115] == full[69])
    assert np.all(np.diff(full[115:]) > 0)  # live again after the window


def test_read_and_write_errors():
    drv = _open({"faults": [{"kind": "read_error", "start_sample": 40, "duration_samples": 20}]})
    out = np.empty(BLOCK)
    _run(drv, np.zeros(40))
    drv.write_block(40, np.zeros(BLOCK))
    with pytest.raises(DriverError, match=r"injected read_error on samples 40\.\.59"):
        drv.read_block(40, out)
    _run(drv, np.zeros(40), first=60)  # the window has passed

    drv.inject("write_error")
    state = drv.plant.state
    with pytest.raises(DriverError, match=r"injected write_error on samples 100\.\.119"):
        drv.write_block(100, np.full(BLOCK, 30.0))
    assert drv.plant.state == state  # the failed block was not output
    drv.clear_faults("write_error")
    drv.write_block(100, np.full(BLOCK, 30.0))  # the same block again: continuity kept
    drv.read_block(100, out)


def test_inject_validates_and_clear_faults():
    drv = _open()
    with pytest.raises(ConfigError, match=r"sim\.inject\('meltdown'\)\.kind: Input should be 'sensor_dropout'"):
        drv.inject("meltdown")
    with pytest.raises(ConfigError, match=r"sim\.inject\('sensor_stuck'\)\.duration_samples: .*greater than or "
                                          r"equal to 1 \(got 0\)"):
        drv.inject("sensor_stuck", duration_samples=0)
    with pytest.raises(ConfigError, match=r"sim\.inject\('sensor_stuck'\)\.colour: unknown field"):
        drv.inject("sensor_stuck", colour="red")
    drv.inject("sensor_dropout")
    drv.inject("read_error")
    assert drv.health().details["faults"] == ["sensor_dropout", "read_error"]
    assert "injected faults: sensor_dropout, read_error" in drv.health().message
    drv.clear_faults()
    assert drv.health().details["faults"] == []
    y = _run(drv, np.full(40, 5.0))
    assert not np.isnan(y).any()


def test_daemon_runs_the_truth_of_its_driver_options_tables(tmp_path):
    # `piezo-hil serve` with [driver.options.*] tables: a stiffer, less damped, creep-free,
    # noiseless cantilever. The ZVD step shaped for the model's 3092 rad/s leaves ringing, which
    # the run file shows at the configured truth's damped frequency.
    omega_n, zeta = 8000.0, 0.02
    save_model(make_model(provenance={"tool": "tests/test_drivers_sim.py"}), tmp_path / "model.json")
    text = config_path("daemon_sim.toml").read_text().replace('model = "model_sim.json"', 'model = "model.json"')
    text = text.replace("buffer_ms = 20.0", "buffer_ms = 500.0").replace("io_timeout_ms = 100.0", "io_timeout_ms = 2000.0")
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(text + f"\n[driver.options.dynamics]\nomega_n_rad_s = {omega_n}\nzeta = {zeta}\n"
                   "[driver.options.creep]\nenabled = false\n"
                   "[driver.options.sensor]\nnoise_sigma_um = 0.0\nresolution_um = 0.0\n")
    port = free_port()
    daemon = DaemonProcess(cfg, "--no-pace", rig=f"tr{port}", runs=tmp_path / "runs",
                           listen=f"tcp/127.0.0.1:{port}")
    try:
        client = daemon.client()
        arm = client.command({"type": "arm", "label": "truth"})
        assert arm["ok"], arm
        step = client.command({"type": "step", "target_um": 10.0})
        assert step["ok"], step
        deadline = step["sample"] + int(0.3 * FS)
        while client.command({"type": "status"})["sample"] < deadline:
            time.sleep(0.05)
        client.close()
    finally:
        rc = daemon.stop()
    assert rc == 0, daemon.log_tail()
    s = RunFile(arm["run"]).read_samples()
    ref, volt, y = (s[k].astype(np.float64) for k in ("reference_um", "voltage_v", "deflection_um"))
    i_step = int(np.argmax(ref > 5.0))
    lo, hi = i_step + int(5e-3 * FS), i_step + int(4.0 / (zeta * omega_n) * FS)
    assert np.ptp(volt[lo:i_step + int(0.25 * FS)]) == 0.0  # the shaped step is over: free ringing
    e = y - y[i_step + int(0.2 * FS):i_step + int(0.25 * FS)].mean()
    k = np.nonzero(np.sign(e[lo:hi - 1]) != np.sign(e[lo + 1:hi]))[0] + lo
    crossings = (k - e[k] / (e[k + 1] - e[k])) / FS
    assert len(crossings) >= 9
    measured = np.pi * (len(crossings) - 1) / (crossings[-1] - crossings[0])
    assert measured == pytest.approx(omega_n * np.sqrt(1 - zeta ** 2), rel=2.0 / FS / (crossings[-1] - crossings[0]))
