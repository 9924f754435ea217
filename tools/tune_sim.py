"""Measure the simulated cantilever's characterisation against the paper's numbers (and tune it).

Runs the paper's experiments on ``drivers._cantilever.CantileverPlant`` built from
``configs/sim_cantilever.toml`` (or ``--config``):

- a 40 V, 1 Hz sine (3 cycles from rest): amplitude of the steady loop and the
  hysteresis percent (largest vertical gap between the branches / peak-to-peak);
- the voltage step that gives 15 um (virgin loading curve, found by bisection):
  overshoot, 2 % settling time, and omega_n / zeta fitted to the free oscillation
  once the amplifier lag has died out.

Every measurement is this file's own (independent of the project's identification
code); where ``piezo_hil.hysteresis`` / ``piezo_hil.analysis`` exist their numbers
are printed too. ``--search`` adjusts the selected hysteresis law's scale and
width (``hysteresis.<law>.d_um_per_v`` and ``hysteresis.<law>.alpha``, for
``law = "operators"`` or ``"bouc_wen"``) and ``amplifier.time_constant_s`` (the
other parameters fixed) to hit the targets, and prints the values to write into
the TOML. ``--law`` measures (or tunes) the other law of the same file::

    python tools/tune_sim.py [--config PATH] [--sample-rate 20000] [--law operators|bouc_wen] [--search]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
from scipy.optimize import brentq, curve_fit

from drivers._cantilever import LAWS, CantileverParams, CantileverPlant, load_cantilever_config
from piezo_hil.paths import config_path

TARGETS = {
    "amplitude_um": 15.0,        # +-40 V sine -> about +-15 um
    "hysteresis_percent": 18.6,  # at 1 Hz, 40 V
    "overshoot_percent": 50.8,   # 15 um step, uncompensated (Table I)
    "settling_ms": 38.0,         # 2 % band (NOTES.md, with the 0.43 ms amplifier)
    "omega_n_rad_s": 3092.0,
    "zeta": 0.029,
}


def _noiseless(params: CantileverParams) -> CantileverParams:
    return params.model_copy(update={"sensor": params.sensor.model_copy(update={"noise_sigma_um": 0.0,
                                                                                 "resolution_um": 0.0})})


def hysteresis_percent_own(u: np.ndarray, y: np.ndarray, grid: int = 2000) -> float:
    """Largest |ascending - descending| over the common voltage range, / ptp(y), in %."""
    du = np.diff(u)
    up, dn = du > 0, du < 0
    ua, ya = u[1:][up], y[1:][up]
    ud, yd = u[1:][dn], y[1:][dn]
    ia, id_ = np.argsort(ua), np.argsort(ud)
    lo, hi = max(ua.min(), ud.min()), min(ua.max(), ud.max())
    g = np.linspace(lo, hi, grid)[1:-1]
    gap = np.abs(np.interp(g, ua[ia], ya[ia]) - np.interp(g, ud[id_], yd[id_]))
    return 100.0 * gap.max() / np.ptp(y)


def sine_experiment(params: CantileverParams, fs: float, amplitude_v: float = 40.0,
                    frequency_hz: float = 1.0, cycles: int = 3) -> dict:
    """Steady-loop amplitude and hysteresis of the sine drive (last ``cycles - 1`` cycles)."""
    plant = CantileverPlant(_noiseless(params), fs)
    n = int(round(cycles * fs / frequency_hz))
    u = amplitude_v * np.sin(2 * np.pi * frequency_hz * np.arange(n) / fs)
    y = plant.simulate(u, noiseless=True)
    steady = slice(int(round(fs / frequency_hz)), n)
    us, ys = u[steady], y[steady]
    return {"u": us, "y": ys, "amplitude_um": np.ptp(ys) / 2, "offset_um": (ys.max() + ys.min()) / 2,
            "hysteresis_percent": hysteresis_percent_own(us, ys)}


def static_after_step(params: CantileverParams, fs: float, step_v: float) -> float:
    """Quasi-static deflection (um) a step of ``step_v`` from rest settles at (creep excluded)."""
    plant = CantileverPlant(_noiseless(params), fs)
    plant.simulate(np.full(int(0.02 * fs), step_v), noiseless=True)
    return plant.state["static_um"]


def step_experiment(params: CantileverParams, fs: float, target_um: float = 15.0,
                    duration_s: float = 0.2) -> dict:
    """Overshoot, settling and the fitted (omega_n, zeta) of the step that gives ``target_um``."""
    step_v = brentq(lambda v: static_after_step(params, fs, v) - target_um, 1.0,
                    params.amplifier.v_max_v / params.amplifier.gain_v_per_v)
    plant = CantileverPlant(_noiseless(params), fs)
    n = int(round(duration_s * fs))
    y = plant.simulate(np.full(n, step_v), noiseless=True)
    t = np.arange(n) / fs
    final = y[-int(0.02 * fs):].mean()
    outside = np.nonzero(np.abs(y - final) > 0.02 * abs(final))[0]
    settling = t[outside[-1] + 1] if len(outside) else 0.0
    # free oscillation after the amplifier lag (>= 12 time constants): y = f + A e^{-s t} cos(wd t + phi)
    k0 = int(math.ceil(12 * params.amplifier.time_constant_s * fs))
    tf, yf = t[k0:], y[k0:]
    wd0 = params.dynamics.omega_n_rad_s  # start from the nominal value; the fit must move it if wrong
    popt, _ = curve_fit(lambda tt, f, a, s, wd, ph: f + a * np.exp(-s * tt) * np.cos(wd * tt + ph),
                        tf, yf, p0=[final, -final, 100.0, wd0 * 1.01, 0.0], maxfev=20000)
    _, _, sigma, wd, _ = popt
    wn = math.hypot(wd, sigma)
    return {"t": t, "y": y, "step_v": step_v, "final_um": final,
            "overshoot_percent": 100 * (y.max() - final) / final, "settling_ms": 1e3 * settling,
            "omega_n_rad_s": wn, "zeta": sigma / wn}


def measure(params: CantileverParams, fs: float) -> dict:
    sine = sine_experiment(params, fs)
    step = step_experiment(params, fs)
    return {"sine": sine, "step": step}


def with_law(params: CantileverParams, law: str) -> CantileverParams:
    """The same parameters with ``hysteresis.law`` set to ``law``."""
    data = params.model_dump()
    data["hysteresis"]["law"] = law
    return CantileverParams.model_validate(data)


def _with(params: CantileverParams, d: float, alpha: float, tau: float) -> CantileverParams:
    """``params`` with the selected law's ``d_um_per_v`` and ``alpha`` and the amplifier lag replaced."""
    data = params.model_dump()
    data["hysteresis"][params.hysteresis.law].update({"d_um_per_v": d, "alpha": alpha})
    data["amplifier"]["time_constant_s"] = tau
    return CantileverParams.model_validate(data)


def search(params: CantileverParams, fs: float) -> CantileverParams:
    """Fixed-point search: alpha for the hysteresis %, d for the amplitude, tau for the overshoot."""
    law = params.hysteresis.active
    d, alpha, tau = law.d_um_per_v, law.alpha, params.amplifier.time_constant_s
    for it in range(8):
        alpha = brentq(lambda a: sine_experiment(_with(params, d, a, tau), fs)["hysteresis_percent"]
                       - TARGETS["hysteresis_percent"], 0.02, 0.95, xtol=1e-5)
        amp = sine_experiment(_with(params, d, alpha, tau), fs)["amplitude_um"]
        d *= TARGETS["amplitude_um"] / amp
        tau = brentq(lambda tt: step_experiment(_with(params, d, alpha, tt), fs)["overshoot_percent"]
                     - TARGETS["overshoot_percent"], 1e-4, 1e-3, xtol=1e-8)
        print(f"  iteration {it}: d_um_per_v={d:.6f} alpha={alpha:.6f} time_constant_s={tau:.6e}")
        if abs(amp - TARGETS["amplitude_um"]) < 1e-4:
            break
    return _with(params, d, alpha, tau)


def _project_numbers(sine: dict, step: dict) -> list[str]:
    lines = []
    try:
        from piezo_hil.numerics.hysteresis import hysteresis_percent
        lines.append(f"  piezo_hil.hysteresis.hysteresis_percent: {hysteresis_percent(sine['u'], sine['y']):.2f} %")
    except ImportError:
        lines.append("  (piezo_hil.hysteresis not available)")
    try:
        from piezo_hil.analysis import step_metrics
        m = step_metrics(step["t"], step["y"])
        lines.append(f"  piezo_hil.analysis.step_metrics: overshoot {m.overshoot_percent:.2f} %, "
                     f"settling {1e3 * m.settling_time_s:.2f} ms")
    except ImportError:
        lines.append("  (piezo_hil.analysis.step_metrics not available)")
    try:
        from piezo_hil.numerics.dynamics import identify_second_order
        k0 = int(np.argmax(step["t"] >= 0.0))
        fit = identify_second_order(step["t"][k0:], step["y"][k0:])
        lines.append(f"  piezo_hil.dynamics.identify_second_order: omega_n {fit.omega_n:.1f} rad/s, "
                     f"zeta {fit.zeta:.4f}")
    except ImportError:
        lines.append("  (piezo_hil.dynamics not available)")
    except Exception as exc:  # a fit failing on this data is worth seeing, not fatal here
        lines.append(f"  piezo_hil.dynamics.identify_second_order failed: {exc}")
    return lines


def report(params: CantileverParams, fs: float) -> None:
    r = measure(params, fs)
    sine, step = r["sine"], r["step"]
    rows = [
        ("amplitude at +-40 V, 1 Hz (um)", sine["amplitude_um"], TARGETS["amplitude_um"]),
        ("hysteresis at 40 V, 1 Hz (%)", sine["hysteresis_percent"], TARGETS["hysteresis_percent"]),
        ("step overshoot, 15 um (%)", step["overshoot_percent"], TARGETS["overshoot_percent"]),
        ("2 % settling time (ms)", step["settling_ms"], TARGETS["settling_ms"]),
        ("omega_n from the step (rad/s)", step["omega_n_rad_s"], TARGETS["omega_n_rad_s"]),
        ("zeta from the step", step["zeta"], TARGETS["zeta"]),
    ]
    print(f"sample rate {fs:g} Hz")
    print(f"{'quantity':34s} {'measured':>10s} {'target':>10s}")
    for name, got, want in rows:
        print(f"{name:34s} {got:10.4f} {want:10.4f}")
    print(f"loop offset (um): {sine['offset_um']:.3f};  step voltage for 15 um: {step['step_v']:.3f} V")
    print("\n".join(_project_numbers(sine, step)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=config_path("sim_cantilever.toml"))
    ap.add_argument("--sample-rate", type=float, default=20_000.0)
    ap.add_argument("--law", choices=LAWS, help="hysteresis law to use (default: the file's)")
    ap.add_argument("--search", action="store_true", help="tune the law's d and alpha and the amplifier lag")
    args = ap.parse_args()
    params, _ = load_cantilever_config(args.config)
    if args.law is not None:
        params = with_law(params, args.law)
    print(f"hysteresis law: {params.hysteresis.law}")
    if args.search:
        params = search(params, args.sample_rate)
        law, amp = params.hysteresis.active, params.amplifier
        print(f"[hysteresis.{params.hysteresis.law}] d_um_per_v = {law.d_um_per_v:.6g}, alpha = {law.alpha:.6g}")
        print(f"[amplifier] time_constant_s = {amp.time_constant_s:.6g}")
    report(params, args.sample_rate)


if __name__ == "__main__":
    main()
