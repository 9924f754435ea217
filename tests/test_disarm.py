"""The emergency stop at the loop: ``disarm`` is never shed, never queued behind other
commands, and final (issue 9, findings 3 and 4).

The loop runs in a thread (unpaced unless said) with the simulated cantilever and a memory
sink, as in ``tests/test_loop.py``; commands go through ``submit_nowait`` as the daemon's
do. The daemon-level tests (real Zenoh, a flooding client) are in
``tests/test_emergency_stop.py``.

A disarm and re-arm lose none of the actuator's state (paced, so both histories last as long):
the same 10 um -> 0 V -> 2 um history armed throughout ends the 2 um hold within 1.5 nm of the
one through disarm, ramp, idle and arm, on the shipped truth and on one the model was not fitted to.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from drivers.sim import create as create_sim
from piezo_hil.edges.modelfile import load_model
from piezo_hil.numerics.creep import CreepModel
from piezo_hil.paths import config_path
from piezo_hil.edges.commands import parse_command
from tests.test_loop import FS, N, MemorySink, PreparingSink, make_loop, running, send


def cmd(loop, obj: dict):
    import json

    return parse_command(json.dumps(obj).encode(), loop.command_limits)


def settle(loop, sink: MemorySink, ramp_end: int | None = None) -> dict:
    """The status once any ramp is over (the loop ran a few blocks past it)."""
    sink.wait_for_sample((ramp_end if ramp_end is not None else loop.sample) + 20 * N)
    st = send(loop, {"type": "status"})
    if st["ramping"]:
        sink.wait_for_sample(loop.sample + 2 * int(FS * 0.02) + 20 * N)
        st = send(loop, {"type": "status"})
    return st


class GatedDriver:
    """The sim driver whose ``write_block`` can be held: while held, the loop sits inside a
    block, so every command submitted meanwhile reaches the same block boundary."""

    def __init__(self) -> None:
        self.inner = create_sim({})
        self.name, self.self_clocked = "gated-sim", False
        self._open = threading.Event()
        self._open.set()
        self.holding = threading.Event()

    def hold(self) -> None:
        self._open.clear()
        assert self.holding.wait(10), "the loop did not reach the held block"

    def release(self) -> None:
        self.holding.clear()
        self._open.set()

    def open(self, fs, n):
        self.inner.open(fs, n)

    def close(self):
        self.inner.close()

    def write_block(self, k, v):
        if not self._open.is_set():
            self.holding.set()
            self._open.wait(30)
        self.inner.write_block(k, v)

    def read_block(self, k, out):
        self.inner.read_block(k, out)

    def health(self):
        return self.inner.health()


def test_disarm_arm_disarm_at_one_block_boundary_ends_disarmed():
    """Finding 4 at one boundary: the arm between two disarms is cancelled, not deferred past them."""
    driver = GatedDriver()
    loop, sink = make_loop(driver=driver)
    with running(loop):
        r = send(loop, {"type": "arm", "label": "gate"})
        assert r["ok"], r
        r = send(loop, {"type": "step", "target_um": 10.0})
        assert r["ok"], r
        sink.wait_for_sample(loop.sample + 2000)
        driver.hold()
        first = loop.submit_nowait(cmd(loop, {"type": "disarm"}))
        arm = loop.submit_nowait(cmd(loop, {"type": "arm", "label": "late"}))
        last = loop.submit_nowait(cmd(loop, {"type": "disarm"}))
        driver.release()
        r1, ra, r2 = first.wait(10), arm.wait(10), last.wait(10)
        assert r1["ok"] and r1["previous_state"] == "armed", r1
        assert not ra["ok"] and ra["error"].startswith("cancelled by disarm"), ra
        assert ra.get("cancelled") == "disarm"
        assert r2["ok"] and r2["state"] == "disarmed", r2
        st = settle(loop, sink, r1["ramp_end_sample"])
    assert st["state"] == "disarmed" and not st["ramping"] and st["output_v"] == 0.0, st
    assert st["loop"]["commands"]["cancelled"] == 1
    assert [r["label"] for r in sink.runs] == ["gate"], "the cancelled arm opened no run"
    assert [c["reply"]["ok"] for c in sink.commands if c["command"]["type"] in ("arm", "disarm")][-3:] == \
        [True, False, True], "the cancelled arm is recorded with its reply"


def test_disarm_arm_disarm_3_ms_apart_ends_disarmed():
    """Finding 4 as reported: real-time loop, disarm -> arm -> disarm 3 ms apart, armed before."""
    loop, sink = make_loop({"pacing": {"enabled": True}})
    with running(loop):
        assert send(loop, {"type": "arm", "label": "three"})["ok"]
        assert send(loop, {"type": "step", "target_um": 10.0})["ok"]
        time.sleep(0.1)
        pending = []
        for obj in ({"type": "disarm"}, {"type": "arm", "label": "again"}, {"type": "disarm"}):
            pending.append(loop.submit_nowait(cmd(loop, obj)))
            time.sleep(0.003)
        r1, ra, r2 = (p.wait(10) for p in pending)
        assert r1["ok"] and r2["ok"], (r1, r2)
        assert not ra["ok"], f"an arm during the ramp to 0 V is refused or cancelled, not held: {ra}"
        assert "ramping" in ra["error"] or ra["error"].startswith("cancelled by disarm"), ra
        time.sleep(0.1)  # well past the 20 ms ramp
        st = send(loop, {"type": "status"})
    assert st["state"] == "disarmed" and not st["ramping"] and st["output_v"] == 0.0, st


def test_an_arm_during_the_ramp_is_refused_with_a_clear_reply():
    loop, sink = make_loop({"pacing": {"enabled": True}, "safety": {"ramp_ms": 500.0}})
    with running(loop):
        assert send(loop, {"type": "arm"})["ok"]
        assert send(loop, {"type": "step", "target_um": 10.0})["ok"]
        off = send(loop, {"type": "disarm"})
        end = off["ramp_end_sample"]
        again = send(loop, {"type": "arm"})
        assert again["sample"] < end, "the arm arrived during the 500 ms ramp"
        assert not again["ok"] and "still ramping to 0 V" in again["error"], again
        assert f"until sample {end}" in again["error"], again
        st = send(loop, {"type": "status"})
        assert st["state"] == "disarmed" and st["ramping"], st


def test_disarm_is_not_shed_by_a_full_queue_and_cancels_what_waits_before_it():
    loop, sink = make_loop({"commands": {"queue_size": 3, "max_per_block": 1}})
    status = cmd(loop, {"type": "status"})
    waiting = [loop.submit_nowait(status) for _ in range(3)]  # the loop is not running yet: the queue is full
    full = loop.submit_nowait(status)
    assert full.done() and full.reply["shed"] == "queue_full"
    off = loop.submit_nowait(cmd(loop, {"type": "disarm"}))
    assert not off.done(), f"disarm shed by a full queue: {off.reply}"
    with running(loop):
        r = off.wait(10)
        replies = [p.wait(10) for p in waiting]
    assert r["ok"] and r["state"] == "disarmed" and r["sample"] == 0, "applied at the first boundary, not queued"
    assert all(not x["ok"] and x["error"].startswith("cancelled by disarm") for x in replies), replies


def test_disarm_is_not_shed_by_a_stopped_loop():
    loop, sink = make_loop()
    with running(loop):
        assert send(loop, {"type": "arm"})["ok"]
    # the loop ramped to 0 V and returned: a disarm is answered, not shed
    r = loop.submit_nowait(cmd(loop, {"type": "disarm"})).wait(10)
    assert r["ok"] and r["state"] == "disarmed", r
    assert sink.blocks[-1][3][-1] == 0.0


class SlowPreparingSink(PreparingSink):
    """Creating a run file takes as long as the test wants (a slow file system)."""

    def __init__(self) -> None:
        super().__init__()
        self.entered = threading.Event()
        self.go = threading.Event()

    def prepare_run(self, label, models):
        self.entered.set()
        assert self.go.wait(30)
        return super().prepare_run(label, models)


def test_an_arm_that_arrived_before_a_disarm_cannot_arm_after_it():
    """The arm arrives first but its run file takes long to create; a disarm arrives
    meanwhile and is applied. The arm, ready only then, must not re-arm the rig."""
    sink = SlowPreparingSink()
    loop, _ = make_loop(sink=sink)
    with running(loop):
        box: list = []
        t = threading.Thread(target=lambda: box.append(loop.submit_nowait(cmd(loop, {"type": "arm"}))))
        t.start()
        assert sink.entered.wait(10)
        off = loop.submit_nowait(cmd(loop, {"type": "disarm"})).wait(10)
        assert off["ok"], off
        sink.go.set()
        t.join(10)
        ra = box[0].wait(10)
        st = send(loop, {"type": "status"})
    assert not ra["ok"] and ra["error"].startswith("cancelled by disarm"), ra
    assert st["state"] == "disarmed", st
    assert sink.discarded == sink.prepared, "the cancelled arm's run file is discarded"


@pytest.mark.parametrize("flood", ["status", "step"])
def test_disarm_overtakes_a_full_queue_of_other_commands(flood):
    """A flood fills the queue and the per-block budget; the disarm is applied at the next
    boundary all the same, and the queued commands before it are cancelled."""
    driver = GatedDriver()
    loop, sink = make_loop({"commands": {"queue_size": 50, "max_per_block": 1}}, driver=driver)
    with running(loop):
        assert send(loop, {"type": "arm"})["ok"]
        driver.hold()
        k = loop.sample
        obj = {"type": "status"} if flood == "status" else {"type": "step", "target_um": 5.0}
        queued = [loop.submit_nowait(cmd(loop, obj)) for _ in range(60)]
        off = loop.submit_nowait(cmd(loop, {"type": "disarm"}))
        driver.release()
        r = off.wait(10)
        replies = [p.wait(10) for p in queued]
        st = settle(loop, sink, r["ramp_end_sample"])
    assert r["ok"] and r["previous_state"] == "armed" and r["sample"] <= k + N, r
    assert sum(x.get("shed") == "queue_full" for x in replies) == 10
    assert sum(x["error"].startswith("cancelled by disarm") for x in replies if not x["ok"]) >= 48
    assert st["state"] == "disarmed" and st["output_v"] == 0.0


# ----------------------------------------------------------------------------- re-arm keeps the actuator's state

_CREEP_10X = {"fractions": [0.01, 0.01], "time_constants_s": [1.0, 20.0]}
_TRUTHS = {  # the shipped model on its truth; on ten times its creep (modelled) and seven times its asymmetry (not)
    "shipped": ({}, None),
    "creep10x-asym7x": ({"hysteresis": {"quadratic_per_um": 0.0105}, "creep": _CREEP_10X}, CreepModel(**_CREEP_10X)),
}


def _hold_error_um(loop, sink: MemorySink, target: float, hold_s: float) -> float:
    k0 = send(loop, {"type": "step", "target_um": target})["sample"]
    n = int(hold_s * FS)
    sink.wait_for_sample(k0 + n, timeout_s=30)
    sig = sink.signals()
    i = int(np.searchsorted(sig["sample"], k0 + n))
    return float(np.mean(sig["deflection_um"][i - int(0.1 * FS):i])) - target


def _history(case: str, through_disarm: bool, rest_um: float | None = None) -> tuple[float, float]:
    """10 um, then 0 V (a disarm: the ramp, 0.5 s idle, arm; or armed: a step to ``rest_um``, where the
    model says the actuator rests at 0 V, held as long), then 2 um. Returns (the 2 um hold's error, the arm's reference)."""
    truth, creep = _TRUTHS[case]
    model = load_model(config_path("model_sim.json"))
    model = model if creep is None else dataclasses.replace(model, creep=creep)
    loop, sink = make_loop({"pacing": {"enabled": True}, "overrun": {"buffer_ms": 500.0},
                            "watchdog": {"io_timeout_ms": 30_000.0}}, model=model, driver=create_sim(truth))
    with running(loop):
        send(loop, {"type": "arm"})
        _hold_error_um(loop, sink, 10.0, 0.5)
        if through_disarm:
            k = send(loop, {"type": "disarm"})["sample"]
            sink.wait_for_sample(k + int(0.52 * FS), timeout_s=30)
            rest_um = send(loop, {"type": "arm"})["reference_um"]
        else:
            _hold_error_um(loop, sink, rest_um, 0.52)
        return _hold_error_um(loop, sink, 2.0, 1.0), rest_um


@pytest.mark.parametrize("case", sorted(_TRUTHS))
def test_a_disarm_and_re_arm_lose_no_state_of_hysteresis_or_creep(case):
    """The same history armed throughout or through disarm, ramp, 0 V and re-arm ends a step alike:
    the tracker follows the ramp and the idle, the arm starts from it (a static error left after a
    re-arm is the model's, not the re-arm's: the 2 um step after 10 um -> 0 V is a minor loop)."""
    via_disarm, rest_um = _history(case, through_disarm=True)
    armed = _history(case, through_disarm=False, rest_um=rest_um)[0]
    assert rest_um > 1.0, f"the arm's reference {rest_um:.4f} um: 10 um -> 0 V rests on the descending branch"
    assert abs(via_disarm - armed) < 1.5e-3, (
        f"2 um after a re-arm {via_disarm * 1e3:+.2f} nm, armed throughout {armed * 1e3:+.2f} nm: the disarm, "
        "the idle or the arm lost state")


def test_a_small_step_after_a_reversal_rests_on_target():
    """The shipped model's minor loops: 2 um after 10 um -> 0 V (a disarm's ramp) ends its hold within
    10 nm of the target (issue 11: 0.2 % or 10 nm). Uniform PI thresholds (2.67 V apart) left only the
    linear operator moving for 5 V after a reversal, 8 % too steep: -11.6 nm (tools/minor_loops.py)."""
    err, rest_um = _history("shipped", through_disarm=True)
    assert rest_um > 1.0, rest_um  # 0 V after 10 um: the descending branch, so the 2 um step reverses
    assert abs(err) < 0.010, f"2 um after 10 um -> 0 V rests {err * 1e3:+.2f} nm off the target"
