"""The readable table of a bench result: figure, value, target, baseline, ratio, pass/fail."""

from __future__ import annotations

from typing import Any

from piezo_hil.formatting import format_number, text_table
from piezo_hil.bench.common import TARGETS

__all__ = ["format_table", "table_rows"]


def _f(v: Any, spec: str) -> str:
    return format_number(v, spec, nonfinite="-")


def _verdict(ok: bool | None) -> str:
    return "-" if ok is None else ("pass" if ok else "FAIL")


def _ratio(a: Any, b: Any) -> float | None:
    try:
        return a / b if a is not None and b else None
    except TypeError:
        return None


def table_rows(r: dict[str, Any]) -> list[list[str]]:
    """The table's rows (figure, value, target, baseline, ratio, verdict), one a figure present in ``r``."""
    rows: list[list[str]] = []
    T = TARGETS
    st = r.get("stage_ns_per_sample")
    ds = r.get("shaper_design_s")
    if ds:
        rows.append(["robust shaper design s (memo cleared; CPU)", f"{_f(ds['robust'], '.3f')} ({_f(ds['robust_cpu'], '.3f')})",
                     f"< {T['robust_design_s']:g}", f"3hump_ei {_f(ds['3hump_ei'], '.3f')}, si {_f(ds['si'], '.3f')}",
                     _f(_ratio(ds["robust"], ds["3hump_ei"]), ".1f") + "x", _verdict(ds["robust"] < T["robust_design_s"])])
    if st:
        ov = r["stage_call_overhead_us"]
        c = f", C {_f(st['c_chain'], '.1f')}" if st.get("c_chain") is not None else ""
        rows.append(["chain ns/sample (one block)", _f(st["chain"], ".1f"), f"< {T['chain_ns']:g}",
                     f"Python {_f(st['python_chain'], '.0f')}{c}",
                     _f(_ratio(st["python_chain"], st["chain"]), ".0f") + "x",
                     _verdict(st["chain"] < T["chain_ns"])])
        rows.append(["chain ns/sample (20-sample blocks)", _f(st["chain_block20"], ".1f"), "-",
                     f"call {_f(ov['per_stage_call'], '.2f')} us x3/block", "-", "-"])
        if ov.get("loop_chain_fused_block") is not None:
            rows.append(["loop chain us/block (ref->...->tracker, fused)", _f(ov["loop_chain_fused_block"], ".2f"),
                         "-", f"stage by stage {_f(ov['loop_chain_separate_block'], '.2f')}",
                         _f(_ratio(ov["loop_chain_fused_block"], ov["loop_chain_separate_block"]), ".2f"), "-"])
        rows.append(["plant ns/sample (one block)", _f(st["plant"], ".1f"), f"< {T['plant_ns']:g}",
                     f"Python {_f(st['python_plant'], '.0f')}",
                     _f(_ratio(st["python_plant"], st["plant"]), ".0f") + "x",
                     _verdict(st["plant"] < T["plant_ns"])])
        rows.append(["plant ns/sample (20-sample blocks)", _f(st["plant_block20"], ".1f"), "-",
                     f"call {_f(ov['plant_block'], '.2f')} us/block", "-", "-"])
    lp = r.get("loop")
    if lp:
        la, ba = lp["lateness_us"], lp["bare_lateness_us"]
        rows.append([f"loop lost samples ({lp['seconds']:g} s window / since start)",
                     f"{lp['lost_samples']} / {lp['lost_samples_since_start']}", "0",
                     f"bare {lp['bare_lost_samples']}", "-", _verdict(lp["lost_samples_since_start"] == 0)])
        for q in ("p50", "p99", "p999", "max"):
            ok = None
            target = "-"
            if q == "p99" and la[q] is not None and ba[q] is not None:
                ok = la[q] <= ba[q] + T["loop_p99_margin_us"]
                target = f"<= bare + {T['loop_p99_margin_us']:g}"
            rows.append([f"loop lateness {q} us", _f(la[q], ".0f"), target, f"bare {_f(ba[q], '.0f')}",
                         _f(_ratio(la[q], ba[q]), ".2f"), _verdict(ok)])
    if r.get("arm_faults"):
        rows.append(["overrun faults right after arm (all parts)", str(len(r["arm_faults"])), "0", "-", "-",
                     _verdict(False)])
    if "throughput_samples_per_s" in r:
        v, b = r["throughput_samples_per_s"], r.get("throughput_bare_samples_per_s")
        rows.append(["throughput samples/s (telemetry+MCAP)", _f(v, ",.0f"), f">= {T['throughput_samples_per_s']:,.0f}",
                     f"bare loop {_f(b, ',.0f')}", _f(_ratio(v, b), ".2f"),
                     _verdict(v >= T["throughput_samples_per_s"])])
        vs = r.get("throughput_subscriber_samples_per_s")
        rows.append(["  same, 1 telemetry subscriber", _f(vs, ",.0f"), "-",
                     f"received {_f(r.get('throughput_subscriber_received_fraction'), '.0%')}",
                     _f(_ratio(vs, b), ".2f"), "-"])
        for size, vb in (r.get("throughput_block_samples_per_s") or {}).items():
            rows.append([f"  same, {size}-sample blocks", _f(vb, ",.0f"), "-", "-", _f(_ratio(vb, b), ".2f"), "-"])
        ex = r.get("throughput_experiment")
        if ex:
            rows.append([f"  same, experiment run ({ex['commands_per_s']:.0f} commands/s)",
                         _f(ex["samples_per_s"], ",.0f"), "-", "-", _f(_ratio(ex["samples_per_s"], b), ".2f"), "-"])
    cl = r.get("command_latency_ms")
    if cl:
        zr, ce = r["zenoh_roundtrip_ms"], r["command_effect_ms"]
        for q in ("p50", "p99"):
            rows.append([f"command reply {q} ms", _f(cl[q], ".2f"), f"< {T['command_p99_ms']:g}" if q == "p99" else "-",
                         f"zenoh query {_f(zr[q], '.2f')}", _f(_ratio(cl[q], zr[q]), ".1f"),
                         _verdict(cl[q] < T["command_p99_ms"]) if q == "p99" else "-"])
            rows.append([f"command effect (telemetry) {q} ms", _f(ce[q], ".2f"), "-", f"block {r['block_ms']:g} ms",
                         "-", "-"])
    if "bytes_per_sample" in r:
        v, raw = r["bytes_per_sample"], r["raw_float32_bytes_per_sample"]
        rows.append(["run file bytes/sample", _f(v, ".2f"), f"<= {raw}", f"raw float32 {raw}",
                     _f(_ratio(v, raw), ".2f"), _verdict(v <= raw)])
    an = r.get("analysis")
    if an:
        v = r["analysis_s_per_hour"]
        rows.append(["analysis s per hour of run" + (" (extrapolated)" if an["extrapolated"] else ""), _f(v, ".1f"),
                     f"< {T['analysis_s_per_hour']:g}", f"read only {_f(an['read_only_s_per_hour'], '.1f')}",
                     _f(_ratio(v, an["read_only_s_per_hour"]), ".1f"), _verdict(v < T["analysis_s_per_hour"])])
        rows.append([f"analysis peak RSS MB ({an['short']['seconds_of_samples']:.0f} s / "
                     f"{an['long']['seconds_of_samples']:.0f} s run, same segments)",
                     f"{an['short']['peak_rss_mb']:.0f} / {an['long']['peak_rss_mb']:.0f}",
                     f"growth <= {T['analysis_rss_growth']:.0%}", f"imports {an['import_only_peak_rss_mb']:.0f}",
                     f"{an['rss_growth']:+.1%}", _verdict(an["rss_growth"] <= T["analysis_rss_growth"])])
    if "startup_s" in r:
        su = r["startup"]
        rows.append(["startup s (serve -> liveliness token)", _f(r["startup_s"], ".2f"), f"< {T['startup_s']:g}",
                     f"python+zenoh token {_f(su['bare_zenoh_token_s'], '.2f')}; import numba "
                     f"{_f(su['import_numba_s'], '.2f')}", _f(_ratio(r["startup_s"], su["bare_zenoh_token_s"]), ".1f"),
                     _verdict(r["startup_s"] < T["startup_s"])])
    return rows


def format_table(result: dict[str, Any]) -> str:
    """The readable table: figure, value, target, baseline, ratio, pass/fail."""
    head = ["figure", "value", "target", "baseline (same run)", "ratio", "result"]
    return text_table(head, table_rows(result), right_align=False)
