"""Daemons, clients and telemetry counters of the benchmark, on :mod:`piezo_hil.testing`.

Every daemon runs with its own free loopback port, rig name and runs folder, writes its
output to ``<workdir>/<rig>.log`` and is stopped with SIGTERM at the end of its ``with``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from piezo_hil.testing import DaemonProcess, free_port
from piezo_hil.bench.common import _log


def _daemon(workdir: Path, rig: str, *, no_pace: bool = False, connect: str | None = None,
            config: Path | None = None) -> DaemonProcess:
    """``piezo-hil serve`` in a subprocess: own port, rig and runs folder; SIGTERM at the end of ``with``."""
    extra = ["--no-pace"] if no_pace else []
    if connect:
        extra += ["--connect", connect]
    return DaemonProcess(config, *extra, rig=rig, runs=workdir / f"runs-{rig}",
                         listen=f"tcp/127.0.0.1:{free_port()}", log_path=workdir / f"{rig}.log")


def _client(d: DaemonProcess):
    return d.client()


def _command(c, cmd: dict[str, Any]) -> dict[str, Any]:
    reply = c.command(cmd, timeout=10.0)
    if not reply.get("ok"):
        raise RuntimeError(f"command {cmd} refused: {reply.get('error')}")
    return reply


_ARM_FAULTS: list[str] = []


def _arm(c, label: str, tries: int = 3) -> dict[str, Any]:
    """Arm and check, a few blocks later, that the loop is still armed.

    Opening the run file runs on the loop thread; when it takes longer than the overrun
    buffer the loop faults at once. Each such fault is kept in ``_ARM_FAULTS`` (reported as
    ``arm_faults``) and the arm retried, so the part can still measure.
    """
    for _ in range(tries):
        reply = _command(c, {"type": "arm", "label": label})
        time.sleep(0.05)
        st = c.status()
        if st["state"] == "armed":
            return reply
        cause = (st.get("fault") or {}).get("cause", st["state"])
        _ARM_FAULTS.append(f"{label}: {cause}")
        _log(f"arm faulted: {cause}; arming again")
    raise RuntimeError(f"the daemon faulted after each of {tries} arms: {_ARM_FAULTS[-tries:]}")


class _TelemetryCounter:
    """Counts telemetry blocks, their samples and gaps; keeps (first_sample, arrival time) when asked.

    An unpaced daemon publishes several loop blocks per telemetry block, so what was received
    is counted in samples.
    """

    def __init__(self, keep_times: bool = False) -> None:
        self.blocks = 0
        self.samples = 0
        self.gaps = 0
        self.next: int | None = None
        self.times: dict[int, float] | None = {} if keep_times else None

    def __call__(self, payload: bytes) -> None:
        from piezo_hil.edges.telemetry import peek_block

        t = time.monotonic()
        k, _, n = peek_block(payload)
        if self.next is not None and k != self.next:
            self.gaps += 1
        self.next = k + n
        self.blocks += 1
        self.samples += n
        if self.times is not None:
            self.times[k] = t
