"""The runs folder: checking it can take a run, and the name of each run file in it."""

from __future__ import annotations

import datetime as _dt
import errno as _errno
import os
import re
import shutil
import threading
from pathlib import Path

from piezo_hil.errors import RecordingError

__all__ = ["DEFAULT_MIN_FREE_BYTES", "check_writable", "run_path"]

DEFAULT_MIN_FREE_BYTES = 100 * 1024 * 1024
"""Free space :func:`check_writable` requires by default (about 1.6 h at 20 kHz)."""


def check_writable(directory: str | os.PathLike, min_free_bytes: int = DEFAULT_MIN_FREE_BYTES) -> int:
    """Check that runs can be recorded in ``directory`` (called before arming).

    Creates the folder, writes, syncs and removes a probe file, and checks
    the free space.

    Parameters
    ----------
    directory : str or Path
        The runs folder.
    min_free_bytes : int
        Minimum free space (bytes); default 100 MiB.

    Returns
    -------
    int
        Free bytes in the folder's file system.

    Raises
    ------
    RecordingError
        Naming the folder and the cause (cannot create, not writable, too
        little free space).
    """
    folder = Path(directory)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingError(f"runs folder {folder} cannot be created: {exc.strerror or exc}") from None
    probe = folder / f".piezo-hil-probe-{os.getpid()}-{threading.get_ident()}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, b"\0" * 4096)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        try:
            probe.unlink(missing_ok=True)
        except OSError:
            pass
        raise RecordingError(f"runs folder {folder} is not writable: {exc.strerror or exc}") from None
    free = shutil.disk_usage(folder).free
    if free < min_free_bytes:
        err = RecordingError(
            f"runs folder {folder} has {free / 2**20:.1f} MiB free, below the minimum of "
            f"{min_free_bytes / 2**20:.1f} MiB (free space or record elsewhere)"
        )
        err.errno = _errno.ENOSPC
        raise err
    return free


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _sanitise(text: str, default: str) -> str:
    cleaned = _UNSAFE.sub("-", str(text)).strip(".-_")[:64].strip(".-_")
    return cleaned or default


def run_path(
    runs_dir: str | os.PathLike,
    rig: str,
    label: str,
    start_time: _dt.datetime | float | None = None,
) -> Path:
    """File name of a run: ``<runs_dir>/<UTC timestamp>_<rig>_<label>.mcap``.

    The timestamp ``YYYYmmddTHHMMSS.fffZ`` (UTC, fixed width) makes names
    sort by start time. ``rig`` and ``label`` keep only ``A-Z a-z 0-9 . _ -``
    (other runs of characters become ``-``, at most 64 characters; empty ->
    ``rig`` / ``run``).

    Parameters
    ----------
    runs_dir : str or Path
        The runs folder.
    rig, label : str
        Rig name and free-text run label.
    start_time : datetime or float, optional
        Start time (aware datetime, naive = UTC, or seconds since the Unix
        epoch); default now.

    Examples
    --------
    >>> import datetime as dt
    >>> run_path("runs", "rig1", "step 10um / zv", dt.datetime(2024, 5, 6, 7, 8, 9, 123000)).name
    '20240506T070809.123Z_rig1_step-10um-zv.mcap'
    """
    if start_time is None:
        when = _dt.datetime.now(_dt.timezone.utc)
    elif isinstance(start_time, _dt.datetime):
        when = start_time if start_time.tzinfo else start_time.replace(tzinfo=_dt.timezone.utc)
        when = when.astimezone(_dt.timezone.utc)
    else:
        when = _dt.datetime.fromtimestamp(float(start_time), _dt.timezone.utc)
    stamp = when.strftime("%Y%m%dT%H%M%S") + f".{when.microsecond // 1000:03d}Z"
    return Path(runs_dir) / f"{stamp}_{_sanitise(rig, 'rig')}_{_sanitise(label, 'run')}.mcap"
