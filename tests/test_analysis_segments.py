"""Tests of piezo_hil.analysis.segments: segments from recorded commands."""

from __future__ import annotations

import math

import pytest

from piezo_hil.analysis.segments import Segment, effect_sample, find_segments, initial_settings
from piezo_hil.errors import ModelError

FS = 20_000.0


def rec(at, cmd, ok=True, handled=None, **reply):
    """A /commands record as RunFile.commands() returns it."""
    r = {"ok": True, "sample": at, **reply} if ok else {"ok": False, "error": "refused"}
    return {"log_time_ns": 0, "sample": handled if handled is not None else (at or 0) - 5, "command": cmd, "reply": r}


STEP = lambda x: {"type": "step", "target_um": x}  # noqa: E731


def test_steps_run_to_the_next_motion_command_and_the_run_end():
    cmds = [rec(100, STEP(5.0)), rec(900, STEP(0.0))]
    segs = find_segments(cmds, sample_rate_hz=FS, end_sample=2000, shaper="none")
    assert [(s.kind, s.start_sample, s.stop_sample, s.end_reason) for s in segs] == [
        ("step", 100, 900, "next_command"),
        ("step", 900, 2000, "run_end"),
    ]
    assert [s.index for s in segs] == [0, 1]
    assert segs[0].target_um == 5.0 and segs[0].length == 800 and segs[0].program_samples is None
    assert segs[0].motion_stop_sample == 900


def test_refused_commands_change_nothing():
    cmds = [rec(100, STEP(5.0)), rec(None, STEP(9.0), ok=False, handled=400),
            rec(None, {"type": "shaper", "name": "zv"}, ok=False, handled=450), rec(900, STEP(0.0))]
    segs = find_segments(cmds, sample_rate_hz=FS, end_sample=2000, shaper="none")
    assert [(s.start_sample, s.target_um, s.shaper) for s in segs] == [(100, 5.0, "none"), (900, 0.0, "none")]


def test_shaper_and_compensation_follow_their_commands():
    cmds = [
        rec(100, STEP(5.0)),
        rec(500, {"type": "shaper", "name": "zvd"}),
        rec(600, {"type": "hysteresis_compensation", "enabled": False}),
        rec(900, STEP(0.0)),
        rec(1200, {"type": "shaper", "name": "none"}),
        rec(1300, STEP(3.0)),
    ]
    segs = find_segments(cmds, sample_rate_hz=FS, end_sample=2000, shaper="zv", hysteresis_compensation=True)
    assert [(s.shaper, s.hysteresis_compensation) for s in segs] == [("zv", True), ("zvd", False), ("none", False)]
    assert segs[0].changes == ("shaper zvd at sample 500", "hysteresis_compensation False at sample 600")
    assert segs[1].changes == ("shaper none at sample 1200",)


def test_disarm_and_faults_end_a_segment():
    cmds = [rec(100, STEP(5.0)), rec(700, {"type": "disarm"}), rec(800, {"type": "arm"}), rec(1000, STEP(2.0))]
    faults = [{"log_time_ns": 0, "sample": 1500, "code": "sensor"}]
    segs = find_segments(cmds, sample_rate_hz=FS, end_sample=2000, faults=faults)
    assert [(s.start_sample, s.stop_sample, s.end_reason) for s in segs] == [
        (100, 700, "disarm"), (1000, 1500, "fault")]


def test_sine_and_trajectory_program_lengths_match_the_reference_generator():
    sine = {"type": "sine", "amplitude_um": 5.0, "frequency_hz": 3.0, "offset_um": 5.0, "cycles": 2.5}
    traj = {"type": "trajectory", "points_um": [0.0, 1.0, 3.0, 2.0], "dt_s": 0.0013}
    traj_rate = {"type": "trajectory", "points_um": [0.0, 1.0, 3.0], "sample_rate_hz": 1000.0}
    cmds = [rec(0, sine), rec(100_000, traj), rec(110_000, traj_rate)]
    segs = find_segments(cmds, sample_rate_hz=FS, end_sample=200_000)
    assert segs[0].program_samples == round(2.5 * FS / 3.0)
    assert segs[0].motion_stop_sample == round(2.5 * FS / 3.0)
    assert segs[0].frequency_hz == 3.0
    # resample_path: floor((len - 1) dt fs) + 1 samples
    assert segs[1].program_samples == math.floor(3 * 0.0013 * FS + 1e-9) + 1
    assert segs[2].program_samples == 2 * 20 + 1
    assert segs[2].motion_stop_sample == 110_041 and segs[2].stop_sample == 200_000


def test_a_sine_cut_short_by_the_next_command_stops_there():
    sine = {"type": "sine", "amplitude_um": 5.0, "frequency_hz": 1.0, "cycles": 10}
    segs = find_segments([rec(0, sine), rec(30_000, STEP(0.0))], sample_rate_hz=FS, end_sample=100_000)
    assert segs[0].program_samples == 200_000
    assert segs[0].motion_stop_sample == 30_000


def test_the_daemons_reply_overrides_the_computed_program_length():
    sine = {"type": "sine", "amplitude_um": 5.0, "frequency_hz": 1.0, "cycles": 1}
    cmds = [rec(0, sine, end_sample=12_345), rec(20_000, sine, reference={"kind": "sine", "samples": 4321}),
            rec(40_000, sine, samples=999), rec(60_000, STEP(1.0), end_sample=60_000)]
    segs = find_segments(cmds, sample_rate_hz=FS, end_sample=100_000)
    assert [s.program_samples for s in segs] == [12_345, 4321, 999, None]


def test_segments_are_clipped_to_the_recorded_samples():
    cmds = [rec(100, STEP(1.0)), rec(5000, STEP(2.0)), rec(9000, STEP(3.0)), rec(20_000, STEP(4.0))]
    segs = find_segments(cmds, sample_rate_hz=FS, first_sample=1000, end_sample=10_000)
    assert [(s.start_sample, s.stop_sample) for s in segs] == [(1000, 5000), (5000, 9000), (9000, 10_000)]


def test_commands_are_ordered_by_effect_sample_not_by_record_order():
    cmds = [rec(900, STEP(0.0)), rec(100, STEP(5.0))]
    segs = find_segments(cmds, sample_rate_hz=FS, end_sample=2000)
    assert [s.start_sample for s in segs] == [100, 900]


def test_effect_sample_uses_the_reply_then_the_record():
    assert effect_sample({"sample": 10, "reply": {"ok": True, "sample": 20}}) == 20
    assert effect_sample({"sample": 10, "reply": {"ok": True}}) == 10
    assert effect_sample({"sample": 10, "reply": {"ok": False, "sample": 20}}) is None
    assert effect_sample({"sample": None, "reply": {"ok": True}}) is None
    assert effect_sample({"sample": 10, "reply": {"ok": "yes"}}) is None


def test_initial_settings_read_the_config_with_the_daemon_defaults():
    assert initial_settings({"compensation": {"shaper": "zv", "hysteresis_compensation": False}}) == ("zv", False)
    assert initial_settings({}) == ("zvd", True)
    assert initial_settings(None) == ("zvd", True)
    cfg = {"compensation": {"shaper": "zv", "hysteresis_compensation": True}}
    events = [{"event": "arm", "label": "x"},
              {"event": "run_open", "shaper": {"name": "zvdd", "impulses": 4}, "hysteresis_compensation": False},
              {"event": "arm", "shaper": "none"}]
    assert initial_settings(cfg, events) == ("zvdd", False)  # the first event carrying the state
    assert initial_settings(cfg, [{"event": "shaper", "shaper": {"name": "ei"}}]) == ("zv", True)


def test_non_motion_commands_and_malformed_records_are_ignored():
    cmds = [rec(10, {"type": "status"}), {"sample": 3, "command": "x", "reply": {"ok": True}},
            rec(20, {"type": "run_start", "label": "a"}), rec(100, STEP(1.0))]
    segs = find_segments(cmds, sample_rate_hz=FS, end_sample=200)
    assert len(segs) == 1 and isinstance(segs[0], Segment)


def test_a_motion_command_without_its_fields_is_an_error():
    with pytest.raises(ModelError, match="without 'target_um'"):
        find_segments([rec(5, {"type": "step"})], sample_rate_hz=FS, end_sample=100)
    with pytest.raises(ModelError, match="without dt_s or sample_rate_hz"):
        find_segments([rec(5, {"type": "trajectory", "points_um": [0, 1]})], sample_rate_hz=FS, end_sample=100)
    with pytest.raises(ModelError, match="sample_rate_hz = 0"):
        find_segments([], sample_rate_hz=0.0, end_sample=100)
