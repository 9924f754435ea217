"""Real-time scheduling for the processes of a paced loop (``pacing.realtime_priority``).

On a shared machine a normally scheduled process waits for a CPU for tens of ms at a
time; a loop whose every block crosses several threads and processes (the ``remote``
driver: loop -> Zenoh -> plant -> Zenoh -> loop) collects those waits as block lateness.
``SCHED_FIFO`` makes the waiting threads run as soon as they are woken.
"""

from __future__ import annotations

import os

__all__ = ["set_realtime_priority"]


def set_realtime_priority(priority: int) -> str | None:
    """Put the calling thread, and every thread it starts afterwards, under ``SCHED_FIFO``.

    Call it before any session or worker thread is started, so they inherit it.

    Parameters
    ----------
    priority : int
        1 to 99 (higher runs first); 0 leaves the scheduling alone.

    Returns
    -------
    str or None
        None when granted (or not asked); else a warning naming the priority and why it
        was not granted (the process goes on with normal scheduling).
    """
    if priority <= 0:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (OSError, AttributeError, ValueError) as exc:
        return (f"realtime priority {priority} (SCHED_FIFO) not granted: {exc}; running with normal scheduling "
                "(it needs root, CAP_SYS_NICE or an rtprio limit, e.g. in /etc/security/limits.conf)")
    return None
