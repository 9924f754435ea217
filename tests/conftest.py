"""Shared machinery of the reliability tests (issue 6), and the opt-in soak target.

Soak tests (``@pytest.mark.soak``) take many minutes: they are skipped unless pytest is
given ``--soak`` or a ``-m`` expression that selects them (``pytest -m soak``).

The helpers start real daemons on loopback the way a lab does: ``python -m piezo_hil.cli
serve`` with a config written here (a free port, a rig of its own, a temporary runs
folder), or a :class:`~piezo_hil.daemon.Daemon` in a thread of this process when a test
must reach its driver (fault injection). Clients use the public :class:`piezo_hil.client.Client`.
Import them with ``from tests.conftest import ...``; the process harness itself
(``free_port``, ``DaemonProcess``, ``MemorySink``, ``make_model``) is :mod:`piezo_hil.testing`,
shared with the benchmark.
"""

from __future__ import annotations

import json
import threading
import time
import tomllib
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from piezo_hil.testing import DaemonProcess as _DaemonProcess
from piezo_hil.testing import free_port  # noqa: F401  (re-exported: tests import it from here)

ROOT = Path(__file__).resolve().parent.parent
FS = 20_000.0
BLOCK = 20


# ----------------------------------------------------------------------------- soak opt-in


def pytest_addoption(parser):
    parser.addoption("--soak", action="store_true", default=False,
                     help="run the long real-time soak tests (@pytest.mark.soak); same as -m soak")


def _soak_selected(config) -> bool:
    if config.getoption("--soak"):
        return True
    expr = config.getoption("-m") or ""
    return "soak" in expr and "not soak" not in expr


def pytest_collection_modifyitems(config, items):
    if _soak_selected(config):
        return
    skip = pytest.mark.skip(reason="soak test: opt-in with `pytest --soak` or `pytest -m soak`")
    for item in items:
        if "soak" in item.keywords:
            item.add_marker(skip)


# ----------------------------------------------------------------------------- configs


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (str, Path)):
        return json.dumps(str(v))
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else json.dumps(k)


def to_toml(data: dict[str, Any], _prefix: str = "") -> str:
    """TOML text of nested dicts of scalars and lists (enough for daemon configs)."""
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{_prefix}{_toml_key(k)}"
            lines.append(f"\n[{name}]")
            lines.append(to_toml(v, name + "."))
    return "\n".join(line for line in lines if line != "")


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def daemon_config(tmp: Path, rig: str, port: int, overrides: dict[str, Any] | None = None,
                  base: str = "daemon_sim.toml") -> Path:
    """Write ``tmp/daemon-<rig>.toml``: a shipped config, this rig and port, the shipped model.

    The shared machine stalls for tens of ms under load, so the overrun buffer is 500 ms
    and the I/O watchdog 2 s unless ``overrides`` say otherwise (the tests that provoke
    those faults stall far longer).
    """
    data = tomllib.loads((ROOT / "configs" / base).read_text())
    data["model"] = str(ROOT / "configs" / "model_sim.json")
    data["rig"] = rig
    data["runs_dir"] = str(tmp / "runs")
    data["zenoh"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    data = _merge(data, {"overrun": {"buffer_ms": 500.0}, "watchdog": {"io_timeout_ms": 2000.0}})
    data = _merge(data, overrides or {})
    path = tmp / f"daemon-{rig}.toml"
    path.write_text(to_toml(data) + "\n")
    return path


# ----------------------------------------------------------------------------- daemons


class DaemonProcess(_DaemonProcess):
    """:class:`piezo_hil.testing.DaemonProcess` (``serve --config FILE``) started in the repository root."""

    def __init__(self, config: Path, *extra: str, **kw: Any) -> None:
        super().__init__(config, *extra, **{"cwd": ROOT, **kw})


class InProcessDaemon:
    """A :class:`~piezo_hil.daemon.Daemon` serving from a thread of this process (its driver reachable)."""

    def __init__(self, config: Path, overrides: dict[str, Any] | None = None) -> None:
        from piezo_hil.edges.config import load_config
        from piezo_hil.service.daemon import Daemon

        self.config = load_config(config, overrides)
        self.daemon = Daemon.from_config(self.config)
        self.rc: list[int] = []
        self.thread = threading.Thread(target=lambda: self.rc.append(self.daemon.serve(install_signals=False)),
                                       name="in-process-daemon", daemon=True)

    @property
    def driver(self):
        return self.daemon.loop.driver

    def __enter__(self) -> "InProcessDaemon":
        self.thread.start()
        assert self.daemon.started.wait(90), "the in-process daemon did not start"
        return self

    def __exit__(self, *exc) -> None:
        self.daemon.stop("test done")
        self.thread.join(60)
        assert not self.thread.is_alive(), "the in-process daemon did not stop"


class Observer:
    """A :class:`piezo_hil.client.Client` that also keeps every status (and optionally telemetry)."""

    def __init__(self, port: int, rig: str, telemetry: bool = False, **client_kw: Any) -> None:
        from piezo_hil.service.client import Client

        self.client = Client(rig, f"tcp/127.0.0.1:{port}", **client_kw)
        self.rig = rig
        self.statuses: list[dict] = []
        self.telemetry: list[bytes] = []
        self._subs = [self.client.subscribe_status(self.statuses.append)]
        if telemetry:
            self._subs.append(self.client.subscribe_telemetry(self.telemetry.append, raw=True))

    def send(self, command: dict | str | bytes, timeout: float = 10.0) -> dict:
        return self.client.command(command, timeout)

    def mark(self) -> int:
        """How many statuses were kept so far (for :meth:`wait_status`'s ``since``)."""
        return len(self.statuses)

    def wait_status(self, predicate: Callable[[dict], bool], timeout_s: float = 20.0, what: str = "a status",
                    since: int | None = None) -> dict:
        """The first status published after :meth:`mark` returned ``since`` (default: now) matching ``predicate``."""
        deadline = time.monotonic() + timeout_s
        i = len(self.statuses) if since is None else since
        while time.monotonic() < deadline:
            while i < len(self.statuses):
                s = self.statuses[i]
                i += 1
                if predicate(s):
                    return s
            time.sleep(0.01)
        raise AssertionError(f"timed out waiting for {what}; last status: {self.statuses[-1:] or None}")

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self.client.close()


def wait_for(predicate: Callable[[], Any], timeout_s: float = 20.0, what: str = "condition", step_s: float = 0.02):
    """Poll ``predicate`` until truthy; its value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(step_s)


# ----------------------------------------------------------------------------- checks


def closed_run(path: str | Path, timeout_s: float = 30.0):
    """The :class:`~piezo_hil.runfile.RunFile` once the daemon has finished writing it (footer present)."""
    from piezo_hil.edges.runfile import RunFile

    def done():
        if not Path(path).exists():
            return None
        run = RunFile(path)
        return run if not run.truncated else None

    return wait_for(done, timeout_s, f"run {path} to be closed")


def telemetry_arrays(payloads: list[bytes]) -> dict[str, np.ndarray]:
    """Telemetry blocks merged by sample index: ``sample`` and one array per signal (gaps stay gaps)."""
    from piezo_hil.edges import telemetry as T

    blocks = sorted((T.decode_block(p) for p in list(payloads)), key=lambda b: b["first_sample"])
    out: dict[str, list] = {k: [] for k in ("sample", *T.SIGNALS, "flags")}
    seen = -1
    for b in blocks:
        n = len(b["flags"])
        if b["first_sample"] <= seen:
            continue
        out["sample"].append(np.arange(b["first_sample"], b["first_sample"] + n))
        for name in (*T.SIGNALS, "flags"):
            out[name].append(np.asarray(b[name]))
        seen = b["first_sample"] + n - 1
    return {k: (np.concatenate(v) if v else np.empty(0)) for k, v in out.items()}


def assert_limits(voltage: np.ndarray, v_min: float, v_max: float, slew_v_per_s: float, fs: float = FS,
                  start_v: float | None = None) -> None:
    """Every sample inside ``[v_min, v_max]`` and every step within the slew limit (float32-recorded)."""
    v = np.asarray(voltage, dtype=np.float64)
    assert v.size, "no samples"
    assert v.min() >= v_min and v.max() <= v_max, f"voltage {v.min()}..{v.max()} V outside [{v_min}, {v_max}] V"
    if start_v is not None:
        v = np.concatenate(([start_v], v))
    dv = np.abs(np.diff(v))
    # float32 rounding of the recorded voltage (~4e-6 V at 45 V) on top of the per-sample bound
    bound = slew_v_per_s / fs + 1e-5
    assert dv.max() <= bound, f"slew {dv.max()} V/sample at sample {int(np.argmax(dv))} > {slew_v_per_s / fs} V/sample"


def assert_ramped_to_zero(samples: dict[str, Any], fault_sample: int, ramp_samples: int,
                          block: int = BLOCK) -> int:
    """Check the ramp after a fault detected in the block at ``fault_sample``, sample by sample.

    From the block after detection at the latest, ``|voltage|`` never grows, and it is
    0 V from ``fault_sample + block + ramp_samples`` on (``safety.ramp_ms`` plus the
    detecting block). Returns the index of the first 0 V sample.
    """
    first = samples["first_sample"]
    v = np.asarray(samples["voltage_v"], dtype=np.float64)
    i_f = fault_sample - first
    assert 0 <= i_f < v.size, f"fault sample {fault_sample} outside the recorded {first}..{first + v.size - 1}"
    end = i_f + block + ramp_samples
    after = np.abs(v[i_f + block:])
    assert after.size, "nothing recorded after the fault"
    assert np.all(np.diff(after) <= 1e-6), "|voltage| grew during the ramp to 0 V"
    zeros = np.flatnonzero(after == 0.0)
    assert zeros.size, f"the output never reached 0 V (last {v[-1]} V)"
    first_zero = i_f + block + int(zeros[0])
    assert first_zero <= end, (f"0 V reached {first_zero - i_f} samples after the fault, later than "
                               f"{block} + {ramp_samples} (one block + safety.ramp_ms)")
    assert np.all(v[first_zero:] == 0.0), "the output left 0 V after the ramp"
    print(f"[ramp] 0 V {first_zero - i_f} samples after the fault block's first sample (from {v[i_f]:.2f} V)")
    return first + first_zero


@pytest.fixture(scope="module")
def browser():
    """A headless Debian Chromium driven by Playwright, one per test module (tests/web_helpers.py)."""
    from tests.web_helpers import launch_browser

    pw, browser = launch_browser()
    try:
        yield browser
    finally:
        browser.close()
        pw.stop()
