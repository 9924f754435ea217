"""The shortest worst-case 2 % settling ANY input the loop can send reaches on the lagged linear part.

    python tools/robust_bound.py [--model configs/model_sim.json] [--config configs/daemon_sim.toml]
                                 [--step-um 15] [--only NAME]

A thin front of :func:`piezo_hil.analysis.settling_bound.settling_bound` over the truths of
``tools/robust_table.py`` (the simulator's omega_n, zeta and lag scaled by the issue's factors),
the input a staircase at the config's sample rate within the deflection the model reaches inside
the config's voltage limits and within its slew limit (times the model's largest slope). Rows:
the issue's box (27 corners) at 1 % and 2 % overshoot, omega_n alone, positive changes only (a
shaper of positive impulses) at 1 % and at the 0.8 % ``robust`` designs for (its
OVERSHOOT_MARGIN); each with the smallest peak input that reaches it. A lower bound
for the full chain, whose linear part this is.
"""

from __future__ import annotations

import argparse
import time

from piezo_hil.analysis.settling_bound import model_reach, plant_box, settling_bound
from piezo_hil.apps.demo_robust import TRUTH
from piezo_hil.edges.config import load_config
from piezo_hil.edges.modelfile import load_model
from piezo_hil.formatting import text_table

ROWS = {  # name: (omega, zeta, lag factors, overshoot %, positive only)
    "box": ((0.9, 1.0, 1.1), (0.5, 1.0, 2.0), (0.9, 1.0, 1.1), 1.0, False),
    "box_overshoot_2": ((0.9, 1.0, 1.1), (0.5, 1.0, 2.0), (0.9, 1.0, 1.1), 2.0, False),
    "omega_only": ((0.9, 1.0, 1.1), (1.0,), (1.0,), 1.0, False),
    "box_positive": ((0.9, 1.0, 1.1), (0.5, 1.0, 2.0), (0.9, 1.0, 1.1), 1.0, True),
    "box_positive_overshoot_0.8": ((0.9, 1.0, 1.1), (0.5, 1.0, 2.0), (0.9, 1.0, 1.1), 0.8, True),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="configs/model_sim.json")
    p.add_argument("--config", default="configs/daemon_sim.toml")
    p.add_argument("--step-um", type=float, default=15.0)
    p.add_argument("--only", choices=tuple(ROWS), action="append")
    a = p.parse_args()
    model, config = load_model(a.model), load_config(a.config)
    fs, lim = config.sample_rate_hz, config.limits
    reach = model_reach(model, lim.v_min, lim.v_max)
    span = (reach.low_um / a.step_um, reach.high_um / a.step_um)
    slew = reach.slope_um_per_v * lim.slew_v_per_s / fs / a.step_um
    body = []
    for name in a.only or ROWS:
        wf, zf, lf, over, positive = ROWS[name]
        plants = plant_box(TRUTH["omega_n_rad_s"], TRUTH["zeta"], TRUTH["time_constant_s"], wf, zf, lf)
        t0 = time.perf_counter()
        b = settling_bound(plants, fs, overshoot_percent=over, input_range=span, max_increment=slew, positive=positive)
        body.append((name, str(len(plants)), f"{over:g}", "yes" if positive else "no", f"{b.settle_s * 1e3:.3f}",
                     f"{(b.settle_samples - 1) / fs * 1e3:.3f}", f"{100 * b.peak:.1f}",
                     f"{time.perf_counter() - t0:.1f}"))
    print(f"{a.step_um:g} um step at {fs:g} Hz; input within [{reach.low_um:.2f}, {reach.high_um:.2f}] um (the model "
          f"within [{lim.v_min:g}, {lim.v_max:g}] V), changes <= {slew * a.step_um:.2f} um/sample "
          f"({lim.slew_v_per_s / fs:g} V x {reach.slope_um_per_v:.3f} um/V); 2 % band")
    print(text_table(("box", "plants", "overshoot %", "positive", "settled from ms", "step_metrics > ms",
                      "peak input % of step", "s"), body, right_align=False))


if __name__ == "__main__":
    main()
