"""Output helpers shared by the service and the tools: numbers, text tables, strict JSON.

Pure functions without I/O; numpy is the only dependency.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from piezo_hil.errors import RecordingError

__all__ = ["format_number", "text_table", "json_ready", "json_dumps"]


def format_number(v: Any, spec: str = ".2f", *, nonfinite: str | None = None) -> str:
    """One table cell: ``v`` formatted with ``spec``.

    Parameters
    ----------
    v : Any
        A number, a bool (``on``/``off``), None (``-``) or anything else (``str(v)``).
    spec : str
        Format spec of a number.
    nonfinite : str, optional
        Text of a nan or infinite float; default ``inf``, ``-inf``, ``nan``.

    Returns
    -------
    str
    """
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v) if nonfinite is None else nonfinite
    if isinstance(v, (int, float)):
        return format(v, spec)
    return str(v)


def text_table(header: Sequence[str], rows: Sequence[Sequence[str]], *, right_align: bool = True) -> str:
    """A plain-text table: the header, a rule of dashes, one line a row; columns two spaces apart.

    Parameters
    ----------
    header : sequence of str
        Column titles.
    rows : sequence of sequence of str
        Cells, already formatted, as many a row as ``header``.
    right_align : bool
        Right-align every column but the first (numbers); otherwise all are left-aligned.

    Returns
    -------
    str
        The lines joined by newlines, trailing blanks stripped (the rule excepted).
    """
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]

    def line(cells: Sequence[str], body: bool) -> str:
        return "  ".join(c.rjust(w) if (body and right_align and i) else c.ljust(w)
                         for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    return "\n".join([line(header, False), "  ".join("-" * w for w in widths), *(line(r, True) for r in rows)])


def json_ready(obj: Any, *, drop_private: bool = False) -> Any:
    """Copy of ``obj`` for strict JSON: nan/inf as None, numpy values as Python ones.

    Parameters
    ----------
    obj : Any
        Nested mappings, lists, tuples, numpy arrays and scalars.
    drop_private : bool
        Leave out mapping keys that start with ``_``.

    Returns
    -------
    Any
        Mappings become dicts, sequences and arrays lists.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, np.generic):
        return json_ready(obj.item())
    if isinstance(obj, Mapping):
        return {k: json_ready(v, drop_private=drop_private) for k, v in obj.items()
                if not (drop_private and str(k).startswith("_"))}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v, drop_private=drop_private) for v in obj]
    return obj


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (Path, os.PathLike)):
        return os.fspath(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=repr)
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (_dt.datetime, _dt.date)):
        return obj.isoformat()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if hasattr(obj, "model_dump"):  # pydantic models
        return obj.model_dump(mode="json")
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serializable")


def json_dumps(obj: Any, what: str) -> str:
    """Strict, compact JSON text of ``obj`` (numpy values, paths, dataclasses, pydantic models allowed):
    the daemon's replies and status publications, and every JSON record of a run file.

    Non-finite floats become ``null``, since strict JSON readers (Foxglove,
    browsers) reject ``NaN``.

    Raises
    ------
    RecordingError
        If ``obj`` is not serialisable; the message names ``what``.
    """
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default)
    except ValueError:
        pass  # nan/inf somewhere (or a cycle, reported below)
    except TypeError as exc:
        raise RecordingError(f"{what} is not JSON-serialisable: {exc}") from None
    try:
        return json.dumps(json_ready(obj), separators=(",", ":"), allow_nan=False, default=_json_default)
    except (ValueError, TypeError, RecursionError) as exc:
        raise RecordingError(f"{what} is not JSON-serialisable: {exc}") from None
