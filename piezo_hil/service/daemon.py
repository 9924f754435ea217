"""``piezo-hil serve``: the lab daemon around the control loop.

One process serves one rig under the Zenoh key prefix ``piezo/<rig>``:

- ``cmd``: a queryable taking one JSON command (:mod:`piezo_hil.commands`) and replying
  ``{"ok": true, "sample": N, ...}`` once the loop has applied it at sample ``N``, or
  ``{"ok": false, "error": "..."}``;
- ``telemetry``: every sample, one CDR ``SampleBlock`` per loop block when paced, up to
  :data:`~piezo_hil.batch.BATCH_SAMPLES` consecutive samples per message with ``--no-pace``
  (:func:`piezo_hil.telemetry.encode_block`; each block carries its ``first_sample``);
- ``status``: JSON, ``status.rate_hz`` times a second and on every state change;
- ``alive``: a liveliness token while the loop runs. A daemon refuses to start when that
  token is already alive on the network it joins, and faults to 0 V (refusing ``arm``) while
  another session holds a token for its rig: two daemons must never answer for one rig.

While armed every sample goes into one MCAP run file (:class:`~piezo_hil.recording.RunWriter`)
with every command and reply, every fault, the loop statistics, the config and the model
(the loop's sink, :class:`~piezo_hil.service.sink.DaemonSink`).

Rate limits are per client session: the query's attachment names the session (the
:class:`~piezo_hil.client.Client` sends its Zenoh session id; queries without one share
one bucket). Each session has a token bucket of ``commands.max_rate_hz`` (bursts up to
``commands.queue_size``), at most :data:`MAX_SESSIONS` are tracked (least recently used
forgotten), and all sessions together are held to :data:`GLOBAL_RATE_FACTOR` times that.
The excess is shed before parsing. A valid ``disarm`` is never shed: it is recognised first
and bypasses every limit (and the loop's queue, see :mod:`piezo_hil.loop`). The session
id is what the client says: it separates honest clients (a flooding script does not starve
the operator's commands); a client that lies about it can at most use up the global
ceiling, and never delays a disarm.

Threads: the loop runs on the main thread (SIGINT / SIGTERM ask it to ramp to 0 V, close
the run and return; exit status 0). Zenoh's threads parse and validate commands and queue
them to the loop without waiting; one I/O thread sends the replies and the status
publications, so neither JSON nor a slow client ever runs on the loop's thread. Run files
are finished (summary, footer) on short-lived threads.

Examples
--------
Serve the simulated cantilever, then drive it from another terminal::

    piezo-hil serve                      # listens on tcp/127.0.0.1:7447 (configs/daemon_sim.toml)
    piezo-hil send arm                   # from another terminal
    piezo-hil send step target_um=10
"""

from __future__ import annotations

import collections
import logging
import queue
import signal
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
import time
from typing import Any

from piezo_hil.edges.commands import Disarm, Status
from piezo_hil.edges.commands import error_reply
from piezo_hil.edges.commands import parse_command
from piezo_hil.edges.config import DaemonConfig
from piezo_hil.edges.driver import Driver
from piezo_hil.edges.driver import load_driver
from piezo_hil.errors import CommandError, ConfigError, PiezoHilError
from piezo_hil.logs import SERVICE, Throttle
from piezo_hil.loop import ControlLoop, PendingCommand
from piezo_hil.edges.modelfile import CompensationModel
from piezo_hil.edges.modelfile import load_model
from piezo_hil.formatting import json_dumps
from piezo_hil.service.retention import Retention
from piezo_hil.service.runs import RunCatalog
from piezo_hil.service.security import session_options
from piezo_hil.service.sink import DaemonSink
from piezo_hil.service.zenoh_session import key
from piezo_hil.service.zenoh_session import open_session

__all__ = ["Daemon", "DaemonSink", "RateLimits", "MAX_SESSIONS",
           "GLOBAL_RATE_FACTOR"]

MAX_SESSIONS = 1024
"""Client sessions with a token bucket of their own; beyond, the least recently used is forgotten."""
GLOBAL_RATE_FACTOR = 4.0
"""All sessions together: this many times ``commands.max_rate_hz`` (and ``queue_size`` of burst)."""
_SESSION_ID_MAX_BYTES = 64  # a longer attachment is not copied: it shares one bucket
_DISARM_MAX_BYTES = 1024  # a valid disarm is one key; larger payloads are not looked at before the limits

log = logging.getLogger(SERVICE)


class RateLimits:
    """Token buckets per client session, bounded in number, under a global ceiling.

    Parameters
    ----------
    rate_hz : float
        Refill rate of each session's bucket (commands per second).
    burst : int
        Capacity of each session's bucket; a new session starts full.
    global_factor : float
        The global bucket refills at ``global_factor * rate_hz`` and holds ``global_factor * burst``.
    max_sessions : int
        Buckets kept; the least recently used is dropped beyond (a dropped session starts full again).

    Examples
    --------
    >>> limits = RateLimits(rate_hz=1.0, burst=2, global_factor=1.5)
    >>> [limits.admit(b"a", now=0.0) for _ in range(3)]
    [None, None, 'rate_limit']
    >>> limits.admit(b"b", now=0.0), limits.admit(b"b", now=0.0)
    (None, 'global_rate_limit')
    """

    def __init__(self, rate_hz: float, burst: int, global_factor: float = GLOBAL_RATE_FACTOR,
                 max_sessions: int = MAX_SESSIONS) -> None:
        self.rate_hz = float(rate_hz)
        self.burst = float(burst)
        self.global_rate_hz = global_factor * self.rate_hz
        self.global_burst = global_factor * self.burst
        self.max_sessions = int(max_sessions)
        self._sessions: collections.OrderedDict[bytes, list[float]] = collections.OrderedDict()
        self._global = [self.global_burst, -1.0]
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._sessions)

    def admit(self, session: bytes, now: float | None = None) -> str | None:
        """Take a token for one command of ``session``: None, or why it is shed
        (``"rate_limit"``: this session's bucket is empty; ``"global_rate_limit"``: all
        sessions together's). A shed command takes no token."""
        now = time.monotonic() if now is None else now
        with self._lock:
            bucket = self._sessions.get(session)
            if bucket is None:
                bucket = self._sessions[session] = [self.burst, now]
                if len(self._sessions) > self.max_sessions:
                    self._sessions.popitem(last=False)
            else:
                self._sessions.move_to_end(session)
                bucket[0] = min(self.burst, bucket[0] + (now - bucket[1]) * self.rate_hz)
                bucket[1] = now
            if bucket[0] < 1.0:
                return "rate_limit"
            g = self._global
            if g[1] >= 0.0:
                g[0] = min(self.global_burst, g[0] + (now - g[1]) * self.global_rate_hz)
            g[1] = now
            if g[0] < 1.0:
                return "global_rate_limit"
            g[0] -= 1.0
            bucket[0] -= 1.0
            return None


def _session_of(query) -> bytes:
    """The client session a query says it comes from (its attachment); b"" without one."""
    att = query.attachment
    if att is None:
        return b""
    return att.to_bytes() if len(att) <= _SESSION_ID_MAX_BYTES else b"<oversized>"

ALIVE_QUERY_S = 1.0
"""Longest wait (s) for the start-up liveliness query: is the rig already served?"""


def _preview(payload: bytes, limit: int = 200) -> str:
    text = payload[:limit].decode("utf-8", errors="replace")
    return text + ("..." if len(payload) > limit else "")


class Daemon:
    """The loop, its sink and the Zenoh interface of one rig.

    Parameters
    ----------
    config : DaemonConfig
    driver : Driver
    model : CompensationModel
    model_path : str, optional
        Shown in status.
    """

    def __init__(self, config: DaemonConfig, driver: Driver, model: CompensationModel,
                 model_path: str | None = None) -> None:
        self.config = config
        self._zenoh_options = session_options(config)  # ConfigError (security files) before anything starts
        self.sink = DaemonSink(config)
        self.loop = ControlLoop(config, driver, model, self.sink, model_path=model_path)
        self.runs = RunCatalog(config.runs_dir, self.sink.writing, config.runs)  # runs, runs/<name>[/archived]
        self.retention = Retention(self.runs, config.runs)
        self.runs.on_confirmed = self.retention.prune
        self.sink.runs_disk = self.retention.disk
        self._io: queue.SimpleQueue = queue.SimpleQueue()
        self._outstanding: dict[int, tuple[Any, PendingCommand, float]] = {}
        self._outstanding_lock = threading.Lock()
        cc = config.commands
        self.rate_limits = RateLimits(cc.max_rate_hz, cc.queue_size)
        self._io_thread: threading.Thread | None = None
        self._session = None
        self._token = None
        self._alive_sub = None
        self._started = threading.Event()
        self.prefix = f"piezo/{config.rig}"
        self._reply_throttle = Throttle()
        self._status_throttle = Throttle()
        # every command but disarm is prepared (parsed, designed) and queued here, one at a time
        self._preparer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="piezo-hil-prepare")

    @classmethod
    def from_config(cls, config: DaemonConfig) -> Daemon:
        """Load the model and create the driver named in ``config``.

        Raises
        ------
        ConfigError
            No model configured, a bad model file, or an unknown / misconfigured driver.
        """
        if config.model is None:
            raise ConfigError("model: no compensation model configured; set model = \"<file>.json\" in the config")
        model = load_model(config.model)
        driver = load_driver(config.driver.name, config.driver.options)
        return cls(config, driver, model, str(config.model))

    @property
    def started(self) -> threading.Event:
        """Set once the loop runs and the liveliness token is declared."""
        return self._started

    def stop(self, reason: str = "stop requested") -> None:
        """Ask the daemon to ramp to 0 V, close the run and return from :meth:`serve`."""
        self.loop.request_stop(reason)

    # -- serving --------------------------------------------------------------------------

    def serve(self, install_signals: bool = True) -> int:
        """Open the Zenoh session and run the loop until stopped; returns the exit status."""
        import zenoh

        z = self.config.zenoh
        try:
            session = open_session(z.listen or None, z.connect or None, z.mode, self._zenoh_options or None)
        except Exception as err:
            print(f"piezo-hil serve: cannot open the Zenoh session (listen {z.listen}, connect {z.connect}): {err}",
                  file=sys.stderr)
            return 1
        self._session = session
        log.debug("zenoh session %s open (mode %s, listen %s, connect %s)", session.zid(), z.mode, z.listen,
                  z.connect)
        in_use = self._rig_in_use(session)
        if in_use is not None:
            print(f"piezo-hil serve: {in_use}", file=sys.stderr, flush=True)
            session.close()
            return 1
        log.info("no other daemon serves rig %r on this network; starting the loop", self.config.rig)
        rig = self.config.rig
        json_enc = zenoh.Encoding.APPLICATION_JSON
        status_pub = session.declare_publisher(key(rig, "status"), encoding=json_enc)
        telemetry_pub = session.declare_publisher(
            key(rig, "telemetry"), encoding=zenoh.Encoding.APPLICATION_CDR,
            congestion_control=zenoh.CongestionControl.DROP)
        self.sink.attach(telemetry_pub, self._io)
        self._io_thread = threading.Thread(target=self._io_main, args=(status_pub,),
                                           name="piezo-hil-io", daemon=True)
        self._io_thread.start()
        queryable = session.declare_queryable(key(rig, "cmd"), self._on_query)
        runs_queryables = self.runs.declare(session, self.prefix)
        self.retention.start()
        previous = {}
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, self._on_signal)
        rc = 0
        try:
            self.loop.run(on_started=self._on_started)
        except PiezoHilError as err:
            print(f"piezo-hil serve: {err}", file=sys.stderr)
            rc = 1
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if self._alive_sub is not None:
                self._alive_sub.undeclare()
            if self._token is not None:
                self._token.undeclare()
            queryable.undeclare()
            self._preparer.shutdown(wait=False, cancel_futures=True)
            for q in runs_queryables:
                q.undeclare()
            self.retention.stop()
            self.sink.join()
            self._io.put(("stop",))
            self._io_thread.join(5.0)
            try:
                telemetry_pub.undeclare()
                status_pub.undeclare()
            finally:
                session.close()
        stats = self.loop.stats()
        print(f"piezo-hil serve: stopped at sample {stats['sample']}: {stats['blocks']} blocks, "
              f"{stats['late_blocks']} late, {stats['lost_samples']} samples lost", flush=True)
        return rc

    def _rig_in_use(self, session) -> str | None:
        """Why this daemon must not serve: ``piezo/<rig>/alive`` is already alive (None if free)."""
        alive = key(self.config.rig, "alive")
        z = self.config.zenoh
        try:
            found = any(r.ok is not None for r in session.liveliness().get(alive, timeout=ALIVE_QUERY_S))
        except Exception as err:
            return f"cannot check whether rig {self.config.rig!r} is already served ({alive}): {err}"
        if not found:
            return None
        return (f"rig {self.config.rig!r} is already served on this network: the liveliness token {alive} is "
                f"alive (listen {z.listen}, connect {z.connect}); stop that daemon or choose another --rig")

    def _on_started(self) -> None:
        alive = key(self.config.rig, "alive")
        self._token = self._session.liveliness().declare_token(alive)
        # declared after the own token and without history: it sees only other sessions' tokens
        self._alive_sub = self._session.liveliness().declare_subscriber(alive, self._on_alive)
        z = self.config.zenoh
        where = []
        if z.listen:
            where.append("listening on " + ", ".join(z.listen))
        if z.connect:
            where.append("connected to " + ", ".join(z.connect))
        stats = self.loop.stats()
        print(f"piezo-hil serve: serving {self.prefix}/{{cmd,telemetry,status,alive}}; "
              f"{'; '.join(where) or 'no endpoints'}; zenoh id {self._session.zid()}; "
              f"driver {self.config.driver.name} at {self.config.sample_rate_hz:g} Hz, "
              f"{self.config.block_size}-sample blocks, pacing {stats['pacing']}; runs in {self.config.runs_dir}",
              flush=True)
        self._started.set()

    def _on_alive(self, sample) -> None:
        """Another session's token for this rig appeared (fault, refuse arm) or went (Zenoh thread)."""
        import zenoh

        alive = key(self.config.rig, "alive")
        if sample.kind == zenoh.SampleKind.PUT:
            cause = (f"another session declared the liveliness token {sample.key_expr} while this daemon serves "
                     f"{alive}: a second daemon for rig {self.config.rig!r} on this network; the output ramps to "
                     "0 V and arm is refused until that token is gone")
            self.loop.external_fault(cause, kind="duplicate_rig")
            log.warning("fault: %s", cause)
        else:
            self.loop.external_fault(None)
            log.info("the other token on %s is gone; arm clears the fault", alive)

    def _on_signal(self, signum, frame) -> None:
        self.loop.request_stop(signal.Signals(signum).name)

    # -- commands (Zenoh threads) ----------------------------------------------------------

    def _on_query(self, query) -> None:
        try:
            ticket = self.loop.ticket()  # arrival: a disarm that arrives later cancels this command
            size = len(query.payload) if query.payload is not None else 0
            if log.isEnabledFor(logging.DEBUG):
                log.debug("command query of %d bytes from session %r", size, _session_of(query))
            payload = cmd = error = None
            if size <= _DISARM_MAX_BYTES:
                payload = query.payload.to_bytes() if size else b""
                if b"disarm" in payload or b"\\u" in payload:  # the emergency stop is never shed
                    try:
                        cmd = parse_command(payload, self.loop.command_limits)
                    except CommandError as err:
                        error = err
                    if isinstance(cmd, Disarm):
                        self._submit(query, cmd, ticket)
                        return
            cc = self.config.commands
            reason = self.rate_limits.admit(_session_of(query))
            if reason is not None:
                if reason == "rate_limit":
                    text = (f"more than commands.max_rate_hz = {cc.max_rate_hz:g} commands per second from this "
                            "client session; retry later")
                else:
                    text = (f"more than {self.rate_limits.global_rate_hz:g} commands per second from all client "
                            f"sessions together ({GLOBAL_RATE_FACTOR:g} x commands.max_rate_hz); retry later")
                self._answer(query, self.loop.shed(reason, text))
                return
            limit = cc.max_payload_bytes
            if size > limit:  # refused before copying: to_bytes() of 64 MiB holds the GIL ~40 ms
                reply = error_reply(f"payload: {size} bytes exceeds commands.max_payload_bytes = {limit}")
                self.loop.record_refused({"raw": f"<{size} bytes>"}, reply)
                self._answer(query, reply)
                return
            if payload is None:
                payload = query.payload.to_bytes()
            if cmd is None and error is None:  # not parsed above
                try:
                    cmd = parse_command(payload, self.loop.command_limits)
                except CommandError as err:
                    error = err
            if error is not None:
                reply = error_reply(str(error))
                self.loop.record_refused({"raw": _preview(payload)}, reply)
                self._answer(query, reply)
                return
            if isinstance(cmd, Status):  # read-only: never waits behind a design
                self._submit(query, cmd, ticket)
                return
            # preparing may take seconds (a robust design, a previewed trajectory): on a thread of its own,
            # in arrival order, so that Zenoh's callback thread is free for the next query (a disarm)
            self._preparer.submit(self._submit_guarded, query, cmd, ticket)
        except Exception as err:  # never let a query die without a reply
            self._answer(query, error_reply(f"internal error: {type(err).__name__}: {err}"))

    def _submit_guarded(self, query, cmd, ticket: int) -> None:
        try:
            self._submit(query, cmd, ticket)
        except Exception as err:  # never let a query die without a reply
            self._answer(query, error_reply(f"internal error: {type(err).__name__}: {err}"))

    def _submit(self, query, cmd, ticket: int) -> None:
        pending = self.loop.submit_nowait(cmd, on_done=self._on_done, ticket=ticket)
        deadline = time.monotonic() + self.config.commands.reply_timeout_s
        with self._outstanding_lock:
            if not pending.done():
                self._outstanding[id(pending)] = (query, pending, deadline)
                return
        self._answer(query, pending.reply)  # refused or shed at once

    def _on_done(self, pending: PendingCommand) -> None:
        """The loop has the reply (loop thread): answer now if the loop is waiting for its next
        block anyway, else let the I/O thread do it so the block is not delayed."""
        with self._outstanding_lock:
            entry = self._outstanding.pop(id(pending), None)
        if entry is None:
            return  # answered by _on_query (done at once) or by a timeout
        if self.loop.waiting:
            self._answer(entry[0], pending.reply)
        else:
            self._io.put(("reply", entry[0], pending.reply))

    def _answer(self, query, reply: dict[str, Any]) -> None:
        """Send one JSON reply and finalise the query (any thread)."""
        import zenoh

        try:
            query.reply(query.key_expr, json_dumps(reply, "reply"), encoding=zenoh.Encoding.APPLICATION_JSON,
                        express=True)
        except Exception as err:
            self._reply_throttle.log(log, logging.WARNING, "reply failed: %s", err)
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def _expire(self, shutting_down: bool = False) -> None:
        """Answer the commands the loop did not handle in time (I/O thread)."""
        now = time.monotonic()
        timeout_s = self.config.commands.reply_timeout_s
        with self._outstanding_lock:
            expired = [(k, v) for k, v in self._outstanding.items() if shutting_down or now > v[2]]
            for k, _ in expired:
                del self._outstanding[k]
        for _, (query, pending, _) in expired:
            if shutting_down:
                reply = pending.cancel("shed: the daemon is shutting down")
            else:
                reply = pending.cancel(f"timeout: the loop did not handle the command within {timeout_s} s; "
                                       "nothing was changed")
            self._answer(query, reply)

    def _io_main(self, status_pub) -> None:
        """Replies the loop thread should not send, status publications, timeouts."""
        while True:
            try:
                item = self._io.get(timeout=0.05)
            except queue.Empty:
                item = None
            if item is not None:
                kind = item[0]
                if kind == "stop":
                    break
                if kind == "reply":
                    self._answer(item[1], item[2])
                elif kind == "status":
                    try:
                        status_pub.put(json_dumps(item[1], "status"))
                    except Exception as err:
                        self._status_throttle.log(log, logging.WARNING, "status publication failed: %s", err)
            if self._outstanding:
                self._expire()
        self._expire(shutting_down=True)
