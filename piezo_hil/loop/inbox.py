"""The loop's command inbox: arrival tickets, the bounded queue, the disarm flag, shedding, counters.

Commands come from other threads (:meth:`CommandInbox.put`); the loop takes them at a block
boundary, at most ``commands.max_per_block`` per block (:meth:`CommandInbox.take`). The
excess over ``commands.queue_size`` is shed with a counted reason. ``disarm`` is never shed
and never queued: :meth:`CommandInbox.put_disarm` raises a flag the loop reads lock-free at
every block boundary, and every command that arrived before the disarm (by its
:meth:`~CommandInbox.ticket`) and is not applied yet is handed back with it, to be
cancelled (:meth:`CommandInbox.take_disarms`). The per-session rate limits are the
daemon's (:class:`piezo_hil.daemon.RateLimits`): the inbox knows no client sessions.
"""

from __future__ import annotations

import collections
import itertools
import logging
import threading
from typing import Any, Callable

from piezo_hil.edges.commands import error_reply

__all__ = ["CommandInbox", "PendingCommand", "cancelled_reply"]

log = logging.getLogger("piezo_hil.loop")


class PendingCommand:
    """A command on its way to the loop; :meth:`wait` returns its reply.

    ``on_done(pending)``, if given, is called once the reply exists, on the thread that
    produced it (the loop's, or the submitter's for a command refused or shed at once):
    it must be quick (e.g. hand the reply to another thread).
    """

    __slots__ = ("command", "prepared", "reply", "ticket", "_event", "_lock", "_cancelled", "_on_done")

    def __init__(self, command: Any, prepared: Any = None, reply: dict | None = None, on_done=None,
                 ticket: int = 0) -> None:
        self.command = command
        self.prepared = prepared
        self.reply = reply
        self.ticket = ticket
        self._event = threading.Event()
        self._lock = threading.Lock()
        self._cancelled = False
        self._on_done = on_done
        if reply is not None:
            self._event.set()

    def _notify(self) -> None:
        if self._on_done is not None:
            try:
                self._on_done(self)
            except Exception:
                log.exception("a command's reply callback failed")

    def _claim(self) -> bool:
        """Loop side: take the command for applying (False if the caller gave up)."""
        self._lock.acquire()
        if self._cancelled:
            self._lock.release()
            return False
        return True

    def _finish(self, reply: dict) -> None:
        self.reply = reply
        self._event.set()
        self._lock.release()
        self._notify()

    def done(self) -> bool:
        """True once the reply exists."""
        return self._event.is_set()

    def wait(self, timeout_s: float | None = None) -> dict:
        """The reply; after ``timeout_s`` the command is withdrawn and an error returned."""
        if self._event.wait(timeout_s):
            return self.reply  # type: ignore[return-value]
        return self.cancel(f"timeout: the loop did not handle the command within {timeout_s} s; nothing was changed")

    def cancel(self, error: str) -> dict:
        """Withdraw the command unless the loop has handled it; returns the reply either way."""
        with self._lock:
            if self.reply is not None:
                return self.reply
            self._cancelled = True
            self.reply = error_reply(error)
            self._event.set()
        return self.reply


def cancelled_reply(**fields: Any) -> dict[str, Any]:
    """The reply of a command a later disarm cancelled."""
    return error_reply("cancelled by disarm: a disarm arrived after this command and before the loop applied it; "
                       "nothing was changed", cancelled="disarm", **fields)


class CommandInbox:
    """The commands on their way to the loop (any thread puts, the loop thread takes).

    Parameters
    ----------
    queue_size : int
        Commands waiting at most (``commands.queue_size``); the excess is shed.
    max_per_block : int
        Commands taken per block at most (``commands.max_per_block``).
    stopped : callable
        True once the loop has stopped for good (checked under the lock): commands are then
        shed, a disarm answered at once.
    """

    def __init__(self, queue_size: int, max_per_block: int, stopped: Callable[[], bool]) -> None:
        self.queue: collections.deque[PendingCommand] = collections.deque()
        """The commands waiting, in arrival order (read lock-free by the loop at every block boundary)."""
        self._lock = threading.Lock()
        self.wake = threading.Event()
        """Set when a command arrives: the sleeping loop applies it at once."""
        self._tickets = itertools.count(1)  # arrival order; next() is atomic under the GIL
        self._disarms: list[PendingCommand] = []  # under the lock, outside the queue
        self._disarm_ticket = 0  # the latest disarm's ticket: commands that arrived before it are cancelled
        self.disarm_pending = False
        """A disarm waits (read lock-free by the loop at every block boundary)."""
        self._queue_size = queue_size
        self._max_per_block = max_per_block
        self._budget = max_per_block
        self._stopped = stopped
        # received / invalid / shed: submitting threads, under the lock; the rest: the loop thread
        self.counters = {"received": 0, "invalid": 0, "applied": 0, "refused": 0, "shed": 0, "timeouts": 0,
                         "cancelled": 0}
        self._shed_reasons: collections.Counter[str] = collections.Counter()

    def ticket(self) -> int:
        """An arrival ticket (thread-safe, increasing)."""
        return next(self._tickets)

    def put(self, pending: PendingCommand) -> bool:
        """Queue a prepared command; False if it was shed or cancelled instead (its reply is set)."""
        with self._lock:
            self.counters["received"] += 1
            if pending.ticket < self._disarm_ticket:  # a disarm arrived while this one was prepared
                self.counters["cancelled"] += 1
                pending.reply = cancelled_reply()
                pending._event.set()
                return False
            if self._stopped():
                self._shed(pending, "stopping", "the daemon is shutting down")
                return False
            if len(self.queue) >= self._queue_size:
                self._shed(pending, "queue_full",
                           f"command queue full ({self._queue_size} waiting, commands.queue_size); retry later")
                return False
            self.queue.append(pending)
            self.wake.set()
            return True

    def put_disarm(self, pending: PendingCommand) -> bool:
        """Raise the disarm flag for ``pending``; False if the loop has stopped (nothing is queued)."""
        with self._lock:
            self.counters["received"] += 1
            self._disarm_ticket = max(self._disarm_ticket, pending.ticket)
            if self._stopped():
                return False
            # the loop applies it at the next boundary, or when it drains at the end
            self._disarms.append(pending)
            self.disarm_pending = True
            self.wake.set()
            return True

    def record_refused(self, command: dict[str, Any], reply: dict[str, Any]) -> None:
        """Count a command refused before reaching the loop (``invalid``), to be recorded at the next boundary."""
        with self._lock:
            self.counters["received"] += 1
            self.counters["invalid"] += 1
            if len(self.queue) < self._queue_size:
                self.queue.append(PendingCommand(command, reply=reply))
                self.wake.set()
            else:
                self._shed_reasons["unrecorded_refusal"] += 1

    def shed(self, reason: str, text: str) -> dict[str, Any]:
        """Count a command shed before it was even parsed (e.g. by a rate limit); returns its reply."""
        with self._lock:
            self.counters["received"] += 1
            self.counters["shed"] += 1
            self._shed_reasons[reason] += 1
        return error_reply(f"shed: {text}", shed=reason)

    def _shed(self, pending: PendingCommand, reason: str, text: str) -> None:
        self.counters["shed"] += 1
        self._shed_reasons[reason] += 1
        pending.reply = error_reply(f"shed: {text}", shed=reason)
        pending._event.set()

    # ---------------------------------------------------------------- loop thread

    def new_block(self) -> None:
        """A new block: ``max_per_block`` commands may be taken for it again."""
        self._budget = self._max_per_block

    def take(self) -> PendingCommand | None:
        """The next queued command, or None if none waits or this block's budget is spent."""
        if self._budget <= 0 or not self.queue:
            return None
        self._budget -= 1
        return self.queue.popleft()

    def take_disarms(self) -> list[PendingCommand]:
        """The disarms that arrived and the commands that arrived before them, in arrival order."""
        with self._lock:
            disarms, self._disarms = self._disarms, []
            self.disarm_pending = False
            last = self._disarm_ticket
            before = [item for item in self.queue if item.ticket < last and item.reply is None]
            if before:
                self.queue = collections.deque(item for item in self.queue
                                                if not (item.ticket < last and item.reply is None))
        return sorted(before + disarms, key=lambda item: item.ticket)

    def drain(self) -> tuple[list[PendingCommand], list[PendingCommand]]:
        """Everything left at the end: ``(disarms, queued)``."""
        with self._lock:
            items, self.queue = list(self.queue), collections.deque()
            disarms, self._disarms = self._disarms, []
            self.disarm_pending = False
        return disarms, items

    def stats(self) -> dict[str, Any]:
        """The counters, as published under ``loop.commands``."""
        return {**self.counters, "queued": len(self.queue), "shed_reasons": dict(self._shed_reasons)}
