"""The archive's SQLite index: rows, the run_steps view, and the --where guard (injection attempts)."""

from __future__ import annotations

import sqlite3

import pytest

from piezo_hil.apps.archive.index import INDEX_NAME, VIEW_COLUMNS, ArchiveIndex, check_where, query, utc_text
from piezo_hil.errors import CommandError, RecordingError

DAY_NS = 86_400 * 10**9


@pytest.fixture
def index_path(tmp_path):
    path = tmp_path / INDEX_NAME
    index = ArchiveIndex(path)
    now = 1_797_000_000 * 10**9
    for i, (rig, shaper, over) in enumerate([("rig1", "zvd", 0.5), ("rig2", "zvd", 2.5), ("rig2", "zv", 3.0),
                                             ("rig2", "zvd", 0.2)]):
        start = now - (40 if i == 3 else i) * DAY_NS  # the last one is older than a month
        index.put({"rig": rig, "name": f"r{i}.mcap", "label": f"l{i}", "start_time": utc_text(start),
                   "start_time_ns": start, "bytes": 1000 + i, "crc32": i, "truncated": False},
                  steps=[{"step": 0, "shaper": shaper, "overshoot_percent": over, "settling_time_ms": float("inf")},
                         {"step": 1, "shaper": shaper, "overshoot_percent": over / 10}])
    index.put({"rig": "rig3", "name": "empty.mcap", "start_time_ns": now, "bytes": 5})
    index.close()
    return path


def names(rows):
    return sorted({(r["rig"], r["name"]) for r in rows})


def test_the_view_has_one_row_per_step_and_runs_without_steps(index_path):
    rows = query(index_path)
    assert len(rows) == 4 * 2 + 1
    assert set(rows[0]) == set(VIEW_COLUMNS)
    empty = [r for r in rows if r["name"] == "empty.mcap"]
    assert len(empty) == 1 and empty[0]["step"] is None
    assert all(r["settling_time_ms"] is None for r in rows if r["step"] == 0)  # not settled: NULL, not inf


def test_every_zvd_step_on_rig2_last_month_with_overshoot_above_1_percent(index_path):
    # relative to the newest run rather than now, so the test does not depend on the date it runs
    rows = query(index_path, "rig = 'rig2' AND shaper = 'zvd' AND overshoot_percent > 1 AND "
                             "start_time >= datetime((SELECT max(start_time) FROM runs), '-1 month')")
    assert [(r["name"], r["step"], r["overshoot_percent"]) for r in rows] == [("r1.mcap", 0, 2.5)]


def test_string_literals_may_hold_what_the_guard_refuses_outside_them(index_path):
    assert query(index_path, "label = 'a;b -- /* c' OR label = 'it''s'") == []
    assert names(query(index_path, "label IN ('l0', 'l2')")) == [("rig1", "r0.mcap"), ("rig2", "r2.mcap")]


@pytest.mark.parametrize("expr, why", [
    ("1; DROP TABLE runs", "';'"),
    ("1 -- comment", "comment"),
    ("1 /* x */", "comment"),
    ("1) UNION SELECT * FROM runs WHERE (1", "closes more"),
    ("(1", "unclosed"),
    ("label = 'unterminated", "unterminated"),
    ("", "empty"),
    ("x" * 3000, "at most"),
])
def test_the_guard_refuses_more_than_one_expression(expr, why):
    with pytest.raises(CommandError, match=why):
        check_where(expr)


@pytest.mark.parametrize("expr", [
    "name IN (SELECT name FROM sqlite_master)",
    "name IN (SELECT sql FROM sqlite_schema)",
    "load_extension('/tmp/x.so') = 1",
    "writefile('/tmp/x', 'y') = 1",
    "(WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM c) SELECT count(*) FROM c) > 0",
    "no_such_column = 1",
])
def test_what_an_expression_may_read_or_call_is_enforced(index_path, expr):
    with pytest.raises(CommandError):
        query(index_path, expr)


def test_the_index_is_opened_read_only(index_path):
    before = query(index_path)
    # an expression cannot write (no statement), and the connection could not either
    conn = sqlite3.connect(f"{index_path.resolve().as_uri()}?mode=ro", uri=True)
    with pytest.raises(sqlite3.OperationalError, match="readonly"):
        conn.execute("DELETE FROM runs")
    conn.close()
    with pytest.raises(CommandError):
        query(index_path, "(DELETE FROM runs) IS NULL")
    assert query(index_path) == before


def test_a_run_put_again_replaces_its_steps(index_path):
    index = ArchiveIndex(index_path)
    index.put({"rig": "rig1", "name": "r0.mcap", "bytes": 7}, steps=[{"step": 5, "shaper": "zvdd"}])
    assert index.get("rig1", "r0.mcap")["bytes"] == 7 and index.get("rig1", "r0.mcap")["steps"] == 1
    index.close()
    rows = query(index_path, "rig = 'rig1'")
    assert [(r["step"], r["shaper"]) for r in rows] == [(5, "zvdd")]


def test_a_missing_index_is_named(tmp_path):
    with pytest.raises(RecordingError, match="no such file"):
        query(tmp_path / INDEX_NAME)
