"""piezo_hil.bluesky: PiezoRig with a real RunEngine against real daemons (``piezo-hil serve`` on the sim
driver, loopback); the settle judgement on analytic responses is in tests/test_bluesky_settle.py.

The device's claims are checked on telemetry received by a second, independent client
(:class:`tests.conftest.Observer`), with plain numpy, not with the device's own judgement.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bluesky", reason="the bluesky extra (pip install '.[bluesky]') is not installed")
pytest.importorskip("ophyd_async", reason="the bluesky extra (pip install '.[bluesky]') is not installed")

import bluesky.plan_stubs as bps  # noqa: E402
import bluesky.plans as bp  # noqa: E402
from bluesky import RunEngine  # noqa: E402
from bluesky.utils import FailedStatus  # noqa: E402
from ophyd_async.core import NotConnectedError, init_devices  # noqa: E402

from piezo_hil.bluesky import PiezoRig, SettleCriterion  # noqa: E402
from piezo_hil.errors import CommandError  # noqa: E402
from piezo_hil.edges.telemetry import peek_block  # noqa: E402
from tests.conftest import DaemonProcess, Observer, closed_run, daemon_config, free_port, telemetry_arrays, \
    wait_for  # noqa: E402

FS = 20_000.0


# ----------------------------------------------------------------------------- real daemons


class Rig:
    """A daemon on loopback, an independent observer of its telemetry, a RunEngine and a PiezoRig."""

    def __init__(self, tmp: Path, RE: RunEngine, overrides: dict | None = None, observer: dict | None = None,
                 **rig_kw) -> None:
        self.port = free_port()
        self.name = f"bs{self.port}"
        self.daemon = DaemonProcess(daemon_config(tmp, self.name, self.port, overrides))
        self.daemon.wait_serving()
        self.obs = Observer(self.port, self.name, telemetry=True, **(observer or {}))
        self.RE = RE
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        with init_devices():
            rig = PiezoRig(self.name, self.endpoint, run_label=lambda: f"scan{RE.md.get('scan_id', 0) + 1}", **rig_kw)
        self.rig = rig

    def arm(self) -> None:
        if self.obs.send({"type": "status"})["state"] != "armed":
            assert self.obs.send({"type": "arm", "label": "bluesky-test"})["ok"]

    def close(self) -> None:
        self.rig.close()
        self.obs.close()
        rc = self.daemon.stop()
        assert rc == 0, self.daemon.log_tail()

    def fresh(self) -> "Rig":
        """Forget the telemetry observed so far (a test reads only its own)."""
        self.obs.telemetry.clear()
        return self

    def telemetry(self, upto_sample: int, timeout_s: float = 10.0) -> dict[str, np.ndarray]:
        """The observer's telemetry once it has reached ``upto_sample``."""
        def reached() -> bool:
            if not self.obs.telemetry:
                return False
            first, _, n = peek_block(self.obs.telemetry[-1])
            return first + n > upto_sample

        wait_for(reached, timeout_s, f"telemetry up to sample {upto_sample}")
        return telemetry_arrays(self.obs.telemetry)


@pytest.fixture(scope="module")
def RE():
    return RunEngine({}, call_returns_result=True)


def rd(RE: RunEngine, signal):
    """The value of ``signal`` read by a plan (``bps.rd``)."""
    return RE(bps.rd(signal)).plan_result


@pytest.fixture(scope="module")
def shipped(tmp_path_factory, RE):
    rig = Rig(tmp_path_factory.mktemp("bluesky"), RE)
    yield rig
    rig.close()


@pytest.fixture
def armed(shipped):
    shipped.arm()
    return shipped.fresh()


def _in_band_before_completion(r: Rig, target: float):
    """The move's claim checked on the observer's telemetry: the window before completion was in band."""
    move = r.rig.position_um.last_move
    a = r.telemetry(move.settled_sample + int(0.02 * FS))
    k, y = a["sample"], a["deflection_um"]
    n_window = int(move.criterion.window_s * FS)
    window = (k > move.settled_sample - n_window) & (k <= move.settled_sample)
    assert window.sum() >= n_window * 0.9, "the observer lost the window's telemetry"
    worst = float(np.max(np.abs(y[window] - target)))
    assert worst <= move.band_um, f"completed with the deflection {worst:.4f} um from {target} (band {move.band_um})"
    return k, y, move


def test_mv_ends_settled_near_the_target(armed):
    RE, rig = armed.RE, armed.rig
    RE(bps.mv(rig.position_um, 0.0))
    RE(bps.mv(rig.position_um, 5.0))
    k, y, move = _in_band_before_completion(armed, 5.0)
    # the model's accuracy (settle_accuracy, 0.2 % of the target, or the 0.01 um floor) bounds the rest
    after = (k > move.settled_sample) & (k <= move.settled_sample + int(0.02 * FS))
    tol = move.static_um
    assert abs(float(np.mean(y[after])) - 5.0) <= tol, f"rests at {np.mean(y[after]):.4f} um, not 5 +- {tol} um"
    # it moved: the deflection left the band after the step, before completing
    moving = (k >= move.step_sample) & (k < move.settled_sample)
    assert np.max(np.abs(y[moving] - 5.0)) > move.band_um
    reading = rd(RE, rig.position_um)  # one block's mean: the noise and what is left of the ringing
    assert abs(reading - 5.0) <= move.band_um
    assert armed.obs.send({"type": "status"})["reference"]["value_um"] == 5.0
    print(f"[bluesky] step 0 -> 5 um: in band {move.metrics.settling_time_s * 1e3:.2f} ms after the step, "
          f"completed {(move.settled_sample - move.step_sample) / FS * 1e3:.1f} ms after it (window "
          f"{move.criterion.window_s * 1e3:g} ms); rests at {np.mean(y[after]):.4f} um")


def test_a_move_after_a_disarm_and_rearm_settles_with_the_default_criterion(armed):
    """A disarm from 10 um leaves the actuator at its hysteresis remnant (about 1.8 um at 0 V); a 2 um step
    from there rests about 0.012 um off (the model's error near a reversal), inside the default static band."""
    RE, rig, obs = armed.RE, armed.rig, armed.obs
    RE(bps.mv(rig.position_um, 10.0))
    assert obs.send({"type": "disarm"})["ok"]
    wait_for(lambda: not obs.send({"type": "status"})["ramping"], 10, "the ramp to 0 V")
    armed.arm()
    RE(bps.mv(rig.position_um, 2.0))
    k, y, move = _in_band_before_completion(armed, 2.0)
    window = (k > move.settled_sample - int(move.criterion.window_s * FS)) & (k <= move.settled_sample)
    rest = float(np.mean(y[window])) - 2.0
    print(f"[bluesky] 2 um after a disarm from 10 um: rests {rest:+.4f} um off (static band +-{move.static_um:g} um)")
    assert abs(rest) <= move.static_um == pytest.approx(0.017)


def test_scan_records_readings_and_the_run_file_in_the_documents(armed):
    RE, rig = armed.RE, armed.rig
    RE(bps.mv(rig.position_um, 0.0))  # each step of the scan then at most 5 um: bands as computed below
    docs: list[tuple[str, dict]] = []
    token = RE.subscribe(lambda name, doc: docs.append((name, doc)))
    try:
        (uid,) = RE(bp.scan([rig.deflection_um, rig.voltage_v], rig.position_um, 0, 10, 3)).run_start_uids
    finally:
        RE.unsubscribe(token)
    start = next(d for n, d in docs if n == "start")
    (descriptor,) = [d for n, d in docs if n == "descriptor"]
    events = [d for n, d in docs if n == "event"]
    assert start["uid"] == uid and [e["seq_num"] for e in events] == [1, 2, 3]
    for event, target in zip(events, (0.0, 5.0, 10.0)):
        data = event["data"]
        assert set(data) == {"rig-deflection_um", "rig-voltage_v", "rig-position_um"}
        band = SettleCriterion().band_um(target)
        assert abs(data["rig-deflection_um"] - target) <= band, (target, data)
        assert data["rig-position_um"] == pytest.approx(data["rig-deflection_um"], abs=0.05)
    volts = [e["data"]["rig-voltage_v"] for e in events]
    assert volts[0] < volts[1] - 5.0 < volts[2] - 10.0, volts  # the compensator's voltage follows the steps
    assert descriptor["data_keys"]["rig-deflection_um"]["units"] == "um"
    config = descriptor["configuration"]["rig-position_um"]["data"]
    path = config["rig-run_path"]
    assert path.endswith(f"_scan{start['scan_id']}.mcap"), path
    assert config["rig-shaper"] == armed.obs.send({"type": "status"})["shaper"]["name"]
    assert config["rig-position_um-settle_window_s"] == 0.01
    # unstaged: the daemon cut to the next file; the scan's file holds the three steps
    now = armed.obs.send({"type": "status"})["run"]["path"]
    assert now != path
    run = closed_run(path)
    steps = [c["command"]["target_um"] for c in run.commands() if c["command"]["type"] == "step"]
    assert steps == [0.0, 5.0, 10.0]
    assert rd(RE, rig.run_path) == now


def test_a_refused_move_fails_with_the_daemons_message(armed):
    RE, rig = armed.RE, armed.rig
    with pytest.raises(FailedStatus) as err:
        RE(bps.mv(rig.position_um, 99.0))
    assert isinstance(err.value.__cause__, CommandError)
    assert "target_um = 99.0 um is outside the model's identified output range" in str(err.value.__cause__)
    assert armed.obs.send({"type": "disarm"})["ok"]
    wait_for(lambda: not armed.obs.send({"type": "status"})["ramping"], 10, "the ramp to 0 V")
    with pytest.raises(FailedStatus) as err:
        RE(bps.mv(rig.position_um, 2.0))
    assert "refused in state 'disarmed': send arm first" in str(err.value.__cause__)
    # a plan that stages needs the rig armed too: run_start is refused with the daemon's message
    with pytest.raises(FailedStatus) as err:
        RE(bp.scan([rig.deflection_um], rig.position_um, 0, 1, 2))
    assert "refused {\"type\": \"run_start\"" in str(err.value.__cause__)
    assert "send arm first" in str(err.value.__cause__)


def test_the_shaper_set_reaches_the_daemon(armed):
    RE, rig = armed.RE, armed.rig
    RE(bps.mv(rig.shaper, "zvdd"))
    assert armed.obs.send({"type": "status"})["shaper"]["name"] == "zvdd"
    assert rd(RE, rig.shaper) == "zvdd"
    RE(bps.mv(rig.position_um, 2.0))  # moves with the new shaper
    with pytest.raises(FailedStatus) as err:
        RE(bps.mv(rig.shaper, "warp9"))
    assert "warp9" in str(err.value.__cause__) and "refused" in str(err.value.__cause__)
    assert armed.obs.send({"type": "status"})["shaper"]["name"] == "zvdd"
    RE(bps.mv(rig.shaper, "zvd"))
    assert armed.obs.send({"type": "status"})["shaper"]["name"] == "zvd"


def _unreachable(RE, rig, timeout_s: float) -> None:
    """A band narrower than the sensor's noise: the move cannot settle."""
    p = rig.position_um
    RE(bps.mv(p.settle_accuracy, 0.0, p.settle_min_band_um, 1e-4, p.settle_noise_um, 1e-4, p.settle_timeout_s,
              timeout_s))


def _restore(RE, rig) -> None:
    p = rig.position_um
    c = SettleCriterion()
    RE(bps.mv(p.settle_accuracy, c.accuracy, p.settle_min_band_um, c.min_band_um, p.settle_noise_um, c.noise_um,
              p.settle_timeout_s, c.timeout_s))


def test_a_move_that_does_not_settle_times_out_with_where_it_stands(armed):
    RE, rig = armed.RE, armed.rig
    _unreachable(RE, rig, 0.3)
    try:
        with pytest.raises(FailedStatus) as err:
            RE(bps.mv(rig.position_um, 3.0))
    finally:
        _restore(RE, rig)
    text = str(err.value.__cause__)
    assert "the step to 3 um did not settle within 0.3 s" in text, text
    assert re.search(r"the deflection is [+-][0-9.e-]+ um from it, its window's mean [+-][0-9.e-]+ um "
                     r"\(band \+-0\.000[0-9]+ um, the mean's \+-0\.000[0-9]+ um, window 10 ms\)", text), text
    assert armed.obs.send({"type": "status"})["state"] == "armed"


def test_stop_ends_the_move_holds_the_reference_and_stays_armed(armed):
    RE, rig = armed.RE, armed.rig
    _unreachable(RE, rig, 30.0)

    def plan():
        yield from bps.abs_set(rig.position_um, 4.0, group="move")
        yield from bps.sleep(0.2)
        yield from bps.stop(rig.position_um)
        yield from bps.wait("move")

    try:
        with pytest.raises(FailedStatus) as err:
            RE(plan())
    finally:
        _restore(RE, rig)
    assert "was stopped" in str(err.value.__cause__)
    status = armed.obs.send({"type": "status"})
    assert status["state"] == "armed" and status["reference"]["value_um"] == 4.0
    # a sine another client started: stop holds the reference where the sine is, still armed
    assert armed.obs.send({"type": "sine", "amplitude_um": 2.0, "frequency_hz": 1.0, "offset_um": 4.0,
                           "cycles": 20})["ok"]
    time.sleep(0.3)
    RE(bps.stop(rig.position_um))
    ref = armed.obs.send({"type": "status"})["reference"]
    assert ref["kind"] == "hold" and 2.0 <= ref["value_um"] <= 6.0 and ref["value_um"] != 4.0, ref
    assert armed.obs.send({"type": "status"})["state"] == "armed"


def _ring_s(r: Rig, target: float) -> tuple[float, float]:
    """A step 0 -> ``target``: when the deflection last left the band, and when the move completed (s)."""
    RE = r.RE
    RE(bps.mv(r.rig.position_um, 0.0))
    RE(bps.mv(r.rig.position_um, target))
    k, y, move = _in_band_before_completion(r, target)
    outside = np.flatnonzero((k >= move.step_sample) & (np.abs(y - target) > move.band_um))
    last_out = int(k[outside[-1]])
    assert move.settled_sample >= last_out + move.criterion.window_s * FS, "completed before a full window in band"
    return (last_out - move.step_sample) / FS, (move.settled_sample - move.step_sample) / FS


def test_a_truth_the_model_was_not_fitted_to_is_waited_for(armed, tmp_path, RE):
    """A stiffer, less damped truth than the model: the ZVD shaper no longer cancels the ringing,
    so the step rings for longer; the move completes only once the telemetry is in band."""
    baseline, _ = _ring_s(armed, -8.0)  # the shipped truth, measured in the same run
    r = Rig(tmp_path, RE, {"driver": {"options": {"dynamics": {"omega_n_rad_s": 4500.0, "zeta": 0.01}}}})
    try:
        r.arm()
        rang, done = _ring_s(r.fresh(), -8.0)
    finally:
        r.close()
    print(f"[bluesky] step 0 -> -8 um, out of the band until: shipped truth {baseline * 1e3:.1f} ms, truth at "
          f"omega_n 4500 rad/s, zeta 0.01 {rang * 1e3:.1f} ms (completed {done * 1e3:.1f} ms after the step)")
    assert rang > 3 * baseline, (rang, baseline)


def test_the_rig_as_a_detector_carries_its_configuration(armed):
    RE, rig = armed.RE, armed.rig
    docs: list[tuple[str, dict]] = []
    token = RE.subscribe(lambda name, doc: docs.append((name, doc)))
    try:
        RE(bp.count([rig], 2))
    finally:
        RE.unsubscribe(token)
    start = next(d for n, d in docs if n == "start")
    (descriptor,) = [d for n, d in docs if n == "descriptor"]
    events = [d for n, d in docs if n == "event"]
    assert [set(e["data"]) for e in events] == [{"rig-deflection_um", "rig-voltage_v"}] * 2
    assert descriptor["hints"]["rig"]["fields"] == ["rig-deflection_um"]
    config = descriptor["configuration"]["rig"]["data"]
    assert set(config) == {"rig-shaper", "rig-run_path"}
    assert config["rig-run_path"].endswith(f"_scan{start['scan_id']}.mcap")


def test_no_daemon_fails_the_connect_naming_the_endpoint(RE):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(NotConnectedError) as err:
        with init_devices():
            nowhere = PiezoRig("nowhere", endpoint)  # noqa: F841
    assert endpoint in str(err.value) and "no daemon reachable" in str(err.value), str(err.value)


def test_credentials_as_the_command_lines(tmp_path, RE):
    """A daemon with [security]: the operator's user and password file move the rig; a viewer's cannot connect."""
    users = {"operator": "s3cret-op", "viewer": "look-only"}
    for path, text in ((tmp_path / "users.txt", "".join(f"{u}:{p}\n" for u, p in users.items())),
                       (tmp_path / "operator.pw", users["operator"] + "\n"), (tmp_path / "viewer.pw", users["viewer"])):
        path.write_text(text)
        path.chmod(0o600)
    security = {"security": {"enabled": True, "dictionary_file": str(tmp_path / "users.txt"), "operators": ["operator"]}}
    r = Rig(tmp_path, RE, security, observer={"user": "operator", "password": users["operator"]},
            user="operator", password_file=tmp_path / "operator.pw")
    try:
        r.arm()
        RE(bps.mv(r.rig.position_um, 2.0))
        assert r.obs.send({"type": "status"})["reference"]["value_um"] == 2.0
        with pytest.raises(NotConnectedError) as err:
            with init_devices():
                viewer = PiezoRig(r.name, r.endpoint, user="viewer", password_file=tmp_path / "viewer.pw")  # noqa: F841
        assert "security.operators" in str(err.value), str(err.value)
    finally:
        r.close()
