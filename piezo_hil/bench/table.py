"""The readable table of a bench result: figure, value, target, baseline, ratio, pass/fail."""

from __future__ import annotations

import os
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
        if st.get("full_chain") is not None:
            cf = st.get("c_full_chain")
            rows.append(["full chain ns/sample (one block)", _f(st["full_chain"], ".1f"), f"<= {T['full_chain_ns']:g}",
                         f"C {_f(cf, '.1f')}", _f(_ratio(st["full_chain"], cf), ".2f") + "x",
                         _verdict(st["full_chain"] <= T["full_chain_ns"])])
            rows.append(["  tracker ns/sample (lag, PI, P, creep)", _f(st["full_chain_tracker"], ".1f"), "-", "-", "-",
                         "-"])
        rows.append(["chain ns/sample (20-sample blocks)", _f(st["chain_block20"], ".1f"), "-",
                     f"call {_f(ov['per_stage_call'], '.2f')} us x3/block", "-", "-"])
        if ov.get("loop_chain_fused_block") is not None:
            rows.append(["loop chain us/block (ref->...->tracker, fused)", _f(ov["loop_chain_fused_block"], ".2f"),
                         "-", f"stage by stage {_f(ov['loop_chain_separate_block'], '.2f')}",
                         _f(_ratio(ov["loop_chain_fused_block"], ov["loop_chain_separate_block"]), ".2f"), "-"])
        if ov.get("loop_full_chain_fused_block") is not None:
            rows.append(["loop full chain us/block (fused)", _f(ov["loop_full_chain_fused_block"], ".2f"), "-",
                         f"paper's {_f(ov.get('loop_chain_fused_block'), '.2f')}",
                         _f(_ratio(ov["loop_full_chain_fused_block"], ov.get("loop_chain_fused_block")), ".2f"), "-"])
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
    rows += _lab_rows(r.get("lab"))
    rows += _console_rows(r.get("console"))
    rows += _console_rows(r.get("console_rt"), "daemon SCHED_FIFO")
    return rows


def _lab_rows(lab: dict[str, Any] | None) -> list[list[str]]:
    """Rows of the ``lab`` part: through the router, the baseline peer-to-peer in the same run."""
    if not lab:
        return []
    T = TARGETS
    rows = []
    cm, pm = lab["command_ms"], lab["p2p_command_ms"]
    for q in ("p50", "p99"):
        ok = cm[q] < T["lab_command_p99_ms"] if q == "p99" and cm[q] is not None else None
        rows.append([f"lab: command round trip {q} ms (router)", _f(cm[q], ".2f"),
                     f"< {T['lab_command_p99_ms']:g}" if q == "p99" else "-", f"peer-to-peer {_f(pm[q], '.2f')}",
                     _f(_ratio(cm[q], pm[q]), ".2f"), _verdict(ok)])
    for w in lab["telemetry"]:
        four = w["rigs"] == 4
        rows.append([f"lab: telemetry received, {w['rigs']} rigs at 20 kHz (router)", _f(w["completeness"], ".3%"),
                     f">= {T['lab_completeness']:.0%}", f"peer-to-peer {_f(w['p2p_completeness'], '.3%')}",
                     "-", _verdict(w["completeness"] >= T["lab_completeness"] if four else None)])
        rows.append([f"  same window: samples lost / late blocks by the {w['rigs']} daemons",
                     f"{w['lost_samples']} / {w['late_blocks']}", "0 lost", "-", "-",
                     _verdict(w["lost_samples"] == 0 if four else None)])
        rows.append([f"  router CPU % of one core ({w['rigs']} rigs)", _f(w["router_cpu_percent"], ".1f"), "-", "-",
                     "-", "-"])
    rows.append(["lab: largest rig count received completely, 0 lost", str(lab["largest_complete_rigs"]), "4",
                 f"load average {_f(lab.get('load_average'), '.1f')} at start", "-",
                 _verdict(lab["largest_complete_rigs"] >= 4)])
    lost = lab["restart_lost_samples"]
    rows.append([f"lab: router restarts x{lab['restarts']}, samples lost by {lab['restart_rigs']} rigs "
                 f"({lab['restart_window_s']:g} s each)", str(lost), str(T["lab_restart_lost_samples"]),
                 f"no restart, same times {lab['restart_baseline_lost_samples']}", "-",
                 _verdict(lost == T["lab_restart_lost_samples"])])
    rows.append(["lab: router restart, launch -> telemetry of every rig s (worst)", _f(lab["reconnect_s"], ".2f"),
                 "-", f"router start-up {_f(lab['router_startup_s'], '.2f')}",
                 _f(_ratio(lab["reconnect_s"], lab["router_startup_s"]), ".2f"), "-"])
    return rows


def _console_rows(co: dict[str, Any] | None, tag: str = "") -> list[list[str]]:
    """Rows of the console part: CPU, latency, frames, and the loop's lateness with and without it
    (``tag`` names the daemon's scheduling in every row's figure)."""
    if not co:
        return []
    T, w, wo = TARGETS, co["with"], co["without"]
    lat = w["latency_ms"]
    rows = [["console CPU % of one core (1 browser, 20 kHz)", _f(w["cpu_percent"], ".1f"),
             f"< {T['console_cpu_percent']:g}", f"browser {_f(w.get('browser_cpu_percent'), '.0f')} %", "-",
             _verdict(w["cpu_percent"] < T["console_cpu_percent"])],
            ["console sample-to-screen p50 ms", _f(lat["p50"], ".1f"), "-", f"{w['latency_samples']} frames", "-", "-"],
            ["console sample-to-screen p99 ms", _f(lat["p99"], ".1f"), f"< {T['console_latency_p99_ms']:g}", "-", "-",
             _verdict(lat["p99"] is not None and lat["p99"] < T["console_latency_p99_ms"])],
            ["console frames drawn per s", _f(w["frames_per_s"], ".1f"), f">= {T['console_frames_per_s']:g}", "-", "-",
             _verdict(w["frames_per_s"] >= T["console_frames_per_s"])]]
    for q in ("p50", "p99", "max"):
        base = [x["lateness_us"][q] for x in wo]
        ok, target = None, "-"
        if q == "p99" and None not in base and w["lateness_us"][q] is not None:
            noise = abs(base[0] - base[1]) + T["loop_p99_margin_us"]
            ok = w["lateness_us"][q] <= max(base) + noise
            target = f"<= without + {noise:.0f} (noise)"
        rows.append([f"loop lateness {q} us with the console", _f(w["lateness_us"][q], ".0f"), target,
                     f"without {_f(base[0], '.0f')} / {_f(base[1], '.0f')}",
                     _f(_ratio(w["lateness_us"][q], max(b for b in base if b is not None) if any(base) else None), ".2f"),
                     _verdict(ok)])
    rows.append(["loop late blocks / lost samples with the console", f"{w['late_blocks']} / {w['lost_samples']}", "-",
                 "without " + ", ".join(f"{x['late_blocks']} / {x['lost_samples']}" for x in wo), "-", "-"])
    if "load_average" in w:
        rows.append(["machine load average (1 min) at the end of each run", _f(w["load_average"], ".1f"), "-",
                     "without " + " / ".join(_f(x.get("load_average"), ".1f") for x in wo),
                     f"{os.cpu_count()} CPUs", "-"])
    return [[f"{r[0]} [{tag}]"] + r[1:] for r in rows] if tag else rows


def format_table(result: dict[str, Any]) -> str:
    """The readable table: figure, value, target, baseline, ratio, pass/fail."""
    head = ["figure", "value", "target", "baseline (same run)", "ratio", "result"]
    return text_table(head, table_rows(result), right_align=False)
