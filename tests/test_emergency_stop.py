"""The emergency stop through a real daemon, against a flooding client (issue 9, findings 3 and 4).

A daemon process on loopback (real time, 20 kHz) and two clients: a flooder, in a process
of its own, firing a few thousand junk payloads a second without waiting for the replies
(as a broken script or an attacker would), and a client :class:`~piezo_hil.client.Client`
that operates the rig meanwhile. Before the fix a single token bucket for all clients shed
the second client's commands, its ``disarm`` included, and an ``arm`` that arrived during
the ramp to 0 V was held and applied after a later ``disarm``:

- every ``disarm`` of the second client gets through (20 of 20), whoever floods, even a
  flooder that claims the second client's session id, and the rig ends at 0 V;
- the rate limit is per client session: the second client's ordinary commands are not shed;
- disarm -> arm -> disarm, 3 ms apart, ends disarmed;
- with ``[security]`` on, an operator's flood sheds neither another operator's commands nor
  its disarm.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from piezo_hil.service.client import Client
from tests.conftest import ROOT, DaemonProcess, daemon_config, free_port, wait_for

FLOOD_HZ = 3000.0

_FLOOD = r"""
import json, os, sys, threading, time
import zenoh
from piezo_hil.service.zenoh_session import open_session

args = json.loads(sys.argv[1])
session = open_session(None, [args["endpoint"]], "peer", args.get("options") or None)
attachment = args.get("attachment")
attachment = None if attachment is None else attachment.encode()
payloads = [os.urandom(n) for n in (1, 17, 64, 200, 300)] + [
    b'{"type": "warp"}', b"not json", b'{"type": "step", "target_um": 1e9}', b'{"type": "disarm", "x": 1}', b""]
stats = {"sent": 0, "replies": 0, "shed": 0, "ok": 0, "refused": 0}
lock = threading.Lock()
stop = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()

def on_reply(reply):
    sample = reply.ok if reply.ok is not None else reply.err
    try:
        data = json.loads(sample.payload.to_bytes())
    except Exception:
        data = {}
    with lock:
        stats["replies"] += 1
        key = "shed" if data.get("shed") else ("ok" if data.get("ok") else "refused")
        stats[key] += 1

ready = False
t0 = time.monotonic()
i = 0
while not stop.is_set():
    target = int((time.monotonic() - t0) * args["rate_hz"])
    while i < target:
        session.get(args["key"], zenoh.handlers.Callback(on_reply, lambda: None), payload=payloads[i % len(payloads)],
                    attachment=attachment, timeout=10.0)
        i += 1
    stats["sent"] = i
    if not ready and stats["shed"] >= 100:
        ready = True
        print("flooding", flush=True)
    time.sleep(0.001)
stats["seconds"] = time.monotonic() - t0
time.sleep(0.5)
print(json.dumps(stats), flush=True)
session.close()
"""


class Flooder:
    """A client process firing ``rate_hz`` junk payloads a second at ``piezo/<rig>/cmd``."""

    def __init__(self, port: int, rig: str, attachment: str | None = None, options: dict | None = None,
                 rate_hz: float = FLOOD_HZ) -> None:
        args = {"endpoint": f"tcp/127.0.0.1:{port}", "key": f"piezo/{rig}/cmd", "rate_hz": rate_hz,
                "attachment": attachment, "options": options}
        self.proc = subprocess.Popen([sys.executable, "-c", _FLOOD, json.dumps(args)], cwd=ROOT, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        line = self.proc.stdout.readline()
        if "flooding" not in line:
            self.proc.kill()
            raise AssertionError(f"the flooder did not start: {line!r} {self.proc.stderr.read()}")

    def stop(self) -> dict:
        """End the flood; what it sent and what the daemon answered."""
        out, err = self.proc.communicate("", timeout=60)
        assert self.proc.returncode == 0, err
        stats = json.loads(out.strip().splitlines()[-1])
        print(f"\nflood: {stats['sent']} payloads in {stats['seconds']:.1f} s "
              f"({stats['sent'] / stats['seconds']:.0f}/s): {stats['shed']} shed, {stats['refused']} refused, "
              f"{stats['ok']} ok, {stats['replies']} replies")
        return stats


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("estop")
    port = free_port()
    name = f"es{port}"
    daemon = DaemonProcess(daemon_config(tmp, name, port))
    try:
        daemon.wait_serving()
        yield port, name
    finally:
        rc = daemon.stop()
    assert rc == 0, "".join(daemon.stderr)


def session_id(client: Client) -> str:
    return str(client._session.zid())


def arm(client: Client, label: str, tries: int = 300) -> dict:
    """Arm, retried while shed (a flooder that spoofs this client's session shares its bucket)."""
    for _ in range(tries):
        reply = client.command({"type": "arm", "label": label}, 10.0)
        if reply.get("shed") is None:
            assert reply["ok"], reply
            return reply
        time.sleep(0.01)
    raise AssertionError(f"arm shed {tries} times")


def at_rest(client: Client) -> dict:
    """The status once disarmed and at 0 V, from the published status or a status query (a query
    may be shed while a flooder spends the same session's budget: the published status is not)."""
    published: list[dict] = []
    at = lambda st: st.get("state") == "disarmed" and not st["ramping"] and st["output_v"] == 0.0  # noqa: E731

    def rest():
        for st in reversed(published):
            if at(st):
                return st
        st = client.command({"type": "status"}, 10.0)
        return st if st.get("ok") and at(st) else None

    sub = client.subscribe_status(published.append)
    try:
        return wait_for(rest, 10.0, "the rig disarmed at 0 V", step_s=0.05)
    finally:
        sub.close()


@pytest.mark.parametrize("identity", ["anonymous", "own_session", "spoofs_the_operator"])
def test_every_disarm_gets_through_a_flood(rig, identity):
    """Finding 3: a flooder shed 3 of 3 disarms (Python client: 15 of 20); now 20 of 20."""
    port, name = rig
    with Client(name, f"tcp/127.0.0.1:{port}") as op:
        attachment = {"anonymous": None, "own_session": "flooder-1", "spoofs_the_operator": session_id(op)}[identity]
        flood = Flooder(port, name, attachment)
        replies, rtt = [], []
        try:
            for i in range(20):
                arm(op, f"flood-{identity}-{i}")
                op.command({"type": "step", "target_um": 10.0 if i % 2 else -10.0}, 10.0)
                time.sleep(0.02)
                t0 = time.monotonic()
                replies.append(op.command({"type": "disarm"}, 10.0))
                rtt.append((time.monotonic() - t0) * 1e3)
                final = at_rest(op)
        finally:
            stats = flood.stop()
        rtt.sort()
        print(f"disarm round trips during the flood ({identity}): median {rtt[len(rtt) // 2]:.2f} ms, "
              f"max {rtt[-1]:.2f} ms over {len(rtt)}")
    ok = [r for r in replies if r.get("ok") and r.get("state") == "disarmed"]
    assert len(ok) == 20, f"{20 - len(ok)} of 20 disarms failed during the flood: {[r for r in replies if r not in ok]}"
    assert final["state"] == "disarmed" and final["output_v"] == 0.0
    assert stats["shed"] > 0.5 * stats["sent"], "the flood went beyond the rate limit"


def test_the_rate_limit_is_per_client_session(rig):
    """A flooding session does not starve another: none of the second client's commands is shed."""
    port, name = rig
    with Client(name, f"tcp/127.0.0.1:{port}") as op:
        flood = Flooder(port, name, "flooder-2")
        replies = []
        try:
            replies.append(arm(op, "fairness", tries=1))
            for i in range(100):
                obj = {"type": "step", "target_um": float(i % 10)} if i % 2 else {"type": "status"}
                replies.append(op.command(obj, 10.0))
                time.sleep(0.005)
            replies.append(op.command({"type": "disarm"}, 10.0))
        finally:
            stats = flood.stop()
        at_rest(op)
    shed = [r for r in replies if r.get("shed")]
    assert not shed, f"{len(shed)} of {len(replies)} commands of the second client shed: {shed[:3]}"
    assert all(r["ok"] for r in replies), [r for r in replies if not r["ok"]][:3]
    assert stats["shed"] > 0.5 * stats["sent"], "the flood went beyond the rate limit"


def _fire(client: Client, objs: list[dict], gap_s: float) -> list[dict]:
    """Send ``objs`` ``gap_s`` apart without waiting for the replies; the replies in order."""
    import zenoh

    replies: list[list] = [[] for _ in objs]
    done = [threading.Event() for _ in objs]
    for i, obj in enumerate(objs):
        def on_reply(reply, i=i):
            replies[i].append(json.loads((reply.ok or reply.err).payload.to_bytes()))

        client._session.get(f"piezo/{client.rig}/cmd", zenoh.handlers.Callback(on_reply, done[i].set),
                            payload=json.dumps(obj), timeout=10.0)
        time.sleep(gap_s)
    for d in done:
        assert d.wait(15)
    assert all(len(r) == 1 for r in replies), replies
    return [r[0] for r in replies]


def test_disarm_arm_disarm_3_ms_apart_ends_disarmed(rig):
    """Finding 4: the arm that arrived during the ramp was held, the later disarm applied at
    once, and the rig ended armed."""
    port, name = rig
    with Client(name, f"tcp/127.0.0.1:{port}") as op:
        for i in range(3):
            arm(op, f"reorder-{i}", tries=1)
            assert op.command({"type": "step", "target_um": 8.0}, 10.0)["ok"]
            time.sleep(0.05)
            r1, ra, r2 = _fire(op, [{"type": "disarm"}, {"type": "arm", "label": "late"}, {"type": "disarm"}], 0.003)
            assert r1["ok"] and r2["ok"], (r1, r2)
            assert not ra["ok"], f"an arm between two disarms armed the rig: {ra}"
            time.sleep(0.1)  # well past the 20 ms ramp
            st = at_rest(op)
            assert st["state"] == "disarmed", st


def test_disarm_and_status_get_through_while_a_costly_shaper_is_designed(rig):
    """A well-formed shaper command whose LP design takes seconds (widest band, tightest bound) used
    to occupy Zenoh's callback thread: a disarm sent meanwhile waited for the whole design (9.8 s).
    Now the design runs on the daemon's preparing thread, in a worker process: the disarm and a
    status are answered while it runs, and the design, applied after the disarm, is cancelled."""
    port, name = rig
    costly = {"type": "shaper", "name": "robust", "omega_band_percent": 50, "vibration_percent": 0.1,
              "zeta_band": [0.01, 10]}
    with Client(name, f"tcp/127.0.0.1:{port}") as op, Client(name, f"tcp/127.0.0.1:{port}") as other:
        arm(op, "costly-design", tries=1)
        design: dict = {}
        worker = threading.Thread(target=lambda: design.update(op.command(costly, 120.0)))
        worker.start()
        time.sleep(0.3)  # the design has started
        assert worker.is_alive(), f"the costly design came back at once: {design}"
        stop = other.command({"type": "disarm"}, 10.0)
        st = other.status()
        design_still_running = worker.is_alive()
        worker.join(120.0)
    assert stop["ok"], stop
    assert st["state"] == "disarmed", st
    assert design_still_running, "the disarm's reply waited for the design"
    assert not design["ok"] and "cancelled by disarm" in design["error"], design


# ----------------------------------------------------------------------------- with [security]

USERS = {"alice": "alice-pw-1", "bob": "bob-pw-2"}


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("estop-secure")
    users = tmp / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    users.chmod(0o600)
    port = free_port()
    name = f"ess{port}"
    cfg = daemon_config(tmp, name, port, {"security": {"enabled": True, "dictionary_file": str(users),
                                                       "operators": list(USERS)}})
    daemon = DaemonProcess(cfg)
    try:
        daemon.wait_serving()
        yield port, name
    finally:
        rc = daemon.stop()
    assert rc == 0, "".join(daemon.stderr)


def test_an_operators_flood_sheds_neither_another_operators_commands_nor_its_disarm(secured):
    from piezo_hil.service.security import client_options

    port, name = secured
    with Client(name, f"tcp/127.0.0.1:{port}", user="bob", password=USERS["bob"]) as bob:
        flood = Flooder(port, name, "alice-script", options=client_options("alice", USERS["alice"]))
        replies, disarms = [], []
        try:
            for i in range(10):
                replies.append(arm(bob, f"secure-{i}", tries=1))
                replies.append(bob.command({"type": "step", "target_um": 5.0}, 10.0))
                time.sleep(0.02)
                disarms.append(bob.command({"type": "disarm"}, 10.0))
                final = at_rest(bob)
        finally:
            stats = flood.stop()
    assert all(r["ok"] and r["state"] == "disarmed" for r in disarms), [r for r in disarms if not r["ok"]]
    assert not [r for r in replies if r.get("shed")], "an operator's commands were shed by another's flood"
    assert final["state"] == "disarmed"
    assert stats["shed"] > 0.5 * stats["sent"], "the flood went beyond the rate limit"


# ----------------------------------------------------------------------------- the buckets alone


def test_rate_limits_are_per_session_under_a_global_ceiling():
    from piezo_hil.service.daemon import RateLimits

    limits = RateLimits(rate_hz=100.0, burst=10, global_factor=3.0)
    assert [limits.admit(b"flooder", now=0.0) for _ in range(12)].count(None) == 10
    assert limits.admit(b"flooder", now=0.0) == "rate_limit"
    assert limits.admit(b"operator", now=0.0) is None, "another session has a bucket of its own"
    # refill: 100 per second per session
    assert [limits.admit(b"flooder", now=0.05) for _ in range(6)].count(None) == 5
    # the global ceiling: 30 of burst, 300 per second; a shed command takes no token
    fresh = [limits.admit(b"s%d" % i, now=0.05) for i in range(40)]
    assert fresh.count("global_rate_limit") == 40 - fresh.count(None)
    assert limits.admit(b"operator", now=0.05) == "global_rate_limit"
    assert limits.admit(b"operator", now=0.1) is None


def test_rate_limits_keep_a_bounded_table_of_sessions():
    from piezo_hil.service.daemon import RateLimits

    limits = RateLimits(rate_hz=1.0, burst=1, global_factor=1e9, max_sessions=100)
    for i in range(10_000):
        limits.admit(b"id-%d" % i, now=float(i))
    assert len(limits) == 100
    limits.admit(b"kept", now=1e4)
    assert limits.admit(b"kept", now=1e4) == "rate_limit"
    for i in range(99):  # the least recently used goes first: "kept" stays while others come
        limits.admit(b"new-%d" % i, now=1e4)
    assert limits.admit(b"kept", now=1e4) == "rate_limit"
