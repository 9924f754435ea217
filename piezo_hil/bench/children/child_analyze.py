"""Time and peak memory of one analysis pass, in a process of its own (``bench_analysis``).

Usage: ``child_analyze.py MODE RUN.mcap`` with MODE ``analyze`` (``analyze_run``),
``read`` (only read and decode the sample blocks) or ``import`` (only the imports).
Prints one JSON line: ``s``, ``samples``, ``import_s``, ``vm_hwm_kb`` (and ``steps``,
``sines`` for ``analyze``).
"""

import json
import sys
import time


def main(mode: str, path: str) -> dict:
    t = time.perf_counter()
    if mode == "analyze":
        from piezo_hil.analysis.session import analyze_run

        imp = time.perf_counter() - t
        r = analyze_run(path)
        out = {"s": r.analysis_s, "samples": r.run.get("sample_count"), "steps": len(r.steps), "sines": len(r.sines)}
    elif mode == "read":
        from piezo_hil.edges.runfile import RunFile

        imp = time.perf_counter() - t
        t = time.perf_counter()
        n = 0
        for b in RunFile(path).iter_blocks():
            n += b["flags"].shape[0]
        out = {"s": time.perf_counter() - t, "samples": n}
    else:
        import piezo_hil.analysis.session  # noqa: F401
        import piezo_hil.edges.runfile  # noqa: F401

        imp = time.perf_counter() - t
        out = {"s": 0.0, "samples": 0}
    out["import_s"] = imp
    with open("/proc/self/status") as f:  # the peak of this process's own memory (after exec)
        out["vm_hwm_kb"] = next((int(line.split()[1]) for line in f if line.startswith("VmHWM:")), None)
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2])))
