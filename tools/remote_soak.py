"""Soak the shipped remote-plant setup: ``piezo-hil plant`` + ``serve --config configs/daemon_remote.toml``.

Starts both processes on free loopback ports (a rig name and a runs folder of their own,
everything else as shipped), arms, and commands steps and sines for ``--duration-s``
(default 600 s) while it polls the daemon's status every second. A fault is recorded
with its cause and the rig is re-armed, so the count says how often it happened.
Prints one JSON summary and exits 0 when there was no fault and no lost sample, 1
otherwise (2 if the setup did not start)::

    .venv/bin/python tools/remote_soak.py                     # 10 minutes, the shipped config
    .venv/bin/python tools/remote_soak.py --duration-s 60 --set pacing.realtime_priority=0

``--set PATH=VALUE`` (repeatable; VALUE is JSON, else a string) overrides one config
entry, e.g. ``block_size=100`` or ``driver.options.block_timeout_ms=50``, to compare
settings; the plant runs at the daemon's ``pacing.realtime_priority``. A control process sleeps 1 ms at a time and counts the gaps over 20 ms it
sees itself (``machine_stalls``): a fault that coincides with one was the machine's.
The same check is ``tests/test_remote_soak.py`` (opt-in: ``pytest -m soak``).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

__all__ = ["remote_soak", "main"]

_MONITOR = """
import sys, time
end = time.monotonic() + float(sys.argv[1])
last = time.monotonic()
n = 0
worst = 0.0
while last < end:
    time.sleep(0.001)
    now = time.monotonic()
    if now - last > 0.02:
        n += 1
        worst = max(worst, now - last)
    last = now
print(n, worst * 1000.0, flush=True)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _to_toml(data: dict[str, Any], prefix: str = "") -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{prefix}{k}]")
            lines.append(_to_toml(v, f"{prefix}{k}."))
    return "\n".join(line for line in lines if line)


def _parse_set(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        path, sep, value = item.partition("=")
        if not sep or not path:
            raise SystemExit(f"remote_soak: --set {item!r}: expected PATH=VALUE (e.g. overrun.buffer_ms=50)")
        try:
            parsed = json.loads(value)
        except ValueError:
            parsed = value
        node = out
        parts = path.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = parsed
    return out


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _write_config(config: Path, folder: Path, rig: str, port: int, plant_ep: str,
                  overrides: dict[str, Any]) -> Path:
    data = tomllib.loads(config.read_text())
    model = Path(data.get("model", "model_sim.json"))
    data["model"] = str(model if model.is_absolute() else (config.resolve().parent / model).resolve())
    data["rig"] = rig
    data["runs_dir"] = str(folder / "runs")
    data.setdefault("zenoh", {})["listen"] = [f"tcp/127.0.0.1:{port}"]
    opts = data.setdefault("driver", {}).setdefault("options", {})
    opts.update(rig=rig, connect=[plant_ep], listen=[], open_timeout_s=max(120.0, opts.get("open_timeout_s", 0.0)))
    data = _merge(data, overrides)
    path = folder / "daemon_remote_soak.toml"
    path.write_text(_to_toml(data) + "\n")
    return path


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far (s), from /proc (nan where there is none)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def remote_soak(duration_s: float = 600.0, config: str | Path = ROOT / "configs" / "daemon_remote.toml",
                overrides: dict[str, Any] | None = None, folder: str | Path | None = None,
                command_every_s: float = 0.5, log=None) -> dict[str, Any]:
    """Run the plant and the daemon, armed and commanded for ``duration_s``; the figures.

    Parameters
    ----------
    duration_s : float
        Armed time (s), after the start-up.
    config : path
        The daemon config (default the shipped ``configs/daemon_remote.toml``); rig, ports,
        runs folder and the plant endpoint are replaced, everything else is kept.
    overrides : dict, optional
        Nested config entries to change (``{"overrun": {"buffer_ms": 50.0}}``).
    folder : path, optional
        Where the config and runs go (default: a new temporary folder).
    command_every_s : float
        A step or a sine every this long.
    log : callable, optional
        Called with a progress line about every 10 s.

    Returns
    -------
    dict
        ``faults`` (count), ``fault_causes``, ``lost_samples``, ``overruns``, ``worst_lateness_ms``,
        ``late_blocks``, ``blocks``, ``lateness_us`` (percentiles), ``round_trip_us_max`` /
        ``_mean``, ``lost_blocks`` (driver), ``commands_sent`` / ``_refused``, ``machine_stalls``
        (gaps over 20 ms a control process saw) and ``machine_worst_stall_ms``,
        ``load_average`` (start, end), ``cpu_percent`` of the plant and the daemon process
        (of one core, while armed) and the config used.
    """
    from piezo_hil.service.client import Client

    folder = Path(folder) if folder is not None else Path(tempfile.mkdtemp(prefix="remote-soak-"))
    folder.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    plant_ep = f"tcp/127.0.0.1:{_free_port()}"
    rig = f"soak{port}"
    cfg_path = _write_config(Path(config), folder, rig, port, plant_ep, overrides or {})
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    py = [sys.executable, "-m", "piezo_hil.cli"]
    # the plant is scheduled like the daemon (pacing.realtime_priority), as the config's header says
    rt = tomllib.loads(cfg_path.read_text()).get("pacing", {}).get("realtime_priority", 0)
    plant_err = open(folder / "plant.log", "w")
    serve_err = open(folder / "serve.log", "w")
    plant = subprocess.Popen([*py, "plant", "--rig", rig, "--listen", plant_ep, "--rt-priority", str(rt)],
                             cwd=ROOT, env=env,
                             stdout=subprocess.DEVNULL, stderr=plant_err)
    serve = subprocess.Popen([*py, "serve", "--config", str(cfg_path)], cwd=ROOT, env=env,
                             stdout=serve_err, stderr=subprocess.STDOUT)
    monitor = None
    client = None
    out: dict[str, Any] = {"config": str(cfg_path), "overrides": overrides or {}, "duration_s": duration_s,
                           "load_average": [os.getloadavg()[0]]}
    try:
        client = Client(rig, f"tcp/127.0.0.1:{port}")
        if not client.wait_alive(180.0):
            raise RuntimeError(f"the daemon did not come up; see {folder / 'serve.log'}")
        # the status reply comes once the loop runs (the driver opened the plant's stream)
        deadline = time.monotonic() + 120.0
        while True:
            try:
                st = client.status(5.0)
                if st.get("driver", {}).get("ok"):
                    break
            except Exception:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the daemon's remote driver did not come up; see {folder / 'serve.log'}")
            time.sleep(0.2)
        time.sleep(2.0)  # let the loop settle
        base = client.status(5.0)["loop"]
        monitor = subprocess.Popen([sys.executable, "-c", _MONITOR, str(duration_s)], stdout=subprocess.PIPE,
                                   text=True)
        arm = client.command({"type": "arm", "label": "remote-soak"}, 10.0)
        if not arm.get("ok"):
            raise RuntimeError(f"arm refused: {arm}")
        rng = random.Random(13)
        cpu0 = {"plant": _cpu_s(plant.pid), "daemon": _cpu_s(serve.pid)}
        t0 = time.monotonic()
        next_cmd = next_poll = next_log = t0
        sent = refused = 0
        causes: list[str] = []
        seen_faults = base["faults"]
        while (now := time.monotonic()) - t0 < duration_s:
            if now >= next_cmd:
                next_cmd += command_every_s
                if rng.random() < 0.5:
                    cmd = {"type": "step", "target_um": round(rng.uniform(-12.0, 12.0), 3)}
                else:
                    cmd = {"type": "sine", "amplitude_um": round(rng.uniform(0.5, 6.0), 3),
                           "frequency_hz": round(rng.uniform(1.0, 200.0), 2),
                           "offset_um": round(rng.uniform(-4.0, 4.0), 3), "cycles": round(rng.uniform(1.0, 20.0), 1)}
                sent += 1
                reply = client.command(cmd, 10.0)
                refused += not reply.get("ok")
            if now >= next_poll:
                next_poll += 1.0
                st = client.status(10.0)
                if st["loop"]["faults"] > seen_faults:
                    seen_faults = st["loop"]["faults"]
                    fault = st.get("fault") or st.get("last_fault") or {}
                    causes.append(f"{fault.get('kind')}: {fault.get('cause')} "
                                  f"(t={now - t0:.1f} s, load {os.getloadavg()[0]:.2f})")
                    if log:
                        log(f"FAULT {causes[-1]}")
                    if st["state"] == "fault":
                        time.sleep(0.1)
                        client.command({"type": "arm", "label": "remote-soak-rearm"}, 10.0)
                if log and now >= next_log:
                    next_log += 10.0
                    lp = st["loop"]
                    log(f"t={now - t0:5.0f} s  state={st['state']}  faults={lp['faults'] - base['faults']}  "
                        f"lost={lp['lost_samples'] - base['lost_samples']}  worst={lp['worst_lateness_us'] / 1e3:.1f} ms  "
                        f"late={lp['late_blocks'] - base['late_blocks']}  load={os.getloadavg()[0]:.2f}")
            time.sleep(max(0.0, min(next_cmd, next_poll) - time.monotonic()))
        st = client.status(10.0)
        elapsed = time.monotonic() - t0
        cpu = {name: round(100.0 * (_cpu_s(p.pid) - cpu0[name]) / elapsed, 1)
               for name, p in (("plant", plant), ("daemon", serve))}
        client.command({"type": "disarm"}, 10.0)
        lp, dd = st["loop"], st["driver"]["details"]
        out.update(
            faults=lp["faults"] - base["faults"], fault_causes=causes,
            lost_samples=lp["lost_samples"] - base["lost_samples"], overruns=lp["overruns"] - base["overruns"],
            worst_lateness_ms=lp["worst_lateness_us"] / 1e3, lateness_us=lp["lateness_us"],
            late_blocks=lp["late_blocks"] - base["late_blocks"], blocks=lp["blocks"] - base["blocks"],
            io_us_max=lp["io_us_max"], work_us_mean=lp["work_us_mean"],
            round_trip_us_max=dd.get("round_trip_us_max"), round_trip_us_mean=dd.get("round_trip_us_mean"),
            lost_blocks=dd.get("lost_blocks"), commands_sent=sent, commands_refused=refused,
            block_size=st["block_size"], state_at_end=st["state"], cpu_percent=cpu,
        )
    finally:
        if monitor is not None:
            try:  # it ends by itself after duration_s; it prints its figures on the way out
                text = monitor.communicate(timeout=30)[0].split()
                if len(text) == 2:
                    out["machine_stalls"], out["machine_worst_stall_ms"] = int(text[0]), float(text[1])
            except subprocess.TimeoutExpired:
                monitor.kill()
                monitor.wait()
        if client is not None:
            client.close()
        _stop(serve)
        _stop(plant)
        plant_err.close()
        serve_err.close()
        out["load_average"].append(os.getloadavg()[0])
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line; exit 0 with no fault and no lost sample, 1 otherwise, 2 if it did not start."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration-s", type=float, default=600.0, help="armed time (default 600 s)")
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "daemon_remote.toml")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", help="override a config entry")
    p.add_argument("--folder", type=Path, help="where the config, logs and runs go (default: a temporary folder)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    args = p.parse_args(argv)
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    try:
        out = remote_soak(args.duration_s, args.config, _parse_set(args.set), args.folder, log=log)
    except RuntimeError as exc:
        print(f"remote_soak: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2))
    return 0 if out.get("faults") == 0 and out.get("lost_samples") == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
