"""The console part's rows of the ``piezo-hil bench`` table: each figure against its target."""

from __future__ import annotations

from piezo_hil.bench import PARTS, TARGETS, table_rows


def _result(cpu: float, p99: float, fps: float, p99_with: float, p99_without: tuple[float, float]) -> dict:
    def phase(p99_us):
        return {"lateness_us": {"p50": 30.0, "p99": p99_us, "max": 900.0}, "late_blocks": 0, "lost_samples": 0}
    return {"console": {"seconds": 10.0, "with": {**phase(p99_with), "cpu_percent": cpu, "browser_cpu_percent": 40.0,
                                                 "latency_ms": {"p50": 10.0, "p99": p99}, "latency_samples": 300,
                                                 "frames_per_s": fps},
                        "without": [phase(p99_without[0]), phase(p99_without[1])]}}


def _verdicts(r: dict) -> dict[str, str]:
    return {row[0]: row[-1] for row in table_rows(r)}


def test_console_is_a_part_with_its_targets():
    assert "console" in PARTS
    assert TARGETS["console_cpu_percent"] == 15.0 and TARGETS["console_latency_p99_ms"] == 150.0


def test_each_console_figure_passes_below_its_target_and_fails_beyond():
    good = _verdicts(_result(9.0, 120.0, 29.0, 700.0, (650.0, 600.0)))
    bad = _verdicts(_result(16.0, 151.0, 19.0, 2000.0, (650.0, 600.0)))
    for name in ("console CPU % of one core (1 browser, 20 kHz)", "console sample-to-screen p99 ms",
                 "console frames drawn per s", "loop lateness p99 us with the console"):
        assert (good[name], bad[name]) == ("pass", "FAIL"), name
    # the noise of the two runs without the console widens the band
    assert _verdicts(_result(9.0, 120.0, 29.0, 2000.0, (650.0, 1900.0)))["loop lateness p99 us with the console"] \
        == "pass"
