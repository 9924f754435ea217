"""What the archive checks and indexes of a stored run file: its MCAP CRCs and its ``analyze`` figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from piezo_hil.errors import PiezoHilError, RecordingError

__all__ = ["verify_mcap", "run_figures"]


def verify_mcap(path: str | Path, truncated: bool = False) -> int:
    """Read a run file back with the mcap library, checking every chunk's CRC; the chunk count.

    The data section's CRC is checked too when the file has a footer. A run the rig lists
    as ``truncated`` (cut by a crash: no summary, no footer) is accepted up to its last
    complete record, every complete chunk checked.

    Raises
    ------
    RecordingError
        A CRC mismatch, or an unreadable record (in a run not listed as truncated).
    """
    from mcap.records import Chunk
    from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

    chunks = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    breakup_chunk(record, validate_crc=True)
                    chunks += 1
        except CRCValidationError as err:
            raise RecordingError(f"{path}: {err}") from None
        except Exception as err:  # the mcap library raises several kinds at a cut or damaged record
            if not truncated:
                raise RecordingError(f"{path}: not a complete MCAP file after {chunks} chunks: "
                                     f"{type(err).__name__}: {err}") from None
    return chunks


def run_figures(path: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
    """``(run fields, step rows, sine rows)`` of :func:`piezo_hil.analysis.session.analyze_run` for the index.

    A run that cannot be analysed gives ``analysis_error`` and no rows.
    """
    from piezo_hil.analysis.session import analyze_run

    try:
        result = analyze_run(path)
    except (PiezoHilError, ValueError) as err:
        return {"analysis_error": str(err)}, [], []
    health = result.health or {}
    run = {"lost_samples": health.get("lost_samples"), "late_blocks": health.get("late_blocks"),
           "fault_count": health.get("fault_count"), "analysis_error": None}
    steps = [{"step": s.get("index"), **s} for s in result.steps]
    sines = [{"sine": s.get("index"), **s} for s in result.sines]
    return run, steps, sines
