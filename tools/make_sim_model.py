"""Write ``configs/model_sim.json``: the default daemon's model, identified from the simulator.

The model is produced by the project's own identification code
(:func:`piezo_hil.demo.identify_simulated`: a 40 V / 1 Hz sine and a 40 V step,
measured through the simulated laser sensor), never copied from the simulator's
truth parameters. Re-run after changing ``configs/sim_cantilever.toml``::

    python tools/make_sim_model.py [--out configs/model_sim.json] [--sample-rate 20000]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import subprocess
from pathlib import Path

from piezo_hil.apps.demo import identify_simulated
from piezo_hil.edges.modelfile import save_model
from piezo_hil.paths import config_path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=config_path("model_sim.json"))
    ap.add_argument("--sample-rate", type=float, default=20_000.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    model, _ = identify_simulated(args.sample_rate, args.seed)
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
        "git_commit": commit,
    })
    save_model(model, args.out)
    print(f"wrote {args.out}: omega_n {model.dynamics.omega_n:.1f} rad/s, zeta {model.dynamics.zeta:.4f}, "
          f"PI {model.pi.n_operators} operators, fit rms {model.provenance['pi_fit_rms_um']:.4f} um")


if __name__ == "__main__":
    main()
