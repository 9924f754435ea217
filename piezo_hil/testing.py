"""The harness shared by the tests and the benchmark: daemons in subprocesses, ports, sinks, models.

- :func:`free_port`: a TCP port free on loopback, for a daemon's or a plant's endpoint;
- :class:`DaemonProcess`: ``python -m piezo_hil.cli serve`` in a subprocess, its output read
  on threads (kept, and optionally written to a log file), stopped with SIGTERM;
- :class:`MemorySink`: a :class:`~piezo_hil.loop.LoopSink` that keeps every block and callback;
- :func:`make_model`: a small compensation model (6 operators, the paper's D(s)).

Nothing here is used by the daemon itself; it starts real processes on loopback the way a
lab does, so tests and benchmarks exercise the shipped command line.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any, Callable

import numpy as np

from piezo_hil.errors import RecordingError
from piezo_hil.loop.sink import NullSink

__all__ = ["free_port", "DaemonProcess", "RouterProcess", "ConsoleProcess", "MemorySink", "make_model"]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DaemonProcess:
    """``python -m piezo_hil.cli serve`` in a subprocess, its stdout and stderr read on threads.

    Parameters
    ----------
    config : Path, optional
        ``--config`` file; default the daemon's own default.
    *extra : str
        More arguments of ``serve`` (``--no-pace``, ``--connect EP``, ...).
    rig, runs, listen : optional
        ``--rig``, ``--runs`` and ``--listen``; kept as :attr:`rig`, :attr:`runs` and
        :attr:`endpoint`.
    log_path : Path, optional
        Also write every output line to this file.
    cwd, preexec_fn, env
        As for :class:`subprocess.Popen`; ``env`` is added to this process's environment
        (with ``PYTHONUNBUFFERED=1``).

    Attributes
    ----------
    proc : subprocess.Popen
    stdout, stderr : list of str
        The lines read so far.
    """

    command = "serve"
    """The ``piezo-hil`` subcommand run."""

    def __init__(self, config: Path | None = None, *extra: str, rig: str | None = None, runs: Path | None = None,
                 listen: str | None = None, log_path: Path | None = None, cwd: Path | None = None,
                 preexec_fn: Callable[[], None] | None = None, env: dict[str, str] | None = None,
                 prefix: list[str] | None = None) -> None:
        cmd = list(prefix or []) + [sys.executable, "-m", "piezo_hil.cli", self.command]
        for flag, value in (("--config", config), ("--rig", rig), ("--runs", runs), ("--listen", listen)):
            if value is not None:
                cmd += [flag, str(value)]
        cmd += list(extra)
        self.rig, self.runs, self.endpoint = rig, runs, listen
        self.log_path = log_path
        self._log: IO[str] | None = open(log_path, "w") if log_path is not None else None
        self._log_lock = threading.Lock()
        self.proc = subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, preexec_fn=preexec_fn,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self.lines: queue.Queue[str] = queue.Queue()
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._readers = [threading.Thread(target=self._read, args=(self.proc.stdout, self.stdout, True), daemon=True),
                         threading.Thread(target=self._read, args=(self.proc.stderr, self.stderr, False), daemon=True)]
        for t in self._readers:
            t.start()

    def _read(self, stream, sink: list[str], signal_lines: bool) -> None:
        for line in stream:
            sink.append(line)
            if self._log is not None:
                with self._log_lock:
                    self._log.write(line)
                    self._log.flush()
            if signal_lines:
                self.lines.put(line)

    @property
    def pid(self) -> int:
        """The daemon's process id."""
        return self.proc.pid

    def wait_serving(self, timeout_s: float = 90.0) -> str:
        """Wait for the ``serving`` line on stdout; that line.

        Raises
        ------
        AssertionError
            If the daemon exits first (with its stderr) or ``timeout_s`` passes.
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None:
                    raise AssertionError(f"daemon exited with {self.proc.returncode}: {''.join(self.stderr)}")
                continue
            if "serving" in line:
                return line
        raise AssertionError("the daemon did not start serving")

    def client(self, timeout_s: float = 90.0, **options: Any):
        """A :class:`piezo_hil.client.Client` of this daemon once it is listening and alive.

        A client session (Zenoh client mode) needs the daemon's endpoint open, so this retries
        until it is. ``options`` go to ``Client``.

        Raises
        ------
        RuntimeError
            If the daemon exits first or ``timeout_s`` passes (with the tail of its output).
        """
        from piezo_hil.service.client import Client
        from piezo_hil.service.client import DaemonUnreachable

        deadline = time.monotonic() + timeout_s
        c = None
        while c is None or not c.alive(0.5):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                if c is not None:
                    c.close()
                raise RuntimeError(f"daemon {self.rig} did not come alive (exit status {self.proc.poll()}):\n"
                                   f"{self.log_tail()}")
            if c is None:
                try:
                    c = Client(self.rig, self.endpoint, **options)
                except DaemonUnreachable:  # not listening yet
                    pass
            time.sleep(0.05)
        return c

    def stop(self, timeout_s: float = 30.0, *, check: bool = True) -> int:
        """SIGTERM and wait; the exit status.

        After ``timeout_s`` the daemon is killed; then :class:`subprocess.TimeoutExpired` is
        raised if ``check``, else the status of the kill is returned.
        """
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
            if check:
                self._close_log()
                raise
        self._close_log()
        return rc

    def kill(self) -> None:
        """SIGKILL (a crash: no ramp, no file closed) and reap."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(30)
        self._close_log()

    def _close_log(self) -> None:
        for t in self._readers:  # the pipes close with the process: the readers finish
            t.join(5.0)
        with self._log_lock:
            if self._log is not None:
                self._log.close()
                self._log = None

    def rss_kb(self) -> int:
        """Resident memory (VmRSS, kB) from /proc."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    def log_tail(self, lines: int = 20) -> str:
        """The last ``lines`` lines of output (stdout, then stderr)."""
        return "".join((self.stdout + self.stderr)[-lines:]).rstrip("\n")

    def __enter__(self) -> DaemonProcess:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop(60.0, check=False)


class RouterProcess(DaemonProcess):
    """``python -m piezo_hil.cli router`` in a subprocess (``config``: ``--config``, ``listen``: ``--listen``)."""

    command = "router"


class ConsoleProcess(DaemonProcess):
    """``python -m piezo_hil.cli web --rig RIG --connect DAEMON --listen 127.0.0.1:PORT`` in a subprocess.

    ``rig=None`` gives ``--all``. :meth:`wait_serving` waits for its ``serving http://...`` line;
    :attr:`url` is the page (the rig list with ``--all``).
    """

    command = "web"

    def __init__(self, rig: str | None, daemon_endpoint: str, port: int, *extra: str, **kw: Any) -> None:
        more = ("--all",) if rig is None else ()
        super().__init__(None, *more, "--connect", daemon_endpoint, "--listen", f"127.0.0.1:{port}", *extra,
                         rig=rig, **kw)
        self.port = port
        self.url = f"http://127.0.0.1:{port}/" + ("" if rig is None else f"rig/{rig}")


class MemorySink(NullSink):
    """Keeps every block and every callback of a :class:`~piezo_hil.loop.ControlLoop` (a real sink, in memory).

    Parameters
    ----------
    fail_open : bool
        ``open_run`` raises :class:`~piezo_hil.errors.RecordingError`, as a daemon's does
        when its runs folder is not writable.
    """

    def __init__(self, fail_open: bool = False) -> None:
        self.blocks: list[tuple] = []
        self.runs: list[dict] = []
        self.commands: list[dict] = []
        self.faults: list[dict] = []
        self.events: list[dict] = []
        self.statuses: list[dict] = []
        self.fail_open = fail_open
        self.lock = threading.Lock()

    def on_block(self, k, ref, shaped, volt, defl, flags):
        with self.lock:
            self.blocks.append((k, ref.copy(), shaped.copy(), volt.copy(), defl.copy(), flags.copy()))

    def open_run(self, label, first_sample, models):
        if self.fail_open:
            raise RecordingError("runs folder /nowhere is not writable: Permission denied")
        self.runs.append({"label": label, "first": first_sample, "last": None, "models": models})
        return f"mem://{label}/{len(self.runs)}"

    def close_run(self, last_sample, reason, stats):
        self.runs[-1]["last"] = last_sample
        self.runs[-1]["reason"] = reason

    def on_command(self, record):
        self.commands.append(record)

    def on_fault(self, fault):
        self.faults.append(fault)

    def on_event(self, event):
        self.events.append(event)

    def on_status(self, status):
        self.statuses.append(status)

    def on_stats(self, stats):
        pass

    def signals(self) -> dict[str, np.ndarray]:
        """Every block so far, concatenated: ``sample`` and one array per signal and ``flags``."""
        with self.lock:
            blocks = list(self.blocks)
        names = ("sample", "reference_um", "shaped_um", "voltage_v", "deflection_um", "flags")
        out = {name: np.concatenate([b[i] for b in blocks]) for i, name in enumerate(names) if i}
        out["sample"] = np.concatenate([np.arange(b[0], b[0] + len(b[1])) for b in blocks])
        return out

    def wait_for_sample(self, k: int, timeout_s: float = 10.0) -> None:
        """Wait until a block holding sample ``k`` (or a later one) has arrived.

        Raises
        ------
        AssertionError
            After ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.blocks and self.blocks[-1][0] + len(self.blocks[-1][1]) > k:
                    return
            time.sleep(0.005)
        raise AssertionError(f"the loop did not reach sample {k} within {timeout_s} s")


def make_model(gain_um_per_v: float = 0.375, provenance: dict[str, Any] | None = None):
    """A small :class:`~piezo_hil.modelfile.CompensationModel`: 6 PI operators, D(s) of the paper.

    Parameters
    ----------
    gain_um_per_v : float
        Linear gain (um/V).
    provenance : dict, optional
        Default ``{"tool": "piezo_hil.testing"}``.
    """
    from piezo_hil.numerics.dynamics import SecondOrder
    from piezo_hil.numerics.hysteresis import PIModel
    from piezo_hil.edges.modelfile import CompensationModel

    r = np.array([0.0, 5.0, 10.0, 15.0, 20.0, 25.0])
    h = np.array([0.24, 0.05, 0.04, 0.03, 0.02, 0.01])
    return CompensationModel(PIModel(r, h), SecondOrder(3092.0, 0.029), (-40.0, 40.0), (-15.0, 15.0),
                             gain_um_per_v, dict(provenance or {"tool": "piezo_hil.testing"}))
