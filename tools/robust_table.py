"""The robustness table of issue 12: 15 um steps over the truth's omega_n, zeta and lag box, the model kept.

    python tools/robust_table.py [--model configs/model_sim.json] [--chain full|paper]
                                 [--shaper zvd --shaper robust --shaper robust:vibration_percent=0.7]

Rows: every (omega_n, zeta, lag) factor of the truth; columns: the shapers (overshoot % / 2 %
settling ms); then each shaper's worst case and peak voltage. ``--chain`` is the daemon's
``compensation.chain`` (default ``full``: lag model -> PI inverse -> lag inverse).
"""

from __future__ import annotations

import argparse

from piezo_hil.apps import demo_robust as D
from piezo_hil.edges.modelfile import load_model
from piezo_hil.formatting import text_table


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="configs/model_sim.json")
    p.add_argument("--chain", choices=("paper", "full"), default="full")
    p.add_argument("--shaper", action="append", help="name[:option=value,...] (default zvd and robust)")
    p.add_argument("--sample-rate", type=float, default=20_000.0)
    a = p.parse_args()
    model = load_model(a.model)
    fs = a.sample_rate
    designs = []
    for spec in a.shaper or ["zvd", "robust"]:
        name, _, opts = spec.partition(":")
        options = {k: float(v) for k, v in (o.split("=") for o in opts.split(",") if o)}
        designs.append((spec, D.design(name, model, **options)))
    cells: dict[tuple, dict] = {}
    for spec, sh in designs:
        for r in D.robustness_table(model, fs, [sh], chain=a.chain):
            cells[(spec, r["omega_factor"], r["zeta_factor"], r["lag_factor"])] = r
    keys = sorted({k[1:] for k in cells})
    body = [(f"omega x{w:g}, zeta x{z:g}, lag x{l:g}",
             *[f"{cells[(s, w, z, l)]['overshoot_percent']:.2f} / {cells[(s, w, z, l)]['settling_time_ms']:.2f}"
               for s, _ in designs]) for w, z, l in keys]
    worst = [(s, max(cells[(s, *k)]["overshoot_percent"] for k in keys),
              max(cells[(s, *k)]["settling_time_ms"] for k in keys),
              max(cells[(s, *k)]["peak_voltage_v"] for k in keys), sh.duration * 1e3) for s, sh in designs]
    body.append(("worst case", *[f"{o:.2f} / {t:.2f}" for _, o, t, _, _ in worst]))
    body.append(("peak |V| / duration ms", *[f"{v:.1f} / {d:.3f}" for _, _, _, v, d in worst]))
    print(f"model {a.model} (lag {model.amplifier_lag_s * 1e3:.3f} ms), chain {a.chain}, 15 um steps, +-45 V, "
          "20 V/sample; overshoot % / 2 % settling ms")
    print(text_table(("truth", *[s for s, _ in designs]), body, right_align=False))


if __name__ == "__main__":
    main()
