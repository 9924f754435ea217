"""The identified hysteresis against the simulator's truth on minor loops, and the demo's staircase.

For each threshold exponent ``p`` (the identified PI's thresholds ``r_i = A (i / n)^p``; 1 is the
uniform grid) and each truth (the shipped one; issue 11's rehearsal truth the model was never
fitted to; the truth's play operators on other grids and densities), the full model is identified as ``tools/make_sim_model.py`` does (the demo's sine and
step through the simulated sensor, :func:`piezo_hil.apps.demo_accuracy.identify_full`), then:

- minor loops: from several turning points, an excursion of ``dV`` back the other way; the
  model's static output (the tracker: amplifier lag, asymmetric PI; no creep) minus the truth's
  static deflection (the plant's state, creep off, no noise), as the change since the turning
  point (the minor loop's shape) and absolute (what a compensated step rests off by), in nm;
- the demo's staircase (``piezo-hil demo --json``'s ``accuracy``, the full chain) and its 1 Hz sine.

    python tools/minor_loops.py [--exponents 1 1.5 2] [--truth shipped unseen] [--json out.json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from drivers._cantilever import CantileverPlant
from drivers.sim import create as create_sim
from piezo_hil.apps import demo
from piezo_hil.apps import demo_accuracy as da
from piezo_hil.stages.tracker import Tracker

FS = 20_000.0
TRUTHS = {  # as tests/test_demo_accuracy.py's: the shipped truth and issue 11's rehearsal truth
    "shipped": {},
    "unseen": {"hysteresis": {"quadratic_per_um": 0.0105},
               "creep": {"fractions": [0.01, 0.01], "time_constants_s": [1.0, 20.0]},
               "dynamics": {"omega_n_rad_s": 8000.0, "zeta": 0.05}, "amplifier": {"time_constant_s": 2.0e-4}},
}
# the truth's own play operators regridded (the identification must not rely on the shipped p = 1.5):
# uniform, 24 of them, a flatter density; and p = 2.5, 48, a steeper one
TRUTHS["uniform"] = {"hysteresis": {"operators": {"threshold_exponent": 1.0, "n_operators": 24, "weight_decay_v": 40.0}}}
TRUTHS["dense"] = {"hysteresis": {"operators": {"threshold_exponent": 2.5, "n_operators": 48, "weight_decay_v": 10.0}}}
#: the history to each turning point (V, from rest) and the excursion's direction from it
TURNS = {
    "rest, up (virgin curve)": ([0.0], +1),
    "0 -> 28.8 -> 0 V, up": ([28.8, 0.0], +1),
    "0 -> 40 V, down": ([40.0], -1),
    "0 -> -40 V, up": ([-40.0], +1),
    "0 -> 30 -> 10 V, up": ([30.0, 10.0], +1),
    "0 -> -30 -> 20 V, down": ([-30.0, 20.0], -1),
}
EXCURSIONS_V = (0.25, 0.5, 0.925, 1.5, 2.5, 4.0, 6.0, 10.0, 16.0, 24.0)


def _path(points) -> np.ndarray:
    """Ramps (2 V/ms at most, 2000 samples at least) through ``points`` from 0 V, each held 0.1 s."""
    out, v = [], 0.0
    for p in points:
        n = max(2000, int(abs(p - v) / 2e3 * FS))
        out += [np.linspace(v, p, n), np.full(2000, p)]
        v = p
    return np.concatenate(out)


def _static(params, model, volts) -> tuple[float, float]:
    """(truth, model) static deflection (um) at the end of ``volts``."""
    plant = CantileverPlant(params, FS)
    y = np.empty(volts.size)
    plant.step_block(volts, y)
    tr = Tracker(model.pi, FS, asymmetric=model.asymmetric, lag_s=model.amplifier_lag_s)
    tr.process(volts, np.empty(volts.size))
    return plant.state["static_um"], tr.output()


def minor_loops(truth: dict, model) -> list[dict]:
    """Per turning point and excursion: model minus truth (nm), since the turning point and absolute."""
    params = create_sim({**truth, "creep": {"enabled": False}}).params
    rows = []
    for name, (points, sign) in TURNS.items():
        s0, m0 = _static(params, model, _path(points))
        for dv in EXCURSIONS_V:
            s, m = _static(params, model, _path([*points, points[-1] + sign * dv]))
            rows.append({"turn": name, "excursion_v": dv, "delta_nm": 1e3 * ((m - m0) - (s - s0)),
                         "absolute_nm": 1e3 * (m - s), "truth_delta_um": s - s0})
    return rows


def evaluate(truth_name: str, exponent: float, seed: int = 1) -> dict:
    rig = demo._SimCantilevers(FS, seed, truth=TRUTHS[truth_name] or None)
    classical, ident = demo._identify(rig, FS)
    full = da.identify_full(rig, FS, ident["u_sine"], ident["y_sine"], threshold_exponent=exponent)
    acc = da.run_accuracy(rig, classical, full, FS)
    return {"truth": truth_name, "exponent": exponent, "thresholds": [float(r) for r in full.pi.thresholds],
            "fit_rms_um": full.provenance["pi_fit_rms_um"], "minor": minor_loops(TRUTHS[truth_name], full),
            "staircase": [r for r in acc["accuracy"] if r["model"] == "full"],
            "sine": [r for r in acc["sine_accuracy"] if r["model"] == "full"][0]}


def _summary(res: dict) -> str:
    m = res["minor"]
    def worst(lo, hi, key):
        return max(abs(r[key]) for r in m if lo <= r["excursion_v"] <= hi)
    def rms(key):
        return float(np.sqrt(np.mean([r[key] ** 2 for r in m])))
    st = res["staircase"]
    return (f"{res['truth']:8s} p={res['exponent']:<4g} fit rms {res['fit_rms_um'] * 1e3:4.1f} nm | max |delta| nm "
            f"<=1 V {worst(0, 1, 'delta_nm'):4.1f}, 1.5-4 V {worst(1.5, 4, 'delta_nm'):4.1f}, 6-24 V {worst(6, 24, 'delta_nm'):4.1f}"
            f", rms {rms('delta_nm'):4.1f} | max |absolute| nm <=1 V {worst(0, 1, 'absolute_nm'):4.1f}, 1.5-4 V "
            f"{worst(1.5, 4, 'absolute_nm'):4.1f}, 6-24 V {worst(6, 24, 'absolute_nm'):4.1f}, rms {rms('absolute_nm'):4.1f}"
            f" | staircase max |err| {max(abs(r['error_um']) for r in st) * 1e3:5.1f} nm"
            f" ({max(abs(r['error_percent']) for r in st):.3f} %) | sine peak {res['sine']['tracking_peak_percent']:.3f} %")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--exponents", type=float, nargs="+", default=[1.0, 1.5, 2.0])
    ap.add_argument("--truth", nargs="+", choices=sorted(TRUTHS), default=["shipped", "unseen"])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--table", action="store_true", help="also print every minor-loop row")
    ap.add_argument("--json", help="write every result to this file")
    args = ap.parse_args()
    results = []
    for t in args.truth:
        for p in args.exponents:
            res = evaluate(t, p, args.seed)
            results.append(res)
            print(_summary(res), flush=True)
            if args.table:
                for r in res["minor"]:
                    print(f"    {r['turn']:24s} {r['excursion_v']:6.3f} V: delta {r['delta_nm']:+7.2f} nm, "
                          f"absolute {r['absolute_nm']:+7.2f} nm")
                print("    staircase (um): " + ", ".join(f"{r['target_um']:+.3f}: {1e3 * r['error_um']:+.1f} nm"
                                                       for r in res["staircase"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
