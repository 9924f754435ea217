"""Bad commands against a real daemon's ``cmd`` queryable: every one answered or shed, nothing harmed.

One daemon process (real-time, 20 kHz) with tighter amplifier limits than the shipped
config (-10..30 V, 50 kV/s = 2.5 V per sample), so random commands drive the output into
the clamps. It is armed throughout:

- property-based (hypothesis): random bytes, text, JSON values and command-shaped objects
  with unknown types, missing and extra fields, wrong types, NaN and infinities, values out
  of their bounds. The oracle is :func:`piezo_hil.commands.parse_command` with the daemon's
  limits: the daemon's reply must be exactly its error, counted ``invalid``, and the
  daemon's state must not change;
- named cases: huge payloads, deep nesting, invalid UTF-8, empty payload, ...;
- a flood: a few thousand commands a second for two seconds (valid ones with random
  targets, invalid ones, random bytes), fired without waiting, against a daemon of its
  own. Every query gets exactly one reply; the shed ones say why, and the daemon's
  counters of shed commands by reason equal what the replies said. No sample is lost and
  no fault occurs; the late blocks of the flood window are printed next to two control
  windows of the same length (client idle, client busy spinning: on two shared cores CPU
  load alone makes blocks late); and the run file shows every voltage sample within the
  limits, every step within the slew limit.

Errors must name the problem without echoing the payload (a 900 kB string, 100,000 bad
trajectory points): before this test, an error repeated the whole offending value and
pydantic reported every bad element, which held the interpreter lock the loop shares for
0.6 s; ``parse_command`` now fails at the first bad element of a long list.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from piezo_hil.edges.commands import COMMAND_TYPES
from piezo_hil.edges.commands import CommandLimits
from piezo_hil.edges.commands import mode_gain
from piezo_hil.edges.commands import parse_command
from piezo_hil.errors import CommandError
from piezo_hil.edges.modelfile import load_model
from piezo_hil.numerics.shaping import shaper_names
from tests.conftest import (
    FS,
    ROOT,
    DaemonProcess,
    Observer,
    assert_limits,
    closed_run,
    daemon_config,
    free_port,
    wait_for,
)

V_MIN, V_MAX, SLEW = -10.0, 30.0, 50_000.0
MODEL = load_model(ROOT / "configs" / "model_sim.json")
LIMITS = CommandLimits.for_model(tuple(MODEL.output_range_um), MODEL.dynamics.omega_n, MODEL.dynamics.zeta, FS,
                                max_trajectory_samples=1_200_000, max_payload_bytes=1 << 20,
                                shaper_names=tuple(shaper_names()))
UNCHANGED = ("state", "shaper", "hysteresis_compensation", "model", "limits", "run")


@contextlib.contextmanager
def armed_daemon(tmp: Path, label: str):
    port = free_port()
    name = f"bc{port}"
    cfg = daemon_config(tmp, name, port, {"limits": {"v_min": V_MIN, "v_max": V_MAX, "slew_v_per_s": SLEW}})
    daemon = DaemonProcess(cfg)
    obs = None
    try:
        daemon.wait_serving()
        obs = Observer(port, name)
        arm = obs.send({"type": "arm", "label": label})
        assert arm["ok"], arm
        assert obs.send({"type": "step", "target_um": 5.0})["ok"]
        yield daemon, obs
    finally:
        if obs is not None:
            obs.close()
        rc = daemon.stop()
    assert rc == 0, "".join(daemon.stderr)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with armed_daemon(tmp_path_factory.mktemp("bad-commands"), "bad-commands") as r:
        yield r


def local_error(payload: bytes) -> str | None:
    """What the daemon must answer: the parse error with its limits, or None for a valid command."""
    try:
        parse_command(payload, LIMITS)
    except CommandError as err:
        return str(err)
    return None


RATE_LIMITED = [0]  # replies shed by the rate limit that send() retried


def send(obs: Observer, payload, timeout: float = 10.0) -> dict:
    """One command, retried while the daemon's rate limit (``commands.max_rate_hz``) sheds it."""
    for _ in range(200):
        reply = obs.send(payload, timeout)
        if reply.get("shed") != "rate_limit":
            return reply
        RATE_LIMITED[0] += 1
        time.sleep(0.01)
    raise AssertionError("rate-limited for 2 s by a daemon that nothing else is talking to")


# ----------------------------------------------------------------------------- property-based

_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20))
_json_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                             st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                            max_leaves=12)
_fields = st.sampled_from(["target_um", "amplitude_um", "frequency_hz", "offset_um", "cycles", "points_um",
                           "sample_rate_hz", "dt_s", "name", "enabled", "label", "path", "omega_n_rad_s", "zeta",
                           "speed", "", "type "])
_numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
                     st.sampled_from([1e308, -1e308, 5e-324, 15.3403, 15.341, -14.665, 10_000.0, 9_999.9]))
_command_like = st.fixed_dictionaries(
    {"type": st.one_of(st.sampled_from(COMMAND_TYPES), st.text(max_size=12))},
    optional={"extra": st.dictionaries(_fields, st.one_of(_numbers, _json_values), max_size=4)},
).map(lambda d: {"type": d["type"], **d.get("extra", {})})


def _encode(obj) -> bytes:
    return json.dumps(obj, allow_nan=True).encode()  # NaN / Infinity tokens included on purpose


_payloads = st.one_of(
    st.binary(max_size=300),
    st.text(max_size=200).map(str.encode),
    _json_values.map(_encode),
    _command_like.map(_encode),
)


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(payload=_payloads)
def test_any_invalid_payload_gets_exactly_its_parse_error(rig, payload):
    _, obs = rig
    expected = local_error(payload)
    assume(expected is not None)  # a valid command by chance would legitimately change the state
    reply = send(obs, payload)
    assert reply == {"ok": False, "error": expected}, (payload[:80], reply)


def test_invalid_payloads_are_counted_and_leave_the_state_alone(rig):
    _, obs = rig
    before = send(obs, {"type": "status"})
    sent = 0
    rng = np.random.default_rng(6)
    for i in range(300):
        payload = rng.bytes(int(rng.integers(0, 200)))
        if local_error(payload) is None:
            continue
        reply = send(obs, payload)
        assert reply["ok"] is False and reply["error"], reply
        sent += 1
    after = send(obs, {"type": "status"})
    assert after["ok"], after
    for field in UNCHANGED:
        assert after[field] == before[field], field
    assert after["reference"]["value_um"] == before["reference"]["value_um"] == 5.0
    got = after["loop"]["commands"]["invalid"] - before["loop"]["commands"]["invalid"]
    assert got == sent, f"{sent} invalid payloads sent, {got} counted"


# ----------------------------------------------------------------------------- named cases

NAMED = [
    (b"", "payload: not valid JSON"),
    (b"\xff\xfe{}", "payload: not UTF-8 text"),
    (b"{not json", "payload: not valid JSON"),
    (b"[1, 2]", "a command must be a JSON object, got list"),
    (b'"arm"', "a command must be a JSON object, got str"),
    (b"{}", "type: missing"),
    (b'{"type": "launch"}', "type: unknown command 'launch'"),
    (b'{"type": "step"}', "target_um: required field missing"),
    (b'{"type": "step", "target_um": 5, "speed": 1}', "speed: unknown field"),
    (b'{"type": "step", "target_um": "5"}', "target_um"),
    (b'{"type": "step", "target_um": true}', "target_um"),
    (b'{"type": "step", "target_um": NaN}', "NaN is not a finite number"),
    (b'{"type": "step", "target_um": Infinity}', "Infinity is not a finite number"),
    (b'{"type": "step", "target_um": -Infinity}', "-Infinity is not a finite number"),
    (b'{"type": "step", "target_um": 1e999}', "target_um"),
    (b'{"type": "step", "target_um": 15.5}', "outside the model's identified output range"),
    (b'{"type": "step", "target_um": -1e308}', "outside the model's identified output range"),
    (b'{"type": "sine", "amplitude_um": 10, "frequency_hz": 10, "offset_um": 10, "cycles": 1}', "leaves the model's"),
    (b'{"type": "sine", "amplitude_um": 1, "frequency_hz": 10000, "offset_um": 0, "cycles": 1}', "Nyquist"),
    (b'{"type": "sine", "amplitude_um": 1, "frequency_hz": 0.001, "offset_um": 0, "cycles": 1000}',
     "commands.max_trajectory_samples"),
    (b'{"type": "trajectory", "points_um": [0, 1], "dt_s": 1e6}', "commands.max_trajectory_samples"),
    (b'{"type": "trajectory", "points_um": [0, 99], "dt_s": 0.001}', "points_um[1] = 99"),
    (b'{"type": "trajectory", "points_um": [0, 1]}', "exactly one of sample_rate_hz or dt_s"),
    (b'{"type": "shaper", "name": "magic"}', "is not a shaper"),
    (b'{"type": "shaper", "name": "zv", "zeta": 1.5}', "zeta"),
    (b'{"type": "arm", "label": "../../etc/passwd"}', "label"),
    (b'{"type": "reload_model", "path": "/etc/passwd"}', "must name a .json model file"),
    (b'{"type": "hysteresis_compensation", "enabled": "yes"}', "enabled"),
    (b'{"type": "disarm", "type": "status"}', "duplicate key 'type' in a JSON object"),  # issue 9, finding 12
    (b'{"type": "step", "target_um": 1, "target_um": 99}', "duplicate key 'target_um'"),
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    (b'{"type": "status", "pad": "' + b"x" * 900_000 + b'"}', "pad: unknown field"),
    (b'{"type": "trajectory", "dt_s": 0.001, "points_um": [' + b"1e999, " * 120_000 + b"0]}",
     "points_um[0] = inf: every element must be a finite number"),
    (b'{"type": "trajectory", "dt_s": 0.001, "points_um": [' + b"1, " * 100_000 + b'"x"]}',
     "points_um[100000] = 'x'"),
    (b'{"type": "status", ' + b", ".join(b'"k%d": 1' % i for i in range(50_000)) + b"}",
     "50001 fields; a command has at most 16"),
    (b"x" * (2 << 20), "exceeds commands.max_payload_bytes = 1048576"),
    (b" " * (8 << 20), "exceeds commands.max_payload_bytes = 1048576"),
    (b"{" * (64 << 20), "67108864 bytes exceeds commands.max_payload_bytes = 1048576"),  # refused before copying
]


@pytest.mark.parametrize(("payload", "message"), NAMED, ids=[f"{i}" for i in range(len(NAMED))])
def test_named_bad_inputs_get_a_clear_error(rig, payload, message):
    _, obs = rig
    reply = send(obs, payload, timeout=30.0)
    assert reply["ok"] is False and message in reply["error"], (payload[:60], reply)
    assert len(reply["error"]) < 2000, "the error names the problem, it does not echo the payload"


# ----------------------------------------------------------------------------- the flood


class Flood:
    """Fire queries without waiting; each reply (or its absence) is kept by index."""

    def __init__(self, obs: Observer) -> None:
        import zenoh

        self._zenoh = zenoh
        self.session = obs.client._session
        self.key = f"piezo/{obs.rig}/cmd"
        self.replies: dict[int, list[dict]] = {}
        self.finished = 0
        self._lock = threading.Lock()

    def fire(self, i: int, payload: bytes) -> None:
        def on_reply(reply, i=i):
            data = reply.ok.payload.to_bytes() if reply.ok is not None else reply.err.payload.to_bytes()
            with self._lock:
                self.replies.setdefault(i, []).append(json.loads(data))

        def on_done():
            with self._lock:
                self.finished += 1

        self.session.get(self.key, self._zenoh.handlers.Callback(on_reply, on_done), payload=payload, timeout=20.0)


def random_valid(rng: np.random.Generator, lo: float, hi: float) -> dict:
    kind = rng.choice(["step", "step", "step", "sine", "trajectory", "shaper", "hysteresis_compensation", "status"])
    if kind == "step":
        return {"type": "step", "target_um": float(rng.uniform(lo, hi))}
    if kind == "sine":
        f = float(rng.uniform(1, 2000))
        a = float(rng.uniform(0, (hi - lo) / 4)) / max(1.0, mode_gain(f, *LIMITS.dynamics))  # what the mode allows
        return {"type": "sine", "amplitude_um": a, "frequency_hz": f,  # preview may refuse what leaves the range
                "offset_um": float(rng.uniform(lo + a, hi - a)), "cycles": float(rng.uniform(0.5, 5)), "preview": False}
    if kind == "trajectory":
        return {"type": "trajectory", "points_um": rng.uniform(lo, hi, int(rng.integers(2, 50))).tolist(),
                "dt_s": float(rng.uniform(1e-4, 1e-2)), "preview": False}
    if kind == "shaper":
        return {"type": "shaper", "name": str(rng.choice(["none", "zv", "zvd", "zvdd", "ei"]))}
    if kind == "hysteresis_compensation":
        return {"type": "hysteresis_compensation", "enabled": bool(rng.integers(0, 2))}
    return {"type": "status"}


def test_a_flood_is_answered_or_shed_with_reasons_and_the_loop_keeps_time_and_limits(tmp_path):
    with armed_daemon(tmp_path, "before-flood") as (_, obs):
        _flood(obs)


def _flood(obs: Observer) -> None:
    cut = send(obs, {"type": "run_start", "label": "flood"})
    assert cut["ok"], cut
    window_s = 2.0
    # two control windows: the loop's late blocks on this machine without the flood, idle
    # and with this process as busy as the flood makes it (on 2 shared cores, CPU load alone
    # makes blocks late)
    q0 = send(obs, {"type": "status"})["loop"]
    time.sleep(window_s)
    b0 = send(obs, {"type": "status"})["loop"]
    t_burn = time.monotonic()
    while time.monotonic() - t_burn < window_s:
        pass
    q1 = send(obs, {"type": "status"})["loop"]

    rng = np.random.default_rng(2024)
    lo, hi = LIMITS.output_range_um
    flood = Flood(obs)
    kinds: dict[int, str] = {}
    rate_hz = 3000.0
    t0 = time.monotonic()
    i = 0
    while (now := time.monotonic()) - t0 < window_s:
        target = int((now - t0) * rate_hz)
        while i < target:
            r = rng.random()
            if r < 0.6:
                payload, kinds[i] = json.dumps(random_valid(rng, lo, hi)).encode(), "valid"
            elif r < 0.8:
                payload, kinds[i] = rng.bytes(int(rng.integers(0, 400))), "bytes"
            else:
                payload, kinds[i] = json.dumps({"type": "step", "target_um": float(rng.choice(
                    [math.nan, math.inf, 1e6, -99.0]))}).encode(), "invalid"
            flood.fire(i, payload)
            i += 1
        time.sleep(0.001)
    sent, elapsed = i, time.monotonic() - t0
    retried = RATE_LIMITED[0]
    f1 = send(obs, {"type": "status"})["loop"]
    wait_for(lambda: flood.finished == sent, timeout_s=60, what="every flood query to finish")

    # every query got exactly one reply: applied, refused with an error, or shed with a reason
    assert sorted(flood.replies) == list(range(sent)), f"{sent - len(flood.replies)} queries without a reply"
    assert all(len(r) == 1 for r in flood.replies.values()), "a query got more than one reply"
    replies = {k: r[0] for k, r in flood.replies.items()}
    ok = [k for k, r in replies.items() if r["ok"] is True]
    shed = [k for k, r in replies.items() if r["ok"] is False and "shed" in r]
    refused = [k for k, r in replies.items() if r["ok"] is False and "shed" not in r]
    assert all(replies[k]["error"] for k in refused + shed)
    assert all(kinds[k] == "valid" for k in ok), "only valid commands are applied"
    assert not [replies[k] for k in refused if kinds[k] == "valid"], "a valid command was refused while armed"
    reasons: dict[str, int] = {}
    for k in shed:
        reasons[replies[k]["shed"]] = reasons.get(replies[k]["shed"], 0) + 1
    time.sleep(0.5)  # the rate limit's bucket refills
    after = send(obs, {"type": "status"})
    reasons_counted = dict(reasons)
    reasons_counted["rate_limit"] = reasons.get("rate_limit", 0) + RATE_LIMITED[0] - retried  # our status polls
    c0, c1 = q1["commands"], after["loop"]["commands"]
    for reason, n in reasons_counted.items():
        assert c1["shed_reasons"].get(reason, 0) - c0["shed_reasons"].get(reason, 0) == n, (reason, c0, c1)
    assert c1["shed"] - c0["shed"] == sum(reasons_counted.values())
    assert c1["invalid"] - c0["invalid"] == sum(1 for k in refused if kinds[k] != "valid")
    assert c1["timeouts"] == c0["timeouts"], "no command waited past commands.reply_timeout_s"

    # the loop kept its deadlines: nothing lost, no fault, still armed
    assert after["state"] == "armed" and after["fault"] is None, after["fault"]
    assert f1["lost_samples"] == q0["lost_samples"] and f1["overruns"] == q0["overruns"], f1
    late = [b0["late_blocks"] - q0["late_blocks"], q1["late_blocks"] - b0["late_blocks"],
            f1["late_blocks"] - q1["late_blocks"]]
    worst = [x["worst_lateness_us"] / 1000 for x in (b0, q1, f1)]
    print(f"\nflood: {sent} commands in {elapsed:.2f} s ({sent / elapsed:.0f}/s): {len(ok)} applied, "
          f"{len(refused)} refused, {len(shed)} shed {reasons}. Late blocks (> 1 ms) per {window_s:g} s "
          f"window: idle {late[0]}, busy client {late[1]}, flood {late[2]}; worst lateness since start "
          f"after each: {worst[0]:.1f}, {worst[1]:.1f}, {worst[2]:.1f} ms (buffer 500 ms); lost samples 0")

    # the recording: every sample within the voltage range, every step within the slew limit
    off = send(obs, {"type": "disarm"})
    assert off["ok"], off
    run = closed_run(cut["run"])
    s = run.read_samples()
    assert not s["truncated"] and len(s["voltage_v"]) > 2 * window_s * FS
    assert s["first_sample"] == cut["sample"]
    assert_limits(s["voltage_v"], V_MIN, V_MAX, SLEW)
    from piezo_hil.edges import telemetry as T

    assert (s["flags"] & T.FLAG_VOLTAGE_CLAMPED).any() and (s["flags"] & T.FLAG_SLEW_LIMITED).any(), \
        "the flood drove the output into both limits"
    assert s["voltage_v"][-1] == 0.0
    assert len(run.commands()) >= len(ok)
