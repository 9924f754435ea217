"""Tests of piezo_hil.analysis.session: analysis of real MCAP runs with analytic responses."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
from scipy import signal

from piezo_hil.analysis.harmonic import harmonic_response
from piezo_hil.analysis.session import AnalysisOptions, analyze_run, build_json
from piezo_hil.cli import main
from piezo_hil.errors import ModelError, RecordingError
from piezo_hil.edges.recording import RunWriter
from piezo_hil.edges.telemetry import FLAG_ARMED
from piezo_hil.edges.telemetry import FLAG_LATE

FS = 20_000.0
DT = 1.0 / FS
WN, ZETA = 3092.0, 0.029  # the paper's mode
WD = WN * math.sqrt(1 - ZETA**2)
K = math.exp(-ZETA * math.pi / math.sqrt(1 - ZETA**2))  # overshoot ratio of eq. 1
CONFIG = {"block_size": 20, "compensation": {"shaper": "none", "hysteresis_compensation": True}}


def unit_step(t):
    """Analytic unit-step response of eq. 1 (0 before t = 0)."""
    t = np.asarray(t, dtype=float)
    tp = np.maximum(t, 0.0)
    y = 1 - np.exp(-ZETA * WN * tp) * (np.cos(WD * tp) + ZETA / math.sqrt(1 - ZETA**2) * np.sin(WD * tp))
    return np.where(t >= 0, y, 0.0)


def fine_settling_and_rise(band=0.02, t_end=0.25):
    """Settling and 10-90 % rise time of eq. 1 on a 0.1 us grid (independent of the sample rate)."""
    tf = np.arange(0.0, t_end, 1e-7)
    u = unit_step(tf)
    settle = tf[np.nonzero(np.abs(u - 1) > band)[0][-1]]
    rise = tf[np.argmax(u >= 0.9)] - tf[np.argmax(u >= 0.1)]
    return settle, rise


def play(u, r, z0):
    """Backlash (play) operator of threshold r, written out independently of piezo_hil.hysteresis."""
    z = np.empty_like(u)
    prev = z0
    for i, x in enumerate(u):
        prev = min(max(prev, x - r), x + r)
        z[i] = prev
    return z


def write_run(path, ref, defl, commands=(), *, volt=None, flags=None, first=0, faults=(), stats=(), events=(),
              config=CONFIG, block=20, close=True):
    """Record signals and commands with the real RunWriter (``commands``: (effect sample, command))."""
    n = len(ref)
    volt = np.asarray(ref) / 0.375 if volt is None else volt
    flags = np.full(n, FLAG_ARMED, np.uint8) if flags is None else flags
    w = RunWriter(path, rig="test", label="analysis", sample_rate_hz=FS, config=config, models={},
                  background=False)
    for at, cmd in commands:
        reply = {"ok": True, "sample": at} if at is not None else {"ok": False, "error": "refused"}
        w.write_command(cmd, reply, (at or first) - 7)
    for f in faults:
        w.write_fault(f)
    for s in stats:
        w.write_stats(s)
    for e in events:
        w.write_event(e)
    for k in range(0, n, block):
        w.write_samples(first + k, ref[k : k + block], ref[k : k + block], volt[k : k + block],
                        defl[k : k + block], flags[k : k + block])
    if close:
        w.close()
    return w


def two_steps(n_hold=6000, pre=1000):
    """0 -> 15 um at sample ``pre``, then 15 -> 5 um ``n_hold`` later, eq. 1 responses."""
    n = pre + 2 * n_hold
    k = np.arange(n)
    s1, s2 = pre, pre + n_hold
    ref = np.where(k < s1, 0.0, np.where(k < s2, 15.0, 5.0))
    defl = 15.0 * unit_step((k - s1) * DT) - 10.0 * unit_step((k - s2) * DT)
    cmds = [(s1, {"type": "step", "target_um": 15.0}), (s2 - 500, {"type": "shaper", "name": "zvd"}),
            (s2, {"type": "step", "target_um": 5.0}), (None, {"type": "step", "target_um": 99.0})]
    return ref, defl, cmds, (s1, s2)


@pytest.fixture(scope="module")
def step_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("steps") / "steps.mcap"
    ref, defl, cmds, starts = two_steps()
    write_run(path, ref, defl, cmds)
    return path, starts


LONG = AnalysisOptions(step_window_s=0.25, step_final_s=0.05)


def test_step_metrics_of_an_analytic_second_order_response(step_run):
    path, (s1, s2) = step_run
    res = analyze_run(path, LONG)
    assert [s["start_sample"] for s in res.steps] == [s1, s2]  # the refused step is not a segment
    settle, rise = fine_settling_and_rise()
    os_tol = 100 * K * (WD * DT) ** 2 / 8 + 0.01  # the sampled peak misses the true one by at most this
    for row, start, target, size in zip(res.steps, (0.0, 15.0), (15.0, 5.0), (15.0, -10.0)):
        assert row["target_um"] == target
        assert row["start_um"] == pytest.approx(start, abs=1e-6)
        assert row["step_um"] == pytest.approx(size, abs=1e-6)
        assert abs(row["overshoot_percent"] - 100 * K) <= os_tol, (row["overshoot_percent"], 100 * K)
        assert abs(row["settling_time_ms"] / 1e3 - settle) <= DT, (row["settling_time_ms"], settle * 1e3)
        assert abs(row["rise_time_ms"] / 1e3 - rise) <= DT / 10, (row["rise_time_ms"], rise * 1e3)
        assert abs(row["peak_time_ms"] / 1e3 - math.pi / WD) <= DT / 2 + 1e-12
        assert row["steady_state_error_um"] == pytest.approx(0.0, abs=1e-5)
        assert row["window_ms"] == pytest.approx(250.0)
    assert [r["shaper"] for r in res.steps] == ["none", "zvd"]
    assert res.steps[0]["changes"] == [f"shaper zvd at sample {s2 - 500}"]
    assert res.run["truncated"] is False and res.run["damage"] is None


def test_residual_vibration_is_the_tail_peak_to_peak(step_run):
    path, _ = step_run
    res = analyze_run(path, AnalysisOptions(step_window_s=0.06))
    row = res.steps[0]
    # the tail is the record's last 10 % (54 to 60 ms); its peak-to-peak lies between twice the
    # decay envelope at its two ends
    env = lambda t: 15.0 * math.exp(-ZETA * WN * t) / math.sqrt(1 - ZETA**2)  # noqa: E731
    assert 2 * env(0.060) <= row["residual_vibration_um"] <= 2 * env(0.054)
    assert row["residual_vibration_percent"] == pytest.approx(100 * row["residual_vibration_um"] / 15.0, rel=1e-3)
    assert math.isinf(row["settling_time_ms"]) or row["settling_time_ms"] <= 60.0


def test_a_step_not_settled_in_its_record_reports_infinite_settling(step_run):
    path, _ = step_run
    res = analyze_run(path, AnalysisOptions(step_window_s=0.03))
    assert math.isinf(res.steps[0]["settling_time_ms"]) and "not settled" in res.steps[0]["note"]
    assert res.to_dict()["steps"][0]["settling_time_ms"] is None  # strict JSON: no inf


def test_sensor_dropouts_are_skipped(tmp_path):
    ref, defl, cmds, (s1, _) = two_steps()
    defl = defl.copy()
    defl[s1 + 300 : s1 + 340] = np.nan  # 2 ms without a sensor value, after the peak
    write_run(tmp_path / "nan.mcap", ref, defl, cmds)
    row = analyze_run(tmp_path / "nan.mcap", LONG).steps[0]
    assert abs(row["overshoot_percent"] - 100 * K) <= 100 * K * (WD * DT) ** 2 / 8 + 0.01


def sine_run(path, f_hz=2.0, cycles=3, h0=0.3, h1=0.1, r_v=5.0, pre=200):
    """Sine reference 7.5 + 7.5 sin, U = ref / 0.375 (0..40 V), deflection = h0 U + h1 play_r(U)."""
    n_sine = int(round(cycles * FS / f_hz))
    n = pre + n_sine + 200
    j = np.arange(n) - pre
    ref = np.where(j < 0, 7.5, 7.5 + 7.5 * np.sin(2 * np.pi * f_hz * np.clip(j, 0, n_sine) / FS))
    u = ref / 0.375
    y = h0 * u + h1 * play(u, r_v, u[0])
    cmd = {"type": "sine", "amplitude_um": 7.5, "frequency_hz": f_hz, "offset_um": 7.5, "cycles": cycles}
    write_run(path, ref, y, [(pre, cmd)], volt=u)
    return ref, u, y, pre, n_sine


def test_sine_hysteresis_of_a_backlash_loop(tmp_path):
    h0, h1, r = 0.3, 0.1, 5.0
    ref, u, y, pre, n_sine = sine_run(tmp_path / "sine.mcap", h0=h0, h1=h1, r_v=r)
    row = analyze_run(tmp_path / "sine.mcap").sines[0]
    # branches h0 U + h1 (U -+ r): gap 2 h1 r; output from h1 (0 + r) to h0 40 + h1 (40 - r)
    expected = 100 * 2 * h1 * r / (h0 * 40 + h1 * 35 - h1 * 5)
    assert row["hysteresis_percent"] == pytest.approx(expected, abs=0.05)
    assert row["hysteresis_reference_percent"] == pytest.approx(expected, abs=0.05)  # ref is proportional to U
    assert row["hysteresis_shaped_percent"] == pytest.approx(expected, abs=0.05)  # shaped = ref here
    assert (row["cycles_whole"], row["cycles_analysed"]) == (3, 2)
    a0, a1 = pre + n_sine // 3, pre + n_sine
    assert (row["analysed_from_sample"], row["analysed_to_sample"]) == (a0, a1)
    e = y[a0:a1].astype(np.float32).astype(float) - ref[a0:a1].astype(np.float32)
    assert row["tracking_rms_um"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-6)
    assert row["tracking_peak_um"] == pytest.approx(np.max(np.abs(e)), rel=1e-6)
    assert row["tracking_rms_percent"] == pytest.approx(100 * row["tracking_rms_um"] / 15.0, rel=1e-6)
    assert row["reference_range_um"] == pytest.approx(15.0, rel=1e-6)


def test_sine_gain_and_phase(tmp_path):
    f_hz, g, phi = 40.0, 0.8, -0.6
    n = int(FS / f_hz * 10)
    j = np.arange(n)
    ref = 5.0 + 4.0 * np.sin(2 * np.pi * f_hz * j / FS)
    y = 5.2 + 4.0 * g * np.sin(2 * np.pi * f_hz * j / FS + phi)
    cmd = {"type": "sine", "amplitude_um": 4.0, "frequency_hz": f_hz, "offset_um": 5.0, "cycles": 10}
    write_run(tmp_path / "gp.mcap", ref, y, [(0, cmd)], volt=2.0 * ref)
    row = analyze_run(tmp_path / "gp.mcap").sines[0]
    assert row["gain"] == pytest.approx(g, abs=1e-6)
    assert row["phase_deg"] == pytest.approx(math.degrees(phi), abs=1e-4)
    assert row["voltage_gain_v_per_um"] == pytest.approx(2.0, abs=1e-6)
    assert row["deflection_offset_um"] == pytest.approx(5.2, abs=1e-5)


def test_a_sine_cut_before_one_cycle_is_reported_not_measured(tmp_path):
    n = 5000
    ref = np.full(n, 1.0)
    cmds = [(0, {"type": "sine", "amplitude_um": 1.0, "frequency_hz": 1.0, "cycles": 4}),
            (3000, {"type": "step", "target_um": 1.0})]
    write_run(tmp_path / "cut.mcap", ref, ref.copy(), cmds)
    res = analyze_run(tmp_path / "cut.mcap")
    assert res.sines[0]["hysteresis_percent"] is None and "less than one whole cycle" in res.sines[0]["error"]
    assert "no step" in res.steps[0]["error"]


def steady_sine(f_hz, amp=1.0, cycles=6):
    n = int(round(cycles * FS / f_hz))
    phi = 2 * np.pi * f_hz * np.arange(n) / FS
    h = WN**2 / (WN**2 - (2 * np.pi * f_hz) ** 2 + 2j * ZETA * WN * 2 * np.pi * f_hz)
    return amp * np.sin(phi), amp * abs(h) * np.sin(phi + np.angle(h)), h


def test_a_sweep_of_sines_gives_the_harmonic_response_and_its_peak(tmp_path):
    freqs = [100.0, 300.0, 450.0, 480.0, 490.0, 500.0, 520.0, 700.0, 1500.0]
    refs, ys, cmds, hs, at = [], [], [], [], 0
    for f in freqs:
        r, y, h = steady_sine(f)
        refs.append(r), ys.append(y), hs.append(h)
        cmds.append((at, {"type": "sine", "amplitude_um": 1.0, "frequency_hz": f, "cycles": 6}))
        at += len(r)
    write_run(tmp_path / "sweep.mcap", np.concatenate(refs), np.concatenate(ys), cmds)
    res = analyze_run(tmp_path / "sweep.mcap")
    assert len(res.harmonic) == 1
    hr = res.harmonic[0]
    assert (hr["source"], hr["shaper"], hr["segments"]) == ("sines", "none", list(range(len(freqs))))
    want = harmonic_response(freqs, hs)
    assert np.allclose(hr["magnitude_db"], want.magnitude_db, atol=1e-4)
    assert np.allclose(hr["phase_deg"], want.phase_deg, atol=1e-3)
    f_r = WN * math.sqrt(1 - 2 * ZETA**2) / (2 * math.pi)
    assert abs(hr["peak"]["frequency_hz"] - f_r) < 10.0, "within the sweep's spacing around the peak"
    assert hr["peak"]["magnitude_db"] == pytest.approx(want.peak.magnitude_db, abs=1e-3)


def test_too_few_frequencies_make_no_sweep(tmp_path):
    r1, y1, _ = steady_sine(100.0)
    r2, y2, _ = steady_sine(200.0)
    cmds = [(0, {"type": "sine", "amplitude_um": 1.0, "frequency_hz": 100.0, "cycles": 6}),
            (len(r1), {"type": "sine", "amplitude_um": 1.0, "frequency_hz": 200.0, "cycles": 6})]
    write_run(tmp_path / "two.mcap", np.concatenate([r1, r2]), np.concatenate([y1, y2]), cmds)
    res = analyze_run(tmp_path / "two.mcap")
    assert res.harmonic == [] and "harmonic" not in res.to_dict()


def test_a_chirp_trajectory_gives_the_harmonic_response(tmp_path):
    n = int(2.0 * FS)
    t = np.arange(n) / FS
    ref = 5.0 + 1.0 * signal.chirp(t, 20.0, t[-1], 1500.0, method="logarithmic", phi=-90)
    b, a = signal.cont2discrete(([WN**2], [1, 2 * ZETA * WN, WN**2]), DT, method="zoh")[:2]
    b = np.ravel(b)
    y = 5.0 + signal.lfilter(b, a, ref - 5.0)
    cmd = {"type": "trajectory", "points_um": ref.tolist(), "dt_s": DT}
    write_run(tmp_path / "chirp.mcap", ref, y, [(0, cmd)])
    res = analyze_run(tmp_path / "chirp.mcap")
    tr = res.trajectories[0]
    assert tr["broadband"] and tr["analysed_samples"] == n
    hr = next(h for h in res.harmonic if h["source"] == "trajectory")
    f = np.asarray(hr["frequency_hz"])
    _, h_true = signal.freqz(b, a, worN=f, fs=FS)
    low = (f > 40) & (f < 300)
    err = np.abs(np.asarray(hr["magnitude_db"])[low] - 20 * np.log10(np.abs(h_true[low])))
    assert err.max() < 0.5, f"magnitude error up to {err.max():.2f} dB below the resonance"
    f_r = WN * math.sqrt(1 - 2 * ZETA**2) / (2 * math.pi)
    assert abs(hr["peak"]["frequency_hz"] - f_r) < 2 * FS / 4096, "within two Welch bins"


def test_health_from_flags_stats_events_and_faults(tmp_path):
    n = 4000
    ref = np.full(n, 2.0)
    flags = np.full(n, FLAG_ARMED, np.uint8)
    flags[1000:1040] |= FLAG_LATE  # two late 20-sample blocks
    stats = [{"sample": 0, "late_blocks": 10, "lost_samples": 3, "worst_lateness_us": 150.0,
              "lateness_us": {"p50": 10.0, "p99": 90.0}},
             {"sample": 3000, "late_blocks": 12, "lost_samples": 10, "worst_lateness_us": 2500.0,
              "lateness_us": {"p50": 10.0, "p99": 120.0}}]
    events = [{"event": "overrun", "sample": 1000, "lost_samples": 7}, {"event": "arm", "sample": 0}]
    faults = [{"kind": "sensor", "cause": "out of range", "sample": 3500}]
    cmds = [(100, {"type": "step", "target_um": 2.0})]
    write_run(tmp_path / "h.mcap", ref, ref.copy(), cmds, flags=flags, stats=stats, events=events, faults=faults)
    res = analyze_run(tmp_path / "h.mcap")
    h = res.health
    assert (h["late_blocks"], h["late_samples"], h["lost_samples"], h["overruns"]) == (2, 40, 7, 1)
    assert h["worst_lateness_us"] == 2500.0 and h["lateness_us"] == {"p50": 10.0, "p99": 120.0}
    assert h["fault_count"] == 1 and h["faults"][0]["cause"] == "out of range"
    assert h["flag_samples"]["armed"] == n and h["flag_samples"]["late"] == 40
    assert res.steps[0]["stop_sample"] == 3500 and res.steps[0]["end_reason"] == "fault"


def test_memory_is_bounded_by_the_options(tmp_path):
    f_hz, cycles = 0.5, 2  # 80,000 samples of sine
    n = int(cycles * FS / f_hz)
    ref = 1.0 + np.sin(2 * np.pi * f_hz * np.arange(n) / FS)
    y = 0.9 * ref
    cmd = {"type": "sine", "amplitude_um": 1.0, "frequency_hz": f_hz, "offset_um": 1.0, "cycles": cycles}
    write_run(tmp_path / "slow.mcap", ref, y, [(0, cmd)], block=1000)
    calls = []
    opt = AnalysisOptions(max_trace_samples=1000, timeline_bins=16, keep_traces=1)
    res = analyze_run(tmp_path / "slow.mcap", opt, progress=lambda done, total: calls.append((done, total)))
    trace = res.traces["sines"][0]
    assert len(trace["deflection_um"]) <= 1000 and res.sines[0]["hysteresis_trace_decimation"] == 40
    assert res.sines[0]["hysteresis_percent"] == pytest.approx(0.0, abs=0.05)
    assert res.sines[0]["gain"] == pytest.approx(0.9, rel=1e-6)
    tl = res.traces["timeline"]
    assert len(tl["t_s"]) <= 16 and tl["bin_s"] * 16 >= n / FS
    assert np.nanmax(tl["peak_um"]) == pytest.approx(0.2, rel=1e-5)  # |0.9 ref - ref| peaks at 0.1 * 2
    assert [d for d, _ in calls] == sorted(d for d, _ in calls) and calls[-1] == (n, n)


def test_options_are_validated():
    with pytest.raises(ModelError, match="band = 1.5"):
        AnalysisOptions(band=1.5)
    with pytest.raises(ModelError, match="step_window_s = 0"):
        AnalysisOptions(step_window_s=0.0)
    with pytest.raises(ModelError, match="max_trace_samples = 5 must be an integer >= 100"):
        AnalysisOptions(max_trace_samples=5)


# ---------------------------------------------------------------------------- damaged files and the CLI
def test_a_truncated_file_is_analysed_up_to_its_last_complete_chunk(tmp_path, capsys):
    n = int(3.0 * FS)
    k = np.arange(n)
    s1, s2 = 2000, int(2.6 * FS)
    ref = np.where(k < s1, 0.0, np.where(k < s2, 15.0, 0.0))
    defl = 15.0 * unit_step((k - s1) * DT) - 15.0 * unit_step((k - s2) * DT)
    full = tmp_path / "full.mcap"
    write_run(full, ref, defl, [(s1, {"type": "step", "target_um": 15.0}), (s2, {"type": "step", "target_um": 0.0})])
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    res = analyze_run(cut)
    assert res.run["truncated"] is True and "lost" in res.run["damage"]
    assert 0 < res.run["sample_count"] < n and res.run["sample_count"] % 1000 == 0
    assert len(res.steps) == 1 and res.steps[0]["end_reason"] == "run_end"  # the second step was in the lost part
    assert abs(res.steps[0]["overshoot_percent"] - 100 * K) <= 100 * K * (WD * DT) ** 2 / 8 + 0.05
    assert main(["analyze", str(cut)]) == 0
    out, err = capsys.readouterr()
    assert "warning" in err and "lost" in err and "WARNING" in out


def test_an_unclosed_run_is_analysed(tmp_path):
    ref, defl, cmds, (s1, _) = two_steps()
    path = tmp_path / "open.mcap"
    w = write_run(path, ref, defl, cmds, close=False)
    w.flush()
    copy = tmp_path / "killed.mcap"
    shutil.copyfile(path, copy)  # what a killed daemon leaves: no summary, no footer
    w.close()
    res = analyze_run(copy, LONG)
    assert res.run["truncated"] is True and "not closed" in res.run["damage"]
    assert len(res.steps) == 2 and abs(res.steps[0]["overshoot_percent"] - 100 * K) < 0.3


def test_a_file_that_is_not_mcap_is_a_clear_error(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("just some text, not a recording\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        analyze_run(bad)
    proc = subprocess.run([sys.executable, "-m", "piezo_hil.cli", "analyze", str(bad)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    assert "not an MCAP file" in proc.stderr and "Traceback" not in proc.stderr and proc.stdout == ""
    missing = subprocess.run([sys.executable, "-m", "piezo_hil.cli", "analyze", str(tmp_path / "none.mcap")],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "cannot read run file" in missing.stderr and "Traceback" not in missing.stderr


def test_cli_json_keys_for_one_file(step_run, capsys):
    path, (s1, s2) = step_run
    assert main(["analyze", "--json", "--step-window-ms", "250", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("steps", "sines", "health", "runs", "trajectories", "path", "sample_rate_hz", "truncated"):
        assert key in out, key
    assert len(out["runs"]) == 1 and out["runs"][0]["steps"] == out["steps"]
    step = out["steps"][0]
    for key in ("start_sample", "target_um", "shaper", "overshoot_percent", "settling_time_ms", "rise_time_ms",
                "steady_state_error_um", "residual_vibration_um", "final_error_um", "final_error_percent",
                "hold_final_um", "hold_s"):
        assert key in step, key
    assert (step["start_sample"], step["target_um"], step["shaper"]) == (s1, 15.0, "none")
    assert abs(step["final_error_um"]) < 1e-4  # the analytic response has settled at its target
    assert abs(step["overshoot_percent"] - 100 * K) < 0.3
    for key in ("late_blocks", "lost_samples", "worst_lateness_us", "fault_count"):
        assert key in out["health"], key


def test_cli_json_for_several_files_and_a_bad_one(step_run, tmp_path, capsys):
    path, _ = step_run
    _, _, _, _, _ = sine_run(tmp_path / "sine.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x00" * 64)
    assert main(["analyze", "--json", str(path), str(tmp_path / "sine.mcap")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"runs"} and len(out["runs"]) == 2
    sine = out["runs"][1]["sines"][0]
    assert "hysteresis_percent" in sine and "tracking_rms_um" in sine and sine["hysteresis_percent"] > 5
    assert main(["analyze", "--json", str(path), str(bad)]) == 2
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert "error" in out["runs"][1] and "not an MCAP file" in out["runs"][1]["error"]
    assert "not an MCAP file" in captured.err


def test_terminal_tables(step_run, capsys):
    path, _ = step_run
    assert main(["analyze", str(path)]) == 0
    out = capsys.readouterr().out
    assert "Steps" in out and "overshoot %" in out and "Loop health" in out
    assert "zvd" in out


def test_build_json_shape():
    assert build_json([RecordingError("x: not an MCAP file")], ["x"]) == {
        "runs": [{"path": "x", "error": "x: not an MCAP file"}]}


def test_report_writes_markdown_and_figures(step_run, tmp_path, capsys):
    path, _ = step_run
    sine_run(tmp_path / "sine.mcap")
    freqs = [200.0, 450.0, 490.0, 530.0, 900.0]
    parts = [steady_sine(f) for f in freqs]
    starts = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    write_run(tmp_path / "sweep.mcap", np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
              [(int(s), {"type": "sine", "amplitude_um": 1.0, "frequency_hz": f, "cycles": 6})
               for s, f in zip(starts, freqs)])
    out = tmp_path / "report"
    assert main(["analyze", "--report", str(out), str(path), str(tmp_path / "sine.mcap"),
                 str(tmp_path / "sweep.mcap")]) == 0
    capsys.readouterr()
    md = (out / "report.md").read_text()
    for title in ("### Steps", "### Sines", "### Step responses", "### Hysteresis loops", "### Harmonic response",
                  "### Tracking error over time", "### Loop health"):
        assert title in md, title
    images = [line[line.index("(") + 1 : -1] for line in md.splitlines() if line.startswith("![")]
    assert len(images) == 3 + 2 + 2  # steps run: steps, tracking; sine run: hysteresis, tracking; sweep: +bode
    for name in images:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_a_run_without_samples(tmp_path, capsys):
    RunWriter(tmp_path / "empty.mcap", rig="test", label="e", sample_rate_hz=FS, config=CONFIG, models={},
              background=False).close()
    res = analyze_run(tmp_path / "empty.mcap")
    assert (res.steps, res.sines, res.run["sample_count"], res.health["samples"]) == ([], [], 0, 0)
    assert main(["analyze", str(tmp_path / "empty.mcap")]) == 0
    assert "0 samples" in capsys.readouterr().out


def test_run_segments_and_segment_samples_for_calibration(step_run):
    from piezo_hil.analysis.session import run_segments, segment_samples

    path, (s1, s2) = step_run
    segs = run_segments(path)
    assert [(s.kind, s.start_sample, s.stop_sample, s.shaper) for s in segs] == [
        ("step", s1, s2, "none"), ("step", s2, s2 + 6000, "zvd")]
    data = segment_samples(path, segs[0])
    assert data["first_sample"] == s1 and len(data["deflection_um"]) == s2 - s1
    assert np.allclose(data["deflection_um"], 15.0 * unit_step(np.arange(s2 - s1) * DT), atol=1e-5)


def test_a_zero_amplitude_sine_is_reported_not_divided(tmp_path):
    n = 4000
    ref = np.full(n, 3.0)
    write_run(tmp_path / "zero.mcap", ref, ref + 0.01,
              [(0, {"type": "sine", "amplitude_um": 0.0, "frequency_hz": 10.0, "offset_um": 3.0, "cycles": 2})])
    row = analyze_run(tmp_path / "zero.mcap").sines[0]
    assert row["gain"] is None and "no component at 10 Hz" in row["error"]
    assert row["hysteresis_percent"] is None and "drive range" in row["error"]
    assert row["tracking_rms_um"] == pytest.approx(0.01, rel=1e-4)


# ---------------------------------------------------------------------------- a run recorded by the daemon
def test_a_run_recorded_by_the_daemon_on_the_simulated_cantilever(tmp_path):
    """The shipped config and model, a real daemon (unpaced): a ZVD step and a
    compensated sine, recorded and analysed (issue 4's targets: < 1 % overshoot, < 5 ms
    settling, < 2 % compensated hysteresis)."""
    import time

    from piezo_hil.testing import DaemonProcess, free_port

    port = free_port()
    rig = f"analysis{port}"
    endpoint = f"tcp/127.0.0.1:{port}"
    # --no-pace: a stall of this shared machine cannot fault the loop (overrun) and cut the sine
    proc = DaemonProcess(None, "--no-pace", rig=rig, runs=tmp_path / "runs", listen=endpoint)
    try:
        client = proc.client()
        with client as c:
            assert c.wait_alive(timeout=90.0), "the daemon did not come up"
            send = lambda cmd: c.command(cmd, timeout=10.0)  # noqa: E731

            def wait_sample(k: int) -> None:
                deadline = time.monotonic() + 60.0
                while c.status(timeout=10.0)["sample"] < k:
                    assert time.monotonic() < deadline, f"the loop did not reach sample {k}"
                    time.sleep(0.02)

            assert send({"type": "arm", "label": "analysis"})["ok"]
            assert send({"type": "shaper", "name": "zvd"})["ok"]
            step = send({"type": "step", "target_um": 10.0})
            wait_sample(step["sample"] + int(0.15 * FS))
            assert send({"type": "shaper", "name": "none"})["ok"]  # the paper's hysteresis test has no shaper
            # and no preview (with it the shaped reference is the pre-compensated sine, not the reference)
            sine = send({"type": "sine", "amplitude_um": 5.0, "offset_um": 5.0, "frequency_hz": 2.0, "cycles": 2,
                         "preview": False})
            wait_sample(sine["sample"] + int(1.1 * FS))
            assert send({"type": "disarm"})["ok"]
    finally:
        assert proc.stop(60) == 0, "".join(proc.stderr)
    (run,) = (tmp_path / "runs").glob("*.mcap")
    res = analyze_run(run)
    st, sn = res.steps[0], res.sines[0]
    assert (st["start_sample"], st["shaper"], st["target_um"]) == (step["sample"], "zvd", 10.0)
    assert st["overshoot_percent"] < 1.0 and st["settling_time_ms"] < 5.0, st
    assert sn["start_sample"] == sine["sample"] and sn["cycles_whole"] == 2, sn
    assert res.health["fault_count"] == 0, res.health["faults"]
    assert sn["shaper"] == "none" and sn["hysteresis_reference_percent"] < 2.0 < sn["hysteresis_percent"], sn
    assert sn["hysteresis_shaped_percent"] == pytest.approx(sn["hysteresis_reference_percent"], abs=0.05)
    assert res.health["stats_messages"] >= 1 and res.health["lost_samples"] == 0
    assert res.run["truncated"] is False


def test_a_step_settling_at_a_known_offset_reports_that_final_error_at_the_end_of_its_hold(tmp_path):
    # 0 -> 15 um, then 15 -> 5 um; the first hold (1 s, longer than the 100 ms metrics record) ends
    # +0.3 um above its target after a slow drift, the second -0.2 um below
    pre, n_hold = 1000, 20_000
    n = pre + 2 * n_hold
    k = np.arange(n)
    s1, s2 = pre, pre + n_hold
    ref = np.where(k < s1, 0.0, np.where(k < s2, 15.0, 5.0))
    drift1 = 0.3 * np.clip((k - s1) / (n_hold - 2000), 0.0, 1.0)  # reaches +0.3 um before the hold's last 100 ms
    drift2 = -0.2 * np.clip((k - s2) / (n_hold - 2000), 0.0, 1.0)
    defl = np.where(k < s2, 15.0 * unit_step((k - s1) * DT) + drift1, 5.0 + drift2)
    defl = np.where(k < s1, 0.0, defl)
    write_run(tmp_path / "hold.mcap", ref, defl, [(s1, {"type": "step", "target_um": 15.0}),
                                                  (s2, {"type": "step", "target_um": 5.0})])
    a, b = analyze_run(tmp_path / "hold.mcap").steps
    assert a["hold_s"] == pytest.approx(1.0) and a["window_ms"] == pytest.approx(100.0)
    assert a["final_error_um"] == pytest.approx(0.3, abs=1e-5)
    assert a["final_error_percent"] == pytest.approx(100 * 0.3 / 15.0, abs=1e-4)
    assert b["final_error_um"] == pytest.approx(-0.2, abs=1e-5)
    assert b["final_error_percent"] == pytest.approx(100 * -0.2 / abs(5.0 - 15.3), abs=1e-3)
    # the 100 ms metrics record ended mid-drift: its final value is not the hold's end
    assert abs(a["steady_state_error_um"] - 0.3) > 0.2


def test_a_sine_with_a_pure_delay_gives_the_analytic_max_and_rms_error(tmp_path):
    f_hz, amp, delay_s, cycles = 5.0, 6.0, 1e-3, 4
    n = int(round(cycles * FS / f_hz))
    t = np.arange(n) / FS
    ref = amp * np.sin(2 * np.pi * f_hz * t)
    y = amp * np.sin(2 * np.pi * f_hz * (t - delay_s))
    cmd = {"type": "sine", "amplitude_um": amp, "frequency_hz": f_hz, "offset_um": 0.0, "cycles": cycles}
    write_run(tmp_path / "delay.mcap", ref, y, [(0, cmd)])
    row = analyze_run(tmp_path / "delay.mcap").sines[0]
    # y - r = -2 A sin(w d / 2) cos(w t - w d / 2): peak 2 A sin(w d / 2), rms sqrt(2) A sin(w d / 2)
    s = math.sin(math.pi * f_hz * delay_s)
    assert row["tracking_peak_um"] == pytest.approx(2 * amp * s, rel=1e-4)
    assert row["tracking_rms_um"] == pytest.approx(math.sqrt(2) * amp * s, rel=1e-4)
    assert row["tracking_peak_percent"] == pytest.approx(100 * s, rel=1e-4)  # of the 2 A range
    assert row["tracking_rms_percent"] == pytest.approx(100 * s / math.sqrt(2), rel=1e-4)
