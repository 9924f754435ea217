"""Write ``configs/model_sim.json``: the default daemon's model, identified from the simulator.

The model is produced by the project's own identification code
(:func:`piezo_hil.demo.identify_simulated`: a 40 V / 1 Hz sine and a 40 V step,
measured through the simulated laser sensor; then
:func:`piezo_hil.apps.demo_accuracy.identify_full`: the asymmetric PI on the same sine and the
creep from a 40 V step held 20 s; the mode and the amplifier lag refitted through the identified
hysteresis, :mod:`piezo_hil.numerics.lag_refit`), never copied from the simulator's truth parameters.
Re-run after changing ``configs/sim_cantilever.toml``::

    python tools/make_sim_model.py [--out configs/model_sim.json] [--sample-rate 20000] [--classical]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import subprocess
from pathlib import Path

from piezo_hil.apps.demo import _SimCantilevers, _identify
from piezo_hil.apps.demo_accuracy import identify_full
from piezo_hil.edges.modelfile import save_model
from piezo_hil.paths import config_path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=config_path("model_sim.json"))
    ap.add_argument("--sample-rate", type=float, default=20_000.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--classical", action="store_true",
                    help="the paper's model only (classical PI, no creep), as before issue 11")
    args = ap.parse_args()
    rig = _SimCantilevers(float(args.sample_rate), args.seed)
    model, ident = _identify(rig, float(args.sample_rate))
    if not args.classical:
        model = identify_full(rig, float(args.sample_rate), ident["u_sine"], ident["y_sine"])
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent, check=False).stdout.strip()
    except OSError:
        commit = ""
    model.provenance.update({
        "created_by": "tools/make_sim_model.py",
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "plant": "drivers.sim with configs/sim_cantilever.toml",
        "seed": args.seed,
        "command": "python tools/make_sim_model.py" + (" --classical" if args.classical else ""),
        "git_commit": commit,
    })
    save_model(model, args.out)
    creep = model.provenance.get("creep")
    print(f"wrote {args.out}: omega_n {model.dynamics.omega_n:.1f} rad/s, zeta {model.dynamics.zeta:.4f}, "
          f"lag {1e3 * model.amplifier_lag_s:.3f} ms, {model.provenance['hysteresis_model']}, "
          f"{model.pi.n_operators} operators, fit rms {model.provenance['pi_fit_rms_um']:.4f} um"
          + ("" if creep is None else f", creep {creep['drift_percent']:.3f} % over {creep['horizon_s']:g} s"))


if __name__ == "__main__":
    main()
