"""Tests of the bench machinery (never of timings): baselines compute the same numbers, the
percentiles follow the loop's convention, and the CLI prints every documented JSON key."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from piezo_hil import bench as B
from piezo_hil.numerics.hysteresis import PIModel
from piezo_hil.edges.recording import RunWriter
from piezo_hil.numerics.shaping import shaper
from piezo_hil.stages import LimiterStage, PIStage, ShaperStage

FS = 20_000.0


def _numba_chain(x, v_min, v_max, slew):
    model = PIModel(np.array([0.0, 2.0, 5.0, 9.0]), np.array([0.3, 0.1, 0.05, 0.02]))
    sh = ShaperStage(shaper("zvdd", 3092.0, 0.029), FS, history=256)
    pi = PIStage.inverse_of(model)
    li = LimiterStage(v_min, v_max, slew, FS)
    a, b, v = np.empty_like(x), np.empty_like(x), np.empty_like(x)
    sh.process(x, a)
    pi.process(a, b)
    li.process(b, v, np.zeros(x.shape[0], np.uint8))
    return sh, model.inverse(), v


@pytest.mark.parametrize("v_range, slew", [((-45.0, 45.0), 4e5), ((-20.0, 25.0), 2e4)])
def test_python_chain_equals_numba_chain(v_range, slew):
    # a signal with steps and a fast sine, so the second case clamps and slew-limits too
    t = np.arange(3000) / FS
    x = 12.0 * np.sign(np.sin(2 * np.pi * 15 * t)) + 3.0 * np.sin(2 * np.pi * 700 * t)
    sh, inv, v = _numba_chain(x, *v_range, slew)
    py = B.python_chain(x, sh.delays, sh.weights, sh.history, inv.thresholds, inv.weights,
                        np.zeros(inv.n_operators), *v_range, slew / FS)
    assert py.shape == v.shape
    assert np.max(np.abs(py - v)) < 1e-9, "Python baseline differs from the numba chain"
    if v_range == (-20.0, 25.0):
        assert py.max() == pytest.approx(25.0) and py.min() == pytest.approx(-20.0), "limits not exercised"
        assert np.max(np.abs(np.diff(py))) <= slew / FS + 1e-9


def test_python_chain_against_independent_formulas():
    # one tap of delay 0 and weight 1, one operator of threshold 0 (identity), no limits active:
    # the chain is h0 * x; with threshold r the operator is the play of width r
    x = np.array([0.0, 1.0, 3.0, 2.0, 2.5, -1.0])
    y = B.python_chain(x, [0], [1.0], 8, [0.0], [2.0], [0.0], -100.0, 100.0, 1e9)
    assert np.allclose(y, 2.0 * x)
    y = B.python_chain(x, [0], [1.0], 8, [1.0], [1.0], [0.0], -100.0, 100.0, 1e9)
    assert np.allclose(y, [0.0, 0.0, 2.0, 2.0, 2.0, 0.0])  # play operator, backlash 1
    y = B.python_chain(x, [2], [1.0], 8, [0.0], [1.0], [0.0], -100.0, 100.0, 1e9)
    assert np.allclose(y, [0.0, 0.0, 0.0, 1.0, 3.0, 2.0])  # pure 2-sample delay


def test_c_chain_equals_numba_chain(tmp_path):
    fn = B._c_chain(tmp_path)
    if fn is None:
        pytest.skip("no C compiler")
    t = np.arange(2000) / FS
    x = 10.0 * np.sin(2 * np.pi * 40 * t) + 4.0 * np.sign(np.sin(2 * np.pi * 300 * t))
    sh, inv, v = _numba_chain(x, -20.0, 30.0, 2e4)
    out = np.empty_like(x)
    fn(x, np.ascontiguousarray(sh.delays, np.int64), np.ascontiguousarray(sh.weights), np.zeros(sh.history),
       np.zeros(1, np.int64), np.ascontiguousarray(inv.thresholds, float), np.ascontiguousarray(inv.weights, float),
       np.zeros(inv.n_operators), -20.0, 30.0, 2e4 / FS, np.zeros(1), out)
    assert np.max(np.abs(out - v)) < 1e-9


def test_binned_lateness_follows_the_loop_convention():
    rng = np.random.default_rng(2)
    late = rng.exponential(40e-6, 5000)
    got = B.binned_lateness_us(late, 1e-3)
    s = np.sort(late)
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
        v = s[math.ceil(q * s.size) - 1]  # the order statistic, then its bin's upper edge
        assert got[name] == (math.floor(v * 1e5) + 1) * 10.0, name
    assert got["max"] == (math.floor(s[-1] * 1e5) + 1) * 10.0
    late[7] = 2.5e-3  # a late block: exact maximum
    assert B.binned_lateness_us(late, 1e-3)["max"] == pytest.approx(2500.0)
    assert B.binned_lateness_us([], 1e-3) == {"p50": None, "p99": None, "p999": None, "max": None}


def test_bare_loop_accounts_every_block():
    res = B.bare_loop(0.05, FS, 20, 50.0, 20.0)
    assert res["blocks"] == 50 and res["lateness_s"].shape == (50,)
    assert np.all(res["lateness_s"] >= 0.0)
    assert res["lost_samples"] >= 0


def test_bench_stages_small(tmp_path):
    r = B.bench_stages(tmp_path, n_block=4000, n_python=500, n_small=400, repeats=1)
    st = r["stage_ns_per_sample"]
    for key in ("chain", "plant", "python_chain", "python_plant", "chain_block20", "plant_block20"):
        assert st[key] > 0, key
    chk = r["stage_check"]
    assert chk["python_chain_max_abs_diff_v"] < 1e-9
    assert chk["python_plant_max_abs_diff_um"] < 1e-6
    assert chk["c_chain_max_abs_diff_v"] is None or chk["c_chain_max_abs_diff_v"] < 1e-9
    assert "zvdd" in r["stage_chain"] and "limiter" in r["stage_chain"]
    # the full chain (every stage, the cubic P's table path) and its C twin, computing the same voltages
    assert st["full_chain"] > 0 and st["full_chain_tracker"] > 0
    assert st["c_full_chain"] is None or st["c_full_chain"] > 0
    assert chk["c_full_chain_max_abs_diff_v"] is None or chk["c_full_chain_max_abs_diff_v"] < 1e-9
    assert "lag_model -> creep_inverse -> asymmetric_pi_inverse -> lag_inverse" in r["stage_full_chain"]



def test_bench_shapers_times_every_design(tmp_path):
    ds = B.bench_shapers(tmp_path, repeats=1)["shaper_design_s"]
    assert set(ds) == {"robust", "robust_cpu", "si", "si_cpu", "3hump_ei", "3hump_ei_cpu"}
    assert all(v > 0 for v in ds.values()), ds


def test_child_measure_reads_a_run(tmp_path):
    path = tmp_path / "run.mcap"
    x = np.linspace(-1.0, 1.0, 20)
    with RunWriter(path, rig="t", label="t", sample_rate_hz=FS, config={}, models={}, background=False) as w:
        for k in range(0, 5000, 20):
            w.write_samples(k, x, x, x, x, np.zeros(20, np.uint8))
    res = B._child_measure("read", str(path))
    assert res["samples"] == 5000
    assert res["peak_rss_mb"] > 1.0


def _full_result():
    pct = {"p50": 10.0, "p99": 90.0, "p999": 400.0, "max": 900.0}
    run = {"seconds_of_samples": 180.0, "peak_rss_mb": 100.0, "analysis_s": 1.0}
    return {
        "stage_ns_per_sample": {"chain": 20.0, "plant": 30.0, "python_chain": 1800.0, "python_plant": 9000.0,
                                "c_chain": None, "chain_block20": 90.0, "plant_block20": 120.0},
        "stage_call_overhead_us": {"chain_block": 1.5, "per_stage_call": 0.5, "plant_block": 1.0},
        "loop": {"seconds": 1.0, "lost_samples": 0, "lost_samples_since_start": 0, "bare_lost_samples": 0, "lateness_us": pct,
                 "bare_lateness_us": dict(pct)},
        "throughput_samples_per_s": 9e5, "throughput_bare_samples_per_s": 1.2e6,
        "command_latency_ms": {"p50": 1.0, "p99": 2.0}, "command_effect_ms": {"p50": 0.8, "p99": 1.5},
        "zenoh_roundtrip_ms": {"p50": 0.3, "p99": 0.6}, "block_ms": 1.0,
        "bytes_per_sample": 2.0, "raw_float32_bytes_per_sample": 17,
        "analysis_s_per_hour": 20.0,
        "analysis": {"extrapolated": True, "read_only_s_per_hour": 3.0, "short": run,
                     "long": {**run, "seconds_of_samples": 540.0}, "import_only_peak_rss_mb": 90.0,
                     "rss_growth": 0.0},
        "startup_s": 1.5, "startup": {"bare_zenoh_token_s": 0.5, "import_numba_s": 0.4},
        "shaper_design_s": {"robust": 0.4, "robust_cpu": 0.35, "si": 0.2, "si_cpu": 0.2, "3hump_ei": 0.05,
                            "3hump_ei_cpu": 0.05},
    }


def test_table_has_a_row_per_figure_and_verdicts():
    r = _full_result()
    table = B.format_table(r)
    for text in ("chain ns/sample", "plant ns/sample", "loop lateness p99", "throughput", "command reply p99",
                 "bytes/sample", "analysis s per hour", "peak RSS", "startup", "robust shaper design s"):
        assert text in table, text
    verdicts = [row[-1] for row in B._rows(r)]
    assert verdicts.count("FAIL") == 1  # the throughput below 1,000,000
    r["loop"]["lateness_us"]["p99"] = 300.0  # more than bare + 100 us
    assert [row[-1] for row in B._rows(r)].count("FAIL") == 2


def _cli(*args, timeout=240):
    p = subprocess.run([sys.executable, "-m", "piezo_hil.cli", "bench", *args, "--json"], capture_output=True,
                       text=True, timeout=timeout)
    assert p.returncode in (0, 1), p.stderr
    return json.loads(p.stdout)


def test_cli_loop_json_keys_with_a_tiny_run():
    r = _cli("--only", "loop", "--seconds", "0.6")
    assert "errors" not in r, r.get("errors")
    lp = r["loop"]
    assert isinstance(lp["lost_samples"], int)
    for key in ("lateness_us", "bare_lateness_us"):
        assert set(lp[key]) >= {"p50", "p99", "p999", "max"}
        assert all(v is not None and v >= 0 for v in lp[key].values())
    assert lp["telemetry_gaps"] == 0 and lp["telemetry_blocks"] > 0


def test_cli_recording_json_keys_from_a_generated_run():
    r = _cli("--only", "recording", "--hours", "0.001")  # 3.6 s of samples
    assert "errors" not in r, r.get("errors")
    assert r["raw_float32_bytes_per_sample"] == 17
    assert r["recording"]["samples"] >= 3.6 * FS
    assert 0 < r["bytes_per_sample"] == pytest.approx(r["recording"]["file_bytes"] / r["recording"]["samples"])


def test_rejects_bad_arguments():
    p = subprocess.run([sys.executable, "-m", "piezo_hil.cli", "bench", "--only", "nope"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "invalid choice" in p.stderr
    p = subprocess.run([sys.executable, "-m", "piezo_hil.cli", "bench", "--only", "loop", "--seconds", "0"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--seconds" in p.stderr
