"""The archive's index: one SQLite file (``index.sqlite`` in the archive folder).

Tables (one row per archived run, one per step or sine segment of its ``analyze`` figures)::

    runs   rig, name, label, start_time, start_time_ns, end_time_ns, duration_s, sample_rate_hz,
           sample_count, bytes, crc32, chunks, truncated, damage, path, archived_time,
           steps, sines, lost_samples, late_blocks, fault_count, analysis_error
    steps  rig, name, step, start_sample, start_time_s, shaper, hysteresis_compensation,
           target_um, start_um, step_um, overshoot_percent, settling_time_ms, rise_time_ms,
           peak_um, final_um, steady_state_error_um, residual_vibration_percent,
           final_error_um, final_error_percent, error
    sines  rig, name, sine, frequency_hz, amplitude_um, offset_um, shaper,
           hysteresis_compensation, hysteresis_percent, tracking_rms_um, gain_db, phase_deg, error

``start_time`` and ``archived_time`` are UTC text ``YYYY-MM-DD HH:MM:SS``, so SQLite's
``datetime('now', '-1 month')`` compares with them. The view ``run_steps`` (every run
column, and every step column, one row per step; a run without steps appears once with
NULL step columns) is what ``piezo-hil runs --where EXPR`` filters: ``EXPR`` is one SQL
expression over its columns, checked by :func:`check_where` and run on a read-only
connection (``mode=ro``) with an authorizer that allows reading these tables and calling
plain functions only.

Examples
--------
Every ZVD step on rig2 in the last month with an overshoot above 1 %::

    piezo-hil runs --dir ARCHIVE --where "rig = 'rig2' AND shaper = 'zvd' AND overshoot_percent > 1
                                          AND start_time >= datetime('now', '-1 month')"
"""

from __future__ import annotations

import datetime as _dt
import re
import sqlite3
from pathlib import Path
from typing import Any, Iterable, Mapping

from piezo_hil.errors import CommandError, RecordingError

__all__ = ["INDEX_NAME", "RUN_COLUMNS", "STEP_COLUMNS", "SINE_COLUMNS", "VIEW_COLUMNS", "ArchiveIndex",
           "check_where", "query", "memory_index", "utc_text"]

INDEX_NAME = "index.sqlite"
"""The index file's name in the archive folder."""

RUN_COLUMNS = {
    "rig": "TEXT NOT NULL", "name": "TEXT NOT NULL", "label": "TEXT", "start_time": "TEXT",
    "start_time_ns": "INTEGER", "end_time_ns": "INTEGER", "duration_s": "REAL", "sample_rate_hz": "REAL",
    "sample_count": "INTEGER", "bytes": "INTEGER", "crc32": "INTEGER", "chunks": "INTEGER", "truncated": "INTEGER",
    "damage": "TEXT", "path": "TEXT", "archived_time": "TEXT", "steps": "INTEGER", "sines": "INTEGER",
    "lost_samples": "INTEGER", "late_blocks": "INTEGER", "fault_count": "INTEGER", "analysis_error": "TEXT",
}
STEP_COLUMNS = {
    "step": "INTEGER", "start_sample": "INTEGER", "start_time_s": "REAL", "shaper": "TEXT",
    "hysteresis_compensation": "INTEGER", "target_um": "REAL", "start_um": "REAL", "step_um": "REAL",
    "overshoot_percent": "REAL", "settling_time_ms": "REAL", "rise_time_ms": "REAL", "peak_um": "REAL",
    "final_um": "REAL", "steady_state_error_um": "REAL", "residual_vibration_percent": "REAL",
    "final_error_um": "REAL", "final_error_percent": "REAL", "error": "TEXT",
}
SINE_COLUMNS = {
    "sine": "INTEGER", "frequency_hz": "REAL", "amplitude_um": "REAL", "offset_um": "REAL", "shaper": "TEXT",
    "hysteresis_compensation": "INTEGER", "hysteresis_percent": "REAL", "tracking_rms_um": "REAL",
    "gain_db": "REAL", "phase_deg": "REAL", "error": "TEXT",
}
VIEW_COLUMNS = tuple(RUN_COLUMNS) + tuple(c for c in STEP_COLUMNS)
"""The columns ``--where`` may name (the view ``run_steps``)."""

_TABLES = {"runs", "steps", "sines", "run_steps"}
_FUNCTIONS = {
    "abs", "coalesce", "ifnull", "iif", "nullif", "lower", "upper", "length", "substr", "substring", "instr",
    "replace", "trim", "ltrim", "rtrim", "round", "min", "max", "like", "glob", "typeof", "date", "time",
    "datetime", "julianday", "unixepoch", "strftime", "printf", "format", "count", "sum", "avg", "total",
}
_LITERAL = re.compile("'(?:[^']|'')*'|\"(?:[^\"]|\"\")*\"")  # a string literal or a quoted identifier
_MAX_WHERE = 2000


def utc_text(ns: int | None) -> str | None:
    """``YYYY-MM-DD HH:MM:SS`` (UTC) of a time in ns since the epoch (SQLite's datetime format)."""
    if ns is None:
        return None
    return _dt.datetime.fromtimestamp(ns / 1e9, _dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S")


def _schema(conn: sqlite3.Connection) -> None:
    cols = ", ".join(f"{k} {v}" for k, v in RUN_COLUMNS.items())
    conn.execute(f"CREATE TABLE IF NOT EXISTS runs ({cols}, PRIMARY KEY (rig, name))")
    for table, columns, idx in (("steps", STEP_COLUMNS, "step"), ("sines", SINE_COLUMNS, "sine")):
        cols = ", ".join(f"{k} {v}" for k, v in columns.items())
        conn.execute(f"CREATE TABLE IF NOT EXISTS {table} (rig TEXT NOT NULL, name TEXT NOT NULL, {cols}, "
                     f"PRIMARY KEY (rig, name, {idx}))")
    step_cols = ", ".join(f"s.{c}" for c in STEP_COLUMNS)
    conn.execute(f"CREATE VIEW IF NOT EXISTS run_steps AS SELECT r.*, {step_cols} FROM runs r "
                 "LEFT JOIN steps s ON s.rig = r.rig AND s.name = r.name")


def _row(columns: Mapping[str, str], values: Mapping[str, Any]) -> list[Any]:
    out = []
    for c in columns:
        v = values.get(c)
        if isinstance(v, bool):
            v = int(v)
        elif isinstance(v, float) and v != v:
            v = None
        elif isinstance(v, float) and v in (float("inf"), float("-inf")):
            v = None  # not settled: NULL, so "settling_time_ms > x" never matches it by accident
        out.append(v)
    return out


class ArchiveIndex:
    """The index of an archive folder (created on first use).

    Parameters
    ----------
    path : str or Path
        The SQLite file, or ``":memory:"``.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = path
        try:
            self._conn = sqlite3.connect(str(path), timeout=30.0)
            with self._conn:
                _schema(self._conn)
        except sqlite3.Error as err:
            raise RecordingError(f"archive index {path}: {err}") from None

    def close(self) -> None:
        """Close the connection."""
        self._conn.close()

    def get(self, rig: str, name: str) -> dict[str, Any] | None:
        """The ``runs`` row of one run, or None."""
        cur = self._conn.execute("SELECT * FROM runs WHERE rig = ? AND name = ?", (rig, name))
        row = cur.fetchone()
        return None if row is None else dict(zip([d[0] for d in cur.description], row))

    def put(self, run: Mapping[str, Any], steps: Iterable[Mapping[str, Any]] = (),
            sines: Iterable[Mapping[str, Any]] = ()) -> None:
        """Insert or replace one run with its step and sine rows (one transaction)."""
        steps, sines = list(steps), list(sines)
        run = {**run, "steps": len(steps), "sines": len(sines)}
        key = (run["rig"], run["name"])
        with self._conn:
            self._conn.execute(f"INSERT OR REPLACE INTO runs VALUES ({', '.join('?' * len(RUN_COLUMNS))})",
                               _row(RUN_COLUMNS, run))
            for table, columns, rows, idx in (("steps", STEP_COLUMNS, steps, "step"),
                                              ("sines", SINE_COLUMNS, sines, "sine")):
                self._conn.execute(f"DELETE FROM {table} WHERE rig = ? AND name = ?", key)
                marks = ", ".join("?" * (len(columns) + 2))
                for i, r in enumerate(rows):
                    self._conn.execute(f"INSERT INTO {table} VALUES ({marks})",
                                       [*key, *_row(columns, {idx: i, **r})])


def memory_index(runs: Iterable[Mapping[str, Any]]) -> ArchiveIndex:
    """An in-memory index of ``runs`` rows (live listings: run columns only, no figures)."""
    index = ArchiveIndex(":memory:")
    for r in runs:
        index.put(r)
    return index


def check_where(expr: str) -> str:
    """``expr`` if it can only be one SQL expression (no statement stacking, no comments).

    String literals are set aside first; what remains must hold no ``;``, ``--`` or ``/*``
    and parentheses that never close more than they opened. What the expression may read
    or call is enforced when it runs (:func:`query`'s authorizer).

    Raises
    ------
    CommandError
        Naming what was refused.
    """
    if not isinstance(expr, str) or not expr.strip():
        raise CommandError("--where: an empty expression")
    if len(expr) > _MAX_WHERE:
        raise CommandError(f"--where: {len(expr)} characters, at most {_MAX_WHERE}")
    if "\x00" in expr:
        raise CommandError("--where: a NUL character")
    bare = _LITERAL.sub(" 0 ", expr)
    if "'" in bare or '"' in bare:
        raise CommandError("--where: an unterminated quote")
    for bad, what in ((";", "a ';' (one expression, no statement after it)"), ("--", "a comment"),
                      ("/*", "a comment")):
        if bad in bare:
            raise CommandError(f"--where: {what} is not allowed: {expr[:120]!r}")
    depth = 0
    for c in bare:
        depth += (c == "(") - (c == ")")
        if depth < 0:
            raise CommandError(f"--where: a ')' closes more than the expression opened: {expr[:120]!r}")
    if depth:
        raise CommandError(f"--where: {depth} unclosed '(': {expr[:120]!r}")
    return expr


def _authorizer(action: int, arg1, arg2, db, source) -> int:
    if action == sqlite3.SQLITE_SELECT:
        return sqlite3.SQLITE_OK
    if action == sqlite3.SQLITE_READ and arg1 in _TABLES:
        return sqlite3.SQLITE_OK
    if action == sqlite3.SQLITE_FUNCTION and str(arg2).lower() in _FUNCTIONS:
        return sqlite3.SQLITE_OK
    return sqlite3.SQLITE_DENY


def query(index_path: str | Path | ArchiveIndex, where: str | None = None,
          limit: int = 100_000) -> list[dict[str, Any]]:
    """Rows of ``run_steps`` matching ``where`` (all without), oldest first.

    Parameters
    ----------
    index_path : str, Path or ArchiveIndex
        An index file (opened read-only: ``mode=ro``) or an open (in-memory) index.
    where : str, optional
        One SQL expression over :data:`VIEW_COLUMNS`.

    Raises
    ------
    CommandError
        A refused or invalid expression (the message says why).
    RecordingError
        The index cannot be opened.
    """
    if where is not None:
        check_where(where)
    if isinstance(index_path, ArchiveIndex):
        conn, own = index_path._conn, False
    else:
        p = Path(index_path)
        if not p.is_file():
            raise RecordingError(f"archive index {p}: no such file (run piezo-hil archive --dir {p.parent} first)")
        try:
            conn = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0)
        except sqlite3.Error as err:
            raise RecordingError(f"archive index {p}: {err}") from None
        own = True
    sql = "SELECT * FROM run_steps" + (f" WHERE ({where})" if where else "") + \
        " ORDER BY start_time_ns, rig, name, step LIMIT ?"
    try:
        conn.set_authorizer(_authorizer)
        try:
            cur = conn.execute(sql, (int(limit),))
            cols = [d[0] for d in cur.description]
            return [dict(zip(cols, row)) for row in cur.fetchall()]
        finally:
            conn.set_authorizer(None)
    except sqlite3.DatabaseError as err:
        raise CommandError(f"--where {where!r}: {err} (columns: {', '.join(VIEW_COLUMNS)})") from None
    finally:
        if own:
            conn.close()
