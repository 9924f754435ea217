"""Tests of the simulated cantilever's physics (drivers/_cantilever.py).

Reference values come from independent computations: scipy.signal.lsim of the
amplifier lag cascaded with D(s), scipy.integrate.solve_ivp of the Bouc-Wen ODE,
a numpy play-operator loop and scipy.integrate.quad of the weight density for the
operator law, Masing's rules, the damped period 2 pi / omega_d, and the paper's
characterisation numbers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal
from scipy.integrate import quad, solve_ivp
from scipy.optimize import brentq

from drivers._cantilever import (
    LAWS,
    CantileverParams,
    CantileverPlant,
    OperatorParams,
    _plant_kernel_py,
    _plant_packed_kernel_py,
    load_cantilever_config,
    plant_kernel,
    plant_packed_kernel,
)
from piezo_hil.errors import ConfigError
from piezo_hil.paths import config_path

FS = 20_000.0
DT = 1.0 / FS


def _update(data: dict, fields: dict) -> None:
    for key, value in fields.items():
        if isinstance(value, dict):
            _update(data[key], value)
        else:
            data[key] = value


def _params(**sections) -> CantileverParams:
    """Shipped truth parameters with some fields of some (nested) sections replaced."""
    base, _ = load_cantilever_config(config_path("sim_cantilever.toml"))
    data = base.model_dump()
    _update(data, sections)
    return CantileverParams.model_validate(data)


def _law(law: str, **sections) -> CantileverParams:
    """Shipped parameters with hysteresis law ``law`` selected."""
    hy = {"law": law, **sections.pop("hysteresis", {})}
    return _params(hysteresis=hy, **sections)


def _exact_sensor() -> dict:
    return {"noise_sigma_um": 0.0, "resolution_um": 0.0}


def _linear(law: str = "operators", **amp) -> CantileverParams:
    """No hysteresis, no polynomial, no creep, ideal sensor: the chain is linear."""
    return _law(law, hysteresis={"operators": {"alpha": 0.0}, "bouc_wen": {"alpha": 0.0},
                                 "quadratic_per_um": 0.0, "cubic_per_um2": 0.0},
                creep={"enabled": False}, sensor=_exact_sensor(), amplifier=amp)


def _instant(law: str, **sections) -> CantileverParams:
    """An amplifier far faster than a sample (v = U within one period), no creep, ideal sensor."""
    return _law(law, amplifier={"time_constant_s": 1e-7, "slew_v_per_s": 1e9}, creep={"enabled": False},
                sensor=_exact_sensor(), **sections)


def _statics(plant: CantileverPlant, v: np.ndarray) -> np.ndarray:
    """Static output after each voltage of ``v``, one sample each (needs an instant amplifier)."""
    out = np.empty(len(v))
    for i, vi in enumerate(v):
        plant.step_block(np.array([vi]), np.empty(1))
        out[i] = plant.state["static_um"]
    return out


def _rich_drive(n: int, seed: int = 0) -> np.ndarray:
    """Steps, ramps and noise up to the rails, so every branch of the kernel runs."""
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-60, 60, n // 40 + 1), 40)[:n]
    u += 3.0 * rng.standard_normal(n)
    u[n // 3: n // 3 + 200] = np.linspace(-45, 45, 200)
    return u


# ----------------------------------------------------------------------------- kernel and blocks


@pytest.mark.parametrize("law", LAWS)
def test_blocks_equal_sample_by_sample(law):
    p = _law(law, creep={"fractions": [0.01, 0.02], "time_constants_s": [0.001, 0.004]})
    u = _rich_drive(3000)
    whole = CantileverPlant(p, FS, seed=7).trace(u)

    plant = CantileverPlant(p, FS, seed=7)
    meas, true, volt = (np.empty(3000) for _ in range(3))
    edges = np.cumsum(np.random.default_rng(1).integers(1, 50, 200))
    edges = np.unique(np.concatenate(([0], edges[edges < 3000], [3000])))
    for i, j in zip(edges[:-1], edges[1:]):
        plant.step_block(u[i:j], meas[i:j], true[i:j], volt[i:j])
    one = CantileverPlant(p, FS, seed=7)
    m1, t1, v1 = (np.empty(3000) for _ in range(3))
    for k in range(3000):
        one.step_block(u[k:k + 1], m1[k:k + 1], t1[k:k + 1], v1[k:k + 1])

    for got in ((meas, true, volt), (m1, t1, v1)):
        np.testing.assert_array_equal(got[0], whole.measured_um)
        np.testing.assert_array_equal(got[1], whole.true_um)
        np.testing.assert_array_equal(got[2], whole.voltage_v)
    assert plant.state == one.state


@pytest.mark.parametrize("law", LAWS)
def test_numba_kernel_equals_python_kernel(law):
    plant = CantileverPlant(_law(law, creep={"enabled": True}), FS, seed=3)
    u = _rich_drive(2000, seed=5)
    noise = np.random.default_rng(0).standard_normal(2000)
    outs = []
    for kernel in (plant_kernel, _plant_kernel_py):
        state, ops, creep = np.zeros(6), np.zeros(len(plant._op_r)), np.zeros(len(plant._creep_frac))
        o = [np.empty(2000) for _ in range(3)]
        counts = kernel(u, noise, state, ops, creep, plant._amp, plant._hyst, plant._op_r, plant._op_w,
                        plant._creep_frac, plant._creep_rate, plant._a, plant._g0, plant._g1, plant._sensor, *o)
        outs.append((o, state, ops, counts))
    (o_nb, s_nb, z_nb, c_nb), (o_py, s_py, z_py, c_py) = outs
    # the compiled kernel may reassociate the operator sum: equal up to rounding
    for a, b in zip(o_nb, o_py):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(s_nb, s_py, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(z_nb, z_py, rtol=1e-12, atol=1e-12)
    assert c_nb == c_py and c_nb[0] > 0  # the drive reaches the rails
    assert len(z_nb) == (32 if law == "operators" else 0)


@pytest.mark.parametrize("law", LAWS)
def test_step_block_python_continues_step_block_with_the_same_noise(law):
    # the bench's Python baseline: the plant's own state and noise stream, so the two paths interleave
    u = _rich_drive(3000, seed=7)
    ref = CantileverPlant(_law(law, creep={"enabled": True}), FS, seed=4)
    mixed = CantileverPlant(_law(law, creep={"enabled": True}), FS, seed=4)
    y_ref = [np.empty(3000) for _ in range(3)]
    ref.step_block(u, *y_ref)
    y_mix = [np.empty(3000) for _ in range(3)]
    for i, j, fn in ((0, 1000, mixed.step_block), (1000, 2500, mixed.step_block_python), (2500, 3000, mixed.step_block)):
        fn(u[i:j], *(y[i:j] for y in y_mix))
    for a, b in zip(y_ref, y_mix):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-9)
    assert (mixed.limited_samples, mixed.out_of_range_samples) == (ref.limited_samples, ref.out_of_range_samples)
    assert mixed.limited_samples > 0
    with pytest.raises(ValueError, match="out: length 3 must equal len"):
        mixed.step_block_python(u[:4], np.empty(3))


@pytest.mark.parametrize("law", LAWS)
def test_packed_kernel_equals_the_kernel_on_separate_arrays(law):
    plant = CantileverPlant(_law(law, creep={"enabled": True}), FS, seed=3)
    u = _rich_drive(2000, seed=5)
    noise = np.random.default_rng(0).standard_normal(2000)
    n_op, m = len(plant._op_r), len(plant._creep_frac)
    assert m > 0 and np.shares_memory(plant._a, plant._packed_params)
    state, ops, creep = np.zeros(6), np.zeros(n_op), np.zeros(m)
    ref = [np.empty(2000) for _ in range(3)]
    c_ref = plant_kernel(u, noise, state, ops, creep, plant._amp, plant._hyst, plant._op_r, plant._op_w,
                         plant._creep_frac, plant._creep_rate, plant._a, plant._g0, plant._g1, plant._sensor, *ref)
    for kernel in (plant_packed_kernel, _plant_packed_kernel_py):
        states = np.zeros(6 + n_op + m)
        o = [np.empty(2000) for _ in range(3)]
        counts = kernel(u, noise, states, plant._packed_params, n_op, m, *o)
        assert counts == c_ref
        for a, b in zip(o, ref):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(states, np.concatenate([state, ops, creep]))


def test_reset_reproduces_the_run():
    plant = CantileverPlant(_params(), FS, seed=11)
    u = _rich_drive(1500)
    first = plant.simulate(u)
    plant.reset()
    np.testing.assert_array_equal(plant.simulate(u), first)
    plant.reset(seed=12)
    assert not np.array_equal(plant.simulate(u), first)


# ----------------------------------------------------------------------------- linear chain vs lsim


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("fs", [10_000.0, 20_000.0])
def test_linear_step_matches_lsim_of_lag_and_second_order(fs, law):
    p = _linear(law)
    d = p.hysteresis.active.d_um_per_v
    tau, wn, z = p.amplifier.time_constant_s, p.dynamics.omega_n_rad_s, p.dynamics.zeta
    n = int(0.06 * fs)
    u = np.zeros(n)
    u[int(0.002 * fs):] = 30.0
    y = CantileverPlant(p, fs).simulate(u, noiseless=True)

    sys_ = signal.lti([d * wn**2], np.polymul([tau, 1.0], [1.0, 2 * z * wn, wn**2]))
    t = np.arange(n) / fs
    _, y_ref, _ = signal.lsim(sys_, u, t, interp=False)  # ZOH input, outputs at t_k
    scale = 30.0 * d
    assert np.max(np.abs(y - y_ref)) < 1e-9 * scale, "the linear chain is the exact sampled cascade"


def test_hysteretic_step_oscillates_at_the_damped_period():
    p = _params(sensor=_exact_sensor(), creep={"enabled": False})
    wn, z = p.dynamics.omega_n_rad_s, p.dynamics.zeta
    n = int(0.1 * FS)
    y = CantileverPlant(p, FS).simulate(np.full(n, 38.0), noiseless=True)
    settle = int(12 * p.amplifier.time_constant_s * FS)  # lag gone: the hysteresis output is constant
    final = y[-200:].mean()  # 0.1 s: decayed to exp(-zeta wn 0.1) = 1.3e-4 of the peak
    e = y[settle:] - final
    # zero crossings, linearly interpolated: their spacing is half the damped period
    idx = np.flatnonzero(np.sign(e[:-1]) != np.sign(e[1:]))
    tc = (idx + e[idx] / (e[idx] - e[idx + 1])) * DT
    half = np.diff(tc[:30])
    period = 2 * math.pi / (wn * math.sqrt(1 - z * z))
    assert abs(2 * half.mean() - period) < 0.01 * DT, (2 * half.mean(), period)
    # decay envelope: successive peaks of |e| shrink by exp(-zeta wn T/2)
    peaks = np.array([np.abs(e[a:b]).max() for a, b in zip(idx[:20], idx[1:21])])
    ratio = np.exp(np.mean(np.diff(np.log(peaks))))
    assert ratio == pytest.approx(math.exp(-z * wn * period / 2), rel=2e-3)


# ----------------------------------------------------------------------------- amplifier


def test_amplifier_rails_and_slew_sample_by_sample():
    slew = 2.0e4  # V/s: slow enough to act on every step of the drive
    p = _params(amplifier={"slew_v_per_s": slew, "v_min_v": -30.0, "v_max_v": 35.0})
    plant = CantileverPlant(p, FS)
    tr = plant.trace(_rich_drive(4000))
    v = tr.voltage_v
    assert v.max() <= 35.0 + 1e-12 and v.min() >= -30.0 - 1e-12
    assert v.max() > 34.0 and v.min() < -29.0  # the rails are reached
    assert np.max(np.abs(np.diff(v))) <= slew * DT * (1 + 1e-12)
    assert np.max(np.abs(np.diff(v))) == pytest.approx(slew * DT)  # and the slew limit is hit
    assert plant.limited_samples > 0


def test_amplifier_gain_lag_and_enable():
    for gain in (1.0, 1.08):
        p = _linear(gain_v_per_v=gain)
        tau = p.amplifier.time_constant_s
        v = CantileverPlant(p, FS).trace(np.full(400, 20.0)).voltage_v
        assert v[0] == 0.0  # sample k is taken before U[k] acts
        np.testing.assert_allclose(v[1:6], gain * 20.0 * (1 - np.exp(-np.arange(1, 6) * DT / tau)), rtol=1e-12)
        assert v[-1] == pytest.approx(gain * 20.0, rel=1e-9)
    off = CantileverPlant(_linear(enabled=False), FS).trace(np.full(400, 20.0))
    assert np.all(off.voltage_v == 0.0) and np.all(off.true_um == 0.0)


# ----------------------------------------------------------------------------- hysteresis


def _bouc_wen_ivp(v: np.ndarray, hy) -> np.ndarray:
    """Integrate dh/dv piecewise over a voltage path (monotone between samples) with solve_ivp."""
    a, b, g = hy.alpha * hy.d_um_per_v, hy.beta_per_v, hy.gamma_per_v
    h, out = 0.0, [0.0]
    for v0, v1 in zip(v[:-1], v[1:]):
        s = np.sign(v1 - v0)
        sol = solve_ivp(lambda _, hh: [a - b * s * hh[0] - g * abs(hh[0])], (v0, v1), [h],
                        rtol=1e-11, atol=1e-12)
        h = sol.y[0, -1]
        out.append(h)
    return np.array(out)


def test_bouc_wen_closed_form_matches_ode_integration():
    p = _instant("bouc_wen")
    hy = p.hysteresis.bouc_wen
    # a few large monotone increments (tens of volts per sample, through h = 0) and reversals
    u = np.array([0.0, 10.0, 40.0, 25.0, -3.0, -40.0, 15.0, 12.0, 40.0, -40.0, 0.0])
    plant = CantileverPlant(p, FS)
    h_sim = []
    for ui in u[1:]:
        plant.step_block(np.array([ui]), np.empty(1))
        h_sim.append(plant.state["hysteretic_um"])
    v = np.concatenate(([0.0], u[1:]))  # with tau << dt the amplifier reaches U within a sample
    h_ref = _bouc_wen_ivp(v, hy)[1:]
    np.testing.assert_allclose(h_sim, h_ref, rtol=1e-8, atol=1e-9)


def test_operator_grid_and_weights_match_their_formulas():
    op = _params().hysteresis.operators
    n, r_max, p, lam = op.n_operators, op.threshold_max_v, op.threshold_exponent, op.weight_decay_v
    r, w = op.thresholds_and_weights()
    j = np.arange(1, n + 1)
    np.testing.assert_allclose(r, r_max * ((j - 0.5) / n) ** p, rtol=1e-14)
    edges = r_max * (np.arange(n + 1) / n) ** p
    assert np.all((edges[:-1] < r) & (r < edges[1:])), "each threshold inside its cell"
    total = quad(lambda x: math.exp(-x / lam), 0.0, r_max)[0]
    ref = [quad(lambda x: math.exp(-x / lam), a, b)[0] / total for a, b in zip(edges[:-1], edges[1:])]
    np.testing.assert_allclose(w, ref, rtol=1e-10)
    assert w.sum() == pytest.approx(1.0, abs=1e-14)
    # not the identification's uniform grid r_i = i * 40 / 15: spacing grows along the grid
    gaps = np.diff(r)
    assert gaps[-1] > 4 * gaps[0]
    # a long decay length is nearly the uniform density: each weight is its cell's share of r_max,
    # within the density's variation exp(-r_max / lambda) = 1 - 0.5 %
    _, w_flat = OperatorParams(n_operators=8, threshold_exponent=2.0, weight_decay_v=1e4).thresholds_and_weights()
    cells = np.diff(50.0 * (np.arange(9) / 8) ** 2.0) / 50.0
    np.testing.assert_allclose(w_flat, cells, rtol=50.0 / 1e4)


def _play_reference(v: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Play operators from the zero state: ``z = clip(z, v - r, v + r)`` at each sample."""
    z = np.zeros_like(r)
    out = np.empty((len(v), len(r)))
    for k, vk in enumerate(v):
        z = np.clip(z, vk - r, vk + r)
        out[k] = z
    return out


def test_operator_law_matches_a_play_operator_reference():
    p = _instant("operators")
    hy = p.hysteresis
    op = hy.operators
    rng = np.random.default_rng(4)
    # steps of random size (through many reversals and every threshold) and a slow sweep
    v = np.concatenate((np.cumsum(rng.normal(0.0, 6.0, 300)).clip(-48, 48), np.linspace(-45, 45, 200)))
    statics = _statics(CantileverPlant(p, FS), v)
    r, w = op.thresholds_and_weights()
    q = op.d_um_per_v * ((1 - op.alpha) * v + op.alpha * _play_reference(v, r) @ w)
    s_ref = q + hy.quadratic_per_um * q**2 + hy.cubic_per_um2 * q**3
    np.testing.assert_allclose(statics, s_ref, rtol=1e-12, atol=1e-12)


def _masing_errors(law: str) -> tuple[float, float]:
    """Largest departure from Masing's rules (um), for the major branch and a minor loop.

    Masing: with the virgin curve ``phi``, a branch reversing at ``(v_r, q_r)`` is
    ``q_r -+ 2 phi(|v - v_r| / 2)``.
    """
    p = _instant(law, hysteresis={"quadratic_per_um": 0.0, "cubic_per_um2": 0.0})
    up = np.linspace(0.0, 40.0, 801)  # 0.05 V: every half-distance below falls on this grid
    virgin = _statics(CantileverPlant(p, FS), up)

    def phi(x):
        return np.interp(x, up, virgin)

    plant = CantileverPlant(p, FS)
    _statics(plant, up)  # to the 40 V tip
    down = np.linspace(40.0, -20.0, 601)
    q_down = _statics(plant, down)
    major = np.max(np.abs(q_down - (q_down[0] - 2 * phi((40.0 - down) / 2))))
    minor_v = np.linspace(-20.0, 0.0, 201)  # a small loop from the -20 V reversal
    q_minor = _statics(plant, minor_v)
    minor = np.max(np.abs(q_minor - (q_minor[0] + 2 * phi((minor_v - minor_v[0]) / 2))))
    return float(major), float(minor)


def test_operator_law_obeys_masing_rules_and_bouc_wen_does_not():
    """Why the operator law is the default: the virgin curve and the small loops are the scaled
    major loop, as the paper's PI compensation assumes; the Bouc-Wen law departs by over 1 um."""
    major, minor = _masing_errors("operators")
    assert major < 1e-9 and minor < 1e-9, (major, minor)
    bw_major, bw_minor = _masing_errors("bouc_wen")
    assert bw_major > 0.5 and bw_minor > 0.5, (bw_major, bw_minor)


@pytest.mark.parametrize("law", LAWS)
def test_hysteresis_is_rate_independent(law):
    p = _law(law, creep={"enabled": False}, sensor=_exact_sensor())
    # the same voltage path, once in 10 samples a segment and once in 1000: identical static output
    path = [0.0, 30.0, -20.0, 40.0, 5.0]
    finals = []
    for per_segment in (10, 1000):
        plant = CantileverPlant(p, FS)
        statics = []
        for v_end in path[1:]:
            plant.simulate(np.full(per_segment, v_end))  # the lag converges monotonically to v_end
            plant.simulate(np.full(int(0.01 * FS), v_end))
            statics.append(plant.state["static_um"])
        finals.append(statics)
    np.testing.assert_allclose(finals[0], finals[1], rtol=0, atol=1e-9)


def test_creep_settles_at_its_fraction():
    p = _params(creep={"fractions": [0.001, 0.0015], "time_constants_s": [0.01, 0.05]}, sensor=_exact_sensor())
    plant = CantileverPlant(p, FS)
    plant.simulate(np.full(int(0.6 * FS), 30.0))  # 12 of the slow time constants
    st = plant.state
    assert st["creep_um"] == pytest.approx(0.0025 * st["static_um"], rel=1e-4)
    assert st["deflection_um"] == pytest.approx(st["static_um"] + st["creep_um"], rel=1e-6)


# ----------------------------------------------------------------------------- sensor


def test_sensor_quantises_to_10_nm_with_gaussian_noise():
    p = _params()
    assert p.sensor.resolution_um == 0.01
    tr = CantileverPlant(p, FS, seed=2).trace(40.0 * np.sin(2 * np.pi * 5 * np.arange(20_000) / FS))
    steps = tr.measured_um / 0.01
    assert np.max(np.abs(steps - np.round(steps))) < 1e-6
    err = tr.measured_um - tr.true_um
    # noise sigma 5 nm plus uniform quantisation (step^2 / 12): sqrt(25 + 8.33) nm = 5.77 nm
    assert err.std() == pytest.approx(math.sqrt(0.005**2 + 0.01**2 / 12), rel=0.05)
    assert abs(err.mean()) < 5 * 0.006 / math.sqrt(len(err))

    pure = CantileverPlant(_params(sensor={"resolution_um": 0.0, "noise_sigma_um": 0.005}), FS, seed=2)
    tr = pure.trace(np.full(20_000, 10.0))
    assert (tr.measured_um - tr.true_um).std() == pytest.approx(0.005, rel=0.03)


def test_sensor_out_of_range_is_nan():
    p = _params(sensor={"range_min_um": -4.0, "range_max_um": 6.0, **_exact_sensor()})
    plant = CantileverPlant(p, FS)
    tr = plant.trace(30.0 * np.sin(2 * np.pi * 20 * np.arange(4000) / FS))
    outside = (tr.true_um < -4.0) | (tr.true_um > 6.0)
    assert outside.any() and (~outside).any()
    np.testing.assert_array_equal(np.isnan(tr.measured_um), outside)
    np.testing.assert_array_equal(tr.measured_um[~outside], tr.true_um[~outside])
    assert plant.out_of_range_samples == int(outside.sum())


# ----------------------------------------------------------------------------- the paper's numbers


def _overshoot_and_settling(y: np.ndarray, fs: float) -> tuple[float, float]:
    final = np.mean(y[-int(0.02 * fs):])
    outside = np.flatnonzero(np.abs(y - final) > 0.02 * final)
    return 100 * (np.max(y) - final) / final, (outside[-1] + 1) / fs


def test_characterisation_matches_the_paper():
    """Measured through the noisy sensor, as the identification will see it."""
    from piezo_hil.numerics.hysteresis import hysteresis_percent

    p = _params()
    assert p.hysteresis.law == "operators", "the shipped truth"
    n = int(2 * FS)
    u = 40.0 * np.sin(2 * np.pi * np.arange(n) / FS)
    y = CantileverPlant(p, FS, seed=5).simulate(u)
    loop = slice(n // 2, n)
    amplitude = np.ptp(y[loop]) / 2
    assert amplitude == pytest.approx(15.0, abs=0.3), "paper: +-40 V gives about +-15 um"
    hyst = hysteresis_percent(u[loop], y[loop])
    assert hyst == pytest.approx(18.6, abs=0.6), "paper: 18.6 % at 1 Hz, 40 V"

    # the step that settles at 15 um: about 40 V (paper), 50.8 % overshoot, settling near 38 ms
    def static_um(v: float) -> float:
        plant = CantileverPlant(p, FS)
        plant.simulate(np.full(int(0.01 * FS), v))
        return plant.state["static_um"]

    step_v = brentq(lambda v: static_um(v) - 15.0, 1.0, 50.0, xtol=1e-4)
    assert step_v == pytest.approx(40.0, abs=3.0), "paper: 15 um corresponds to about 40 V"
    y = CantileverPlant(p, FS, seed=6).simulate(np.full(int(0.15 * FS), step_v))
    final = np.mean(y[-int(0.02 * FS):])
    assert final == pytest.approx(15.0, abs=0.1)
    overshoot, settling = _overshoot_and_settling(y, FS)
    assert overshoot == pytest.approx(50.8, abs=1.0), "paper, Table I: 50.8 %"
    assert settling == pytest.approx(0.038, abs=0.003), "NOTES.md: about 38 ms (Table I: > 28.5 ms)"


def test_bouc_wen_still_gives_the_paper_loop_when_selected():
    """The shipped Bouc-Wen section keeps its tuning: 15 um, 18.6 % (the lag is tuned for the
    operator law, so its step overshoots a little more: about 52 %)."""
    from piezo_hil.numerics.hysteresis import hysteresis_percent

    p = _law("bouc_wen")
    n = int(2 * FS)
    u = 40.0 * np.sin(2 * np.pi * np.arange(n) / FS)
    y = CantileverPlant(p, FS, seed=5).simulate(u)
    loop = slice(n // 2, n)
    assert np.ptp(y[loop]) / 2 == pytest.approx(15.0, abs=0.3)
    assert hysteresis_percent(u[loop], y[loop]) == pytest.approx(18.6, abs=0.6)
    y = CantileverPlant(p, FS, seed=6).simulate(np.full(int(0.15 * FS), 38.25))
    overshoot, _ = _overshoot_and_settling(y, FS)
    assert np.mean(y[-int(0.02 * FS):]) == pytest.approx(15.0, abs=0.1)
    assert overshoot == pytest.approx(52.2, abs=1.0)


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(("section", "field", "value", "match"), [
    ("amplifier", "gain_v_per_v", 3.0, r"amplifier\.gain_v_per_v: .*less than or equal to 2.*got 3\.0"),
    ("amplifier", "time_constant_s", 0.0, r"amplifier\.time_constant_s: .*greater than 0.*got 0\.0"),
    ("amplifier", "v_min_v", 10.0, r"amplifier\.v_min_v: .*less than or equal to 0"),
    ("hysteresis.operators", "alpha", 1.0, r"hysteresis\.operators\.alpha: .*less than 1"),
    ("hysteresis.operators", "n_operators", 0, r"hysteresis\.operators\.n_operators: .*greater than or equal to 1"),
    ("hysteresis.operators", "weight_decay_v", -5.0, r"hysteresis\.operators\.weight_decay_v: .*greater than 0"),
    ("hysteresis.bouc_wen", "alpha", 1.0, r"hysteresis\.bouc_wen\.alpha: .*less than 1"),
    ("hysteresis.bouc_wen", "gamma_per_v", 0.05,
     r"gamma_per_v=0\.05 must satisfy \|gamma_per_v\| < beta_per_v=0\.03"),
    ("hysteresis", "law", "preisach", r"hysteresis\.law: Input should be 'operators' or 'bouc_wen' \(got 'preisach'\)"),
    ("dynamics", "zeta", -0.1, r"dynamics\.zeta: .*greater than or equal to 0"),
    ("sensor", "range_max_um", -200.0, r"range_min_um=-100\.0 must be below range_max_um=-200\.0"),
    ("creep", "fractions", [0.001], r"fractions has 1 elements but time_constants_s has 2"),
    ("hysteresis", "alpha", 0.5, r"hysteresis\.alpha: unknown field; valid fields are bouc_wen, cubic_per_um2, "
                                 r"law, operators, quadratic_per_um"),
    ("hysteresis.operators", "beta_per_v", 0.03, r"hysteresis\.operators\.beta_per_v: unknown field; valid fields "
                                                 r"are alpha, d_um_per_v, n_operators"),
])
def test_bad_parameters_name_field_value_and_bound(section, field, value, match):
    data = _params().model_dump()
    table = data
    for part in section.split("."):
        table = table[part]
    table[field] = value
    with pytest.raises(ConfigError, match=match):
        CantileverParams.from_mapping(data, "test")


def test_non_monotonic_static_curve_is_rejected():
    data = _params().model_dump()
    data["hysteresis"]["quadratic_per_um"] = 0.04
    with pytest.raises(ConfigError, match=r"quadratic_per_um=0\.04 .*decrease at q=.*bound > 0"):
        CantileverParams.from_mapping(data)


def test_sample_rate_bounds():
    with pytest.raises(ConfigError, match=r"sample_rate_hz: 500\.0 is outside \[1000, 1e\+06\] Hz"):
        CantileverPlant(_params(), 500.0)


def test_config_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = 1\n[amplifier\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_cantilever_config(bad)
    bad.write_text("seed = -3\n")
    with pytest.raises(ConfigError, match=r"bad\.toml\.seed: must be an integer >= 0 \(got -3\)"):
        load_cantilever_config(bad)
    bad.write_text("[dynamics]\nomega_n_rad_s = 1e9\n")
    with pytest.raises(ConfigError, match=r"bad\.toml\.dynamics\.omega_n_rad_s: .*less than or equal to 100000"):
        load_cantilever_config(bad)
