"""Learning's table (issue 12, item 4): rms error per trial of ``piezo-hil learn`` on a 7.5 um sine.

    python tools/learn_table.py [--hz 10 --hz 50 --hz 150] [--iterations 6] [--gain 0.7]

For the shipped truth and a truth off the model (omega_n +3 %, zeta x1.1, amplifier lag +5 %),
a daemon (``piezo-hil serve --no-pace``, the shipped config and a copy of the shipped model in a
temporary folder) learns each frequency through :func:`piezo_hil.apps.learn.learn`, as the
command line does: trial 0 is the preview's input, each later one the learned update. Printed:
rms error against the target (lead-in and settling included) in % of its range, per trial,
and the replay of the kept input measured the same way (played twice, the second measured).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from piezo_hil.apps.rig import Rig, local_run
from piezo_hil.apps.learn import LearnPlan, learn, sine_spec
from piezo_hil.edges.runfile import RunFile
from piezo_hil.formatting import text_table
from piezo_hil.paths import config_path
from piezo_hil.service.client import Client
from piezo_hil.testing import DaemonProcess, free_port

TRUTHS = {
    "shipped truth": "",
    "omega_n +3 %, zeta x1.1, lag +5 %": "\n[driver.options.dynamics]\nomega_n_rad_s = 3184.76\nzeta = 0.0319\n"
                                          "[driver.options.amplifier]\ntime_constant_s = 4.152541e-4\n",
}


def _daemon(tmp: Path, truth: str) -> DaemonProcess:
    shutil.copy(config_path("model_sim.json"), tmp / "model.json")
    text = config_path("daemon_sim.toml").read_text().replace(
        'model = "model_sim.json"', f"model = {json.dumps(str(tmp / 'model.json'))}").replace(
        "io_timeout_ms = 100.0", "io_timeout_ms = 2000.0")
    (tmp / "daemon.toml").write_text(text + truth)
    port = free_port()
    return DaemonProcess(tmp / "daemon.toml", "--no-pace", rig=f"learntable{port}", runs=tmp / "runs",
                         listen=f"tcp/127.0.0.1:{port}")


def _replay_percent(client, name: str, u: np.ndarray, target: np.ndarray) -> float:
    rig = Rig(client, 10.0, lambda line: None)
    rig.send({"type": "arm", "label": "replay"})
    for _ in range(2):
        rig.motion({"type": "step", "target_um": float(u[0])}, 0.02, "step")
        reply = rig.motion({"type": "replay", "name": name}, 0.01, "replay")
    run = rig.send({"type": "disarm"})["run"]
    rig.wait_rest("disarm")
    k0 = int(reply["sample"])
    y = RunFile(local_run(run, None)).read_samples(k0, k0 + u.size)["deflection_um"]
    e = target - np.asarray(y, dtype=np.float64)
    return 100.0 * float(np.sqrt(np.mean(e * e))) / float(np.ptp(target))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hz", type=float, action="append", help="sine frequencies (default 10, 50, 150)")
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--gain", type=float, default=0.7)
    a = p.parse_args()
    plan = LearnPlan(iterations=a.iterations, gain=a.gain)
    rows = []
    for truth_name, truth in TRUTHS.items():
        with tempfile.TemporaryDirectory(prefix="learn-table-") as tmp:
            d = _daemon(Path(tmp), truth)
            try:
                d.wait_serving()
                with Client(d.rig, d.endpoint) as c:
                    for f in a.hz or [10.0, 50.0, 150.0]:
                        name = f"sine{f:g}hz"
                        res = learn(c, name, sine_spec(7.5, f), plan, timeout_s=10.0)
                        trials = [r["rms_error_percent"] for r in res.figures["iterations"]]
                        replay = _replay_percent(c, name, res.input_um, res.target_um)
                        rows.append((truth_name, f"{f:g}", " ".join(f"{x:.3f}" for x in trials),
                                     f"{res.figures['best_iteration']}", f"{replay:.3f}",
                                     f"{trials[0] / res.figures['best_rms_error_percent']:.1f}x"))
                        print(f"{truth_name}, {f:g} Hz: {rows[-1][2]} (kept {rows[-1][3]}, replay {rows[-1][4]})",
                              file=sys.stderr, flush=True)
            finally:
                d.stop()
    print(text_table(("truth", "sine Hz", "rms error % of range, trial 0 (preview) .. last", "kept",
                      "replay %", "preview / learned"), rows))


if __name__ == "__main__":
    main()
