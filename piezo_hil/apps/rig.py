"""The daemon as a procedure drives it (calibrate, learn): commands, waits in loop samples, its finished run files."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

from piezo_hil.errors import CommandError, RecordingError


_MCAP_MAGIC = b"\x89MCAP0\r\n"


class Rig:
    """Commands to one daemon, and waits measured in loop samples (paced or not)."""

    def __init__(self, client, timeout_s: float, log: Callable[[str], None]) -> None:
        self.client = client
        self.timeout_s = float(timeout_s)
        self.log = log
        st = self.status()
        self.fs = float(st["sample_rate_hz"])
        self._last = (int(st["sample"]), time.monotonic())
        self.rate = self.fs

    def send(self, cmd: dict[str, Any]) -> dict[str, Any]:
        reply = self.client.command(cmd, timeout=self.timeout_s)
        if reply.get("ok") is not True:
            raise CommandError(f"the daemon refused {_short(cmd)}: {reply.get('error', reply)}")
        return reply

    def status(self) -> dict[str, Any]:
        st = self.client.status(self.timeout_s)
        if st.get("ok") is False:
            raise CommandError(f"status: {st.get('error')}")
        return st

    def free_status(self, who: str) -> dict[str, Any]:
        """The status of a daemon ``who`` (a procedure: calibrate, learn) may take over: disarmed, at rest, no fault."""
        st = self.status()
        if st["state"] == "fault":
            raise CommandError(f"the daemon is in fault ({(st.get('fault') or {}).get('cause', '')}): see what "
                               f"happened, then clear it (piezo-hil send disarm) and {who} again")
        if st["state"] != "disarmed" or st.get("ramping"):
            raise CommandError(f"the daemon is {st['state']}{' (ramping)' if st.get('ramping') else ''}: {who} needs "
                               "the rig to itself; disarm it first (piezo-hil send disarm)")
        return st

    def _observe(self, st: dict[str, Any]) -> None:
        k, t = int(st["sample"]), time.monotonic()
        k0, t0 = self._last
        if t - t0 > 1e-3 and k > k0:
            self.rate = max(self.fs / 10.0, (k - k0) / (t - t0))
        self._last = (k, t)

    def wait_sample(self, target: int, what: str) -> dict[str, Any]:
        """Wait until the loop has produced sample ``target`` while staying armed."""
        st = self.status()
        self._observe(st)
        left = target - int(st["sample"])
        deadline = time.monotonic() + 3.0 * max(left, 0) / self.fs + 10.0
        while True:
            if st["state"] != "armed":
                cause = (st.get("fault") or st.get("last_fault") or {}).get("cause", "")
                raise CommandError(f"{what}: the daemon left the armed state ({st['state']}"
                                   f"{': ' + cause if cause else ''}) at sample {st['sample']}")
            left = target - int(st["sample"])
            if left <= 0:
                return st
            if time.monotonic() > deadline:
                raise CommandError(f"{what}: the loop did not reach sample {target} in time "
                                   f"(at {st['sample']}, {self.rate:.0f} samples/s)")
            # unpaced, the rate swings with the machine's load: short naps keep the overshoot small
            cap = 0.5 if self.rate < 1.5 * self.fs else 0.02
            time.sleep(min(cap, max(0.001, 0.9 * left / self.rate)))
            st = self.status()
            self._observe(st)

    def motion(self, cmd: dict[str, Any], after_s: float, what: str) -> dict[str, Any]:
        """Send a motion command and wait until its program ended ``after_s`` ago."""
        reply = self.send(cmd)
        end = int(reply.get("end_sample", reply["sample"]))
        self.wait_sample(end + int(round(after_s * self.fs)), what)
        return reply

    def wait_rest(self, what: str) -> dict[str, Any]:
        """Wait until disarmed with the output ramp finished (reload_model needs it)."""
        deadline = time.monotonic() + self.timeout_s + 10.0
        while True:
            st = self.status()
            if st["state"] != "armed" and not st.get("ramping"):
                return st
            if time.monotonic() > deadline:
                raise CommandError(f"{what}: the daemon is still {st['state']}"
                                   f"{' and ramping' if st.get('ramping') else ''}")
            time.sleep(0.002 if self.rate > 2 * self.fs else 0.02)


def _short(cmd: dict[str, Any]) -> str:
    if "points_um" in cmd:
        cmd = {**cmd, "points_um": f"[{len(cmd['points_um'])} points]"}
    return json.dumps(cmd)


def local_run(path: str, runs_dir: Path | None, timeout_s: float = 30.0) -> Path:
    """The daemon's run file here, once it is finished (footer written on its closing thread)."""
    candidates = [Path(path)]
    if runs_dir is not None:
        candidates.insert(0, Path(runs_dir) / Path(path).name)
    deadline = time.monotonic() + timeout_s
    while True:
        for p in candidates:
            try:
                with open(p, "rb") as f:
                    f.seek(-len(_MCAP_MAGIC), 2)
                    if f.read() == _MCAP_MAGIC:
                        return p
            except OSError:
                continue
        if time.monotonic() > deadline:
            where = " or ".join(str(p) for p in candidates)
            raise RecordingError(f"run file {where} not found or not finished within {timeout_s:g} s; calibrate and "
                                 "learn read the daemon's runs: run them on the daemon's machine, or give --runs DIR")
        time.sleep(0.02)
