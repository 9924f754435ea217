"""The ``remote`` driver: the plant runs in another process, sample blocks go over Zenoh.

The loop side (:class:`RemoteDriver`) and the plant side (``piezo-hil plant``,
:mod:`piezo_hil.plant`) exchange one message each way per block, so the whole
I/O path of a real-time target, latency and loss included, is exercised.

Keys, the block message and its flags: :mod:`piezo_hil.blockproto` (shared with the plant;
its names are re-exported here).

Why publish/subscribe rather than a query per block: measured on this machine
between two processes on loopback, in the same runs, a bare u/y round trip took
p50 60 to 180 us and a ``Querier.get`` per block 90 to 210 us, with similar
tails (the driver adds about 20 us, the plant about 10 us); pub/sub also keeps
a stream of sequence-numbered blocks, which is what loss, duplicate and order
detection need. The loop waits on a condition variable: spinning on the GIL
starves Zenoh's callback thread (5 ms switch interval) and is 30 times slower.

Faults: a block not answered within ``block_timeout_ms`` raises
:class:`~piezo_hil.errors.DriverError` (at once when the plant's liveliness token
is gone), then blocks wait ``retry_timeout_ms`` until one is answered again. When
the token comes back (a restarted plant) a helper thread opens a new stream
while blocks fail at once, so the loop never stalls on the plant.

``self_clocked = False``: the plant simulates each block as soon as it arrives
and the loop's clock paces the exchange (or ``--no-pace`` runs it flat out), as
with the in-process sim driver. A plant on a real-time target with its own
sample clock would set ``self_clocked`` in its open reply; this driver reports
the value the plant gives.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from piezo_hil.edges import strictjson
from piezo_hil.service.blockproto import (  # noqa: F401  (re-exported: the protocol's names, as before)
    DEFAULT_PLANT_ENDPOINT,
    DTYPES,
    FLAG_ERROR,
    FLAG_GAP_FILLED,
    FLAG_NOT_OPEN,
    FLAG_REPLAYED,
    HEADER,
    MAGIC,
    VERSION,
    BlockHeader,
    decode_header,
    encode_plant_block,
    plant_key,
)
from piezo_hil.edges.driver import DriverHealth
from piezo_hil.errors import ConfigError, DriverError, validation_message

__all__ = [
    "RemoteOptions",
    "RemoteDriver",
    "create",
    "BlockHeader",
    "HEADER",
    "MAGIC",
    "VERSION",
    "FLAG_GAP_FILLED",
    "FLAG_REPLAYED",
    "FLAG_ERROR",
    "FLAG_NOT_OPEN",
    "DEFAULT_PLANT_ENDPOINT",
    "plant_key",
    "encode_plant_block",
    "decode_header",
]

_RECENT = 64  # consumed blocks remembered to tell a duplicate from an unknown block
_MAX_OUTSTANDING = 1024  # blocks written and not yet read


class RemoteOptions(BaseModel):
    """Options of the ``remote`` driver."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    rig: str = Field("sim", description="plant keys are piezo/<rig>/plant/...")
    connect: list[str] = Field(default_factory=lambda: [DEFAULT_PLANT_ENDPOINT],
                               description="Zenoh endpoints to connect to (the plant's --listen)")
    listen: list[str] = Field(default_factory=list, description="Zenoh endpoints to listen on")
    mode: Literal["peer", "client"] = "peer"
    open_timeout_s: float = Field(5.0, gt=0.0, le=600.0, description="wait for the plant's liveliness token (s)")
    block_timeout_ms: float = Field(50.0, gt=0.0, le=60_000.0, description="wait for one block's answer (ms)")
    retry_timeout_ms: float = Field(5.0, gt=0.0, le=60_000.0,
                                    description="the wait after a timeout, until the plant answers again (ms)")
    dtype: Literal["float64", "float32"] = Field("float64", description="sample type on the wire")
    zenoh: dict[str, Any] = Field(default_factory=dict,
                                  description="extra Zenoh config 'path' -> value (e.g. transport/auth/usrpwd)")

    @field_validator("rig")
    @classmethod
    def _rig(cls, v: str) -> str:
        if not v or any(c in v for c in "/*?#$ "):
            raise ValueError(f"rig={v!r} must be a non-empty key chunk without '/', '*', '?', '#', '$' or spaces")
        return v


def create(options: dict[str, Any]) -> "RemoteDriver":
    """Entry point ``remote``: validate the options (no connection is made until ``open``).

    Raises
    ------
    ConfigError
        Naming the field, the value and the bound.
    """
    try:
        opts = RemoteOptions.model_validate(dict(options))
    except ValidationError as exc:
        raise ConfigError(validation_message(exc, "remote", whole_inputs=True)) from None
    if not opts.connect and not opts.listen:
        raise ConfigError("remote.connect: give at least one endpoint in connect or listen (got neither)")
    return RemoteDriver(opts)


class RemoteDriver:
    """Loop side of the remote plant protocol (see the module docstring).

    Parameters
    ----------
    options : RemoteOptions
        Rig, endpoints and timeouts.
    """

    name = "remote"

    def __init__(self, options: RemoteOptions) -> None:
        self._opts = options
        self.self_clocked = False
        self._itemsize = 8 if options.dtype == "float64" else 4
        self._cond = threading.Condition()
        self._session = None
        self._stream: int | None = None
        self._fs = 0.0
        self._block_size = 0
        self._plant_alive = False
        self._plant_epoch = 0      # incremented each time the plant's token appears
        self._open_epoch = -1      # the epoch the current stream was opened in
        self._received: dict[int, tuple[BlockHeader, bytes, float]] = {}
        self._outstanding: dict[int, tuple[int, float]] = {}
        self._recent: deque[int] = deque(maxlen=_RECENT)   # blocks answered and consumed
        self._expired: deque[int] = deque(maxlen=_RECENT)  # blocks whose read timed out
        self._max_received = -1
        self._failure: str | None = None
        self._answered_late = False  # an expired block was answered since the last failure
        self._plant_info: dict[str, Any] = {}
        self._reopen_thread: threading.Thread | None = None
        self._reopen_not_before = 0.0
        self._reopen_error: str | None = None
        self._buf = bytearray()
        self._reset_counters()
        self.u_key = plant_key(options.rig, "u")
        self.y_key = plant_key(options.rig, "y")
        self.ctl_key = plant_key(options.rig, "ctl")
        self.alive_key = plant_key(options.rig, "alive")

    @property
    def options(self) -> RemoteOptions:
        """The validated options."""
        return self._opts

    def _reset_counters(self) -> None:
        self._counts = dict.fromkeys(
            ("blocks", "lost_blocks", "late_blocks", "duplicate_blocks", "out_of_order_blocks",
             "stale_blocks", "bad_payloads", "plant_gap_blocks", "replayed_blocks", "plant_errors",
             "plant_restarts"), 0)
        self._rtt_last = math.nan
        self._rtt_max = 0.0
        self._rtt_sum = 0.0

    # ------------------------------------------------------------------ open / close

    def open(self, sample_rate_hz: float, block_size: int) -> None:
        """Connect, wait for the plant's liveliness token, and open a stream on it.

        Raises
        ------
        DriverError
            No plant token within ``open_timeout_s`` (the message names the key), no
            answer to the open request, or the plant refused it.
        """
        fs = float(sample_rate_hz)
        if not (math.isfinite(fs) and fs > 0.0):
            raise DriverError(f"remote.open: sample_rate_hz={sample_rate_hz!r} must be finite and > 0")
        if int(block_size) < 1:
            raise DriverError(f"remote.open: block_size={block_size!r} must be >= 1 sample")
        if self._session is not None:
            self.close()
        import zenoh

        from piezo_hil.service.zenoh_session import open_session

        o = self._opts
        try:
            self._session = open_session(o.listen or None, o.connect or None, o.mode, o.zenoh or None)
        except Exception as exc:  # zenoh.ZError and config errors alike
            raise DriverError(f"remote.open: cannot open a Zenoh session (connect={o.connect}, "
                              f"listen={o.listen}): {exc}") from exc
        self._fs, self._block_size = fs, int(block_size)
        self._reset_counters()
        with self._cond:
            self._plant_alive = False
            self._failure = None
        s = self._session
        self._token_sub = s.liveliness().declare_subscriber(self.alive_key, self._on_token, history=True)
        self._y_sub = s.declare_subscriber(self.y_key, self._on_y)
        self._pub = s.declare_publisher(self.u_key, express=True, congestion_control=zenoh.CongestionControl.BLOCK,
                                        priority=zenoh.Priority.REAL_TIME, reliability=zenoh.Reliability.RELIABLE)
        deadline = time.monotonic() + o.open_timeout_s
        with self._cond:
            while not self._plant_alive:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    break
                self._cond.wait(left)
            alive = self._plant_alive
        if not alive:
            self.close()
            raise DriverError(
                f"remote.open: no plant liveliness token on {self.alive_key} within {o.open_timeout_s:g} s "
                f"(connect={o.connect}, listen={o.listen}); start one with "
                f"`piezo-hil plant --rig {o.rig} --listen {(o.connect or ['ENDPOINT'])[0]}`"
            )
        try:
            self._handshake()
        except DriverError:
            self.close()
            raise

    def _handshake(self, restart: bool = False) -> None:
        """Open a stream on the plant: in :meth:`open`, or on a helper thread after a restart."""
        with self._cond:
            epoch = self._plant_epoch
        reply = self._ctl({"op": "open", "sample_rate_hz": self._fs, "block_size": self._block_size,
                           "dtype": self._opts.dtype}, self._opts.open_timeout_s)
        if not reply.get("ok"):
            raise DriverError(f"remote: the plant on {self.ctl_key} refused to open: {reply.get('error')}")
        with self._cond:
            self._stream = int(reply["stream"])
            self._open_epoch = epoch
            self._reopen_error = None
            if restart:
                self._counts["plant_restarts"] += 1
            else:
                self._received.clear()
                self._outstanding.clear()
                self._recent.clear()
                self._expired.clear()
                self._max_received = -1
                self._failure = None
                self.self_clocked = bool(reply.get("self_clocked", False))
        self._plant_info = {k: v for k, v in reply.items() if k not in ("ok", "stream")}

    def _maybe_reopen(self) -> None:
        """After the plant's token came back, open a new stream on a helper thread.

        The plant may take a second to answer (a new process loads its kernels); the
        loop must not stall meanwhile, so its blocks fail at once until the stream is open.
        """
        t = self._reopen_thread
        if t is not None and t.is_alive():
            return
        if time.monotonic() < self._reopen_not_before:
            return
        self._reopen_thread = threading.Thread(target=self._reopen, name="remote-plant-reopen", daemon=True)
        self._reopen_thread.start()

    def _reopen(self) -> None:
        try:
            self._handshake(restart=True)
        except DriverError as exc:
            with self._cond:
                self._reopen_error = str(exc)
                self._reopen_not_before = time.monotonic() + 1.0

    def _ctl(self, request: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        """One JSON request to the plant's ``ctl`` queryable."""
        if self._session is None:
            raise DriverError("remote: the driver is not open (call open() first)")
        try:
            replies = list(self._session.get(self.ctl_key, payload=json.dumps(request), timeout=timeout_s))
        except Exception as exc:
            raise DriverError(f"remote: request {request.get('op')!r} to {self.ctl_key} failed: {exc}") from exc
        for r in replies:
            if r.ok is not None:
                try:
                    return strictjson.loads(r.ok.payload.to_bytes())
                except ValueError as exc:
                    raise DriverError(f"remote: the plant's reply on {self.ctl_key} is not JSON: {exc}") from None
            raise DriverError(f"remote: the plant answered {request.get('op')!r} with an error: "
                              f"{r.err.payload.to_bytes().decode(errors='replace')}")
        raise DriverError(f"remote: no plant answered {request.get('op')!r} on {self.ctl_key} "
                          f"within {timeout_s:g} s")

    def request(self, op: str, **fields: Any) -> dict[str, Any]:
        """Send a control request to the plant (``health``, ``stall``, ``inject``, ``clear_faults``)."""
        return self._ctl({"op": op, **fields}, self._opts.open_timeout_s)

    def close(self) -> None:
        """Close the stream on the plant (its output goes to 0 V) and the session."""
        s, self._session = self._session, None
        if s is None:
            return
        try:
            if self._stream is not None and self._plant_alive:
                replies = s.get(self.ctl_key, payload=json.dumps({"op": "close", "stream": self._stream}),
                                timeout=min(1.0, self._opts.open_timeout_s))
                for _ in replies:
                    pass
        except Exception:  # closing must not fail because the plant is gone
            pass
        finally:
            self._stream = None
            try:
                s.close()
            except Exception:
                pass

    # ------------------------------------------------------------------ callbacks (Zenoh threads)

    def _on_token(self, sample) -> None:
        import zenoh

        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                if not self._plant_alive:
                    self._plant_alive = True
                    self._plant_epoch += 1
            else:
                self._plant_alive = False
            self._cond.notify_all()

    def _on_y(self, sample) -> None:
        t = time.perf_counter()
        payload = sample.payload.to_bytes()
        try:
            h = decode_header(payload)
        except ValueError:
            with self._cond:
                self._counts["bad_payloads"] += 1
            return
        with self._cond:
            c = self._counts
            if h.stream != self._stream:
                c["stale_blocks"] += 1
                return
            k = h.first_sample
            if k in self._expired:
                self._expired.remove(k)
                self._recent.append(k)
                c["late_blocks"] += 1  # answered after its read timed out
                # the plant is alive, only slow: the next block gets the full timeout again, or a
                # plant that answers in more than retry_timeout_ms never catches up (each block expires)
                self._answered_late = True
                return
            if k in self._received or k in self._recent:
                c["duplicate_blocks"] += 1
                if k not in self._received:
                    self._outstanding.pop(k, None)  # a block written again after it was read
                return
            if k not in self._outstanding:
                c["stale_blocks"] += 1  # never written in this stream
                return
            if k < self._max_received:
                c["out_of_order_blocks"] += 1
            self._max_received = max(self._max_received, k)
            self._received[k] = (h, payload, t)
            self._cond.notify_all()

    # ------------------------------------------------------------------ block I/O

    def write_block(self, first_sample: int, voltage_v: np.ndarray) -> None:
        """Publish one block of voltages to the plant.

        After the plant restarted (its liveliness token came back) the block is not
        sent: a helper thread opens a new stream, and :meth:`read_block` fails at once
        until it is open.

        Raises
        ------
        DriverError
            Not open; a malformed block; publishing failed.
        """
        if self._session is None:
            raise DriverError("remote.write_block: the driver is not open (call open() first)")
        if voltage_v.ndim != 1 or voltage_v.shape[0] == 0:
            raise DriverError(f"remote.write_block: voltage_v must be 1-D and non-empty, got shape {voltage_v.shape}")
        k = int(first_sample)
        n = voltage_v.shape[0]
        with self._cond:
            sendable = self._open_epoch == self._plant_epoch  # False: the plant restarted, no stream yet
            stream = self._stream
            self._outstanding[k] = (n, time.perf_counter(), sendable)
            if len(self._outstanding) > _MAX_OUTSTANDING:  # written, never read: forget the oldest
                self._outstanding.pop(next(iter(self._outstanding)))
                self._counts["lost_blocks"] += 1
        if not sendable:
            if self._plant_alive:
                self._maybe_reopen()
            return
        size = HEADER.size + n * self._itemsize
        if len(self._buf) != size:
            self._buf = bytearray(size)
        HEADER.pack_into(self._buf, 0, MAGIC, VERSION, self._itemsize, stream, k, n, 0)
        np.frombuffer(self._buf, DTYPES[self._itemsize], n, HEADER.size)[:] = voltage_v
        try:
            self._pub.put(bytes(self._buf))
        except Exception as exc:
            with self._cond:
                self._outstanding.pop(k, None)
            raise DriverError(f"remote.write_block: publishing block {k} on {self.u_key} failed: {exc}") from exc

    def read_timeout_ms(self) -> float:
        """How long the next :meth:`read_block` waits (ms).

        ``block_timeout_ms``; after a failed block ``retry_timeout_ms``, so a hung plant does
        not cost the loop a full timeout per block, until a block is answered again, or an
        expired one is answered late (the plant is alive, only slow).
        """
        o = self._opts
        if self._failure is None or self._answered_late:
            return o.block_timeout_ms
        return min(o.block_timeout_ms, o.retry_timeout_ms)

    def read_block(self, first_sample: int, out: np.ndarray) -> None:
        """Wait for the plant's answer to the block written at ``first_sample``.

        The wait is ``block_timeout_ms``; after a failed block it is ``retry_timeout_ms``
        until a block is answered again, so a hung plant does not slow the loop to one
        block per timeout while it ramps down and waits.

        Raises
        ------
        DriverError
            ``"remote plant did not answer block N within X ms"`` on timeout (at once if
            its liveliness token is gone); an error reported by the plant; a wrong length.
        """
        k = int(first_sample)
        ms = self.read_timeout_ms()
        timeout = ms / 1000.0
        with self._cond:
            if k not in self._outstanding:
                raise DriverError(f"remote.read_block: block {k} was not written (write_block comes first)")
            n, _, sent = self._outstanding[k]
            if not sent:
                del self._outstanding[k]
                self._counts["lost_blocks"] += 1
                why = f": {self._reopen_error}" if self._reopen_error else ""
                self._failure = (f"remote plant restarted: block {k} not sent while a new stream is opened on "
                                 f"{self.ctl_key}{why}")
                raise DriverError(self._failure)
            deadline = time.monotonic() + timeout
            while k not in self._received:
                left = deadline - time.monotonic()
                if left <= 0.0 or not self._plant_alive:
                    break
                self._cond.wait(left)
            item = self._received.pop(k, None)
            t_sent = self._outstanding.pop(k)[1]
            if item is None:
                self._expired.append(k)
                self._counts["lost_blocks"] += 1
                when = f"within {ms:g} ms" if self._plant_alive else f"(its liveliness token {self.alive_key} is gone)"
                self._failure = (f"remote plant did not answer block {k} {when} "
                                 f"(samples {k}..{k + n - 1} on {self.u_key})")
                self._answered_late = False
                raise DriverError(self._failure)
            self._recent.append(k)
        h, payload, t_arrival = item
        if h.flags & (FLAG_ERROR | FLAG_NOT_OPEN):
            self._counts["plant_errors"] += 1
            msg = payload[HEADER.size:].decode(errors="replace")
            self._failure = f"remote plant failed block {k}: {msg}"
            raise DriverError(self._failure)
        if h.n != n or out.shape[0] != n:
            self._failure = f"remote plant answered block {k} with {h.n} samples, expected {n} (out has {out.shape[0]})"
            raise DriverError(self._failure)
        out[:] = np.frombuffer(payload, DTYPES[h.itemsize], n, HEADER.size)
        c = self._counts
        c["blocks"] += 1
        if h.flags & FLAG_GAP_FILLED:
            c["plant_gap_blocks"] += 1
        if h.flags & FLAG_REPLAYED:
            c["replayed_blocks"] += 1
        rtt = t_arrival - t_sent
        self._rtt_last = rtt
        self._rtt_max = max(self._rtt_max, rtt)
        self._rtt_sum += rtt
        self._failure = None
        self._answered_late = False

    def health(self) -> DriverHealth:
        """Counters of lost, late, duplicated and out-of-order blocks, round trips, plant liveness."""
        c = self._counts
        details: dict[str, Any] = dict(c)
        details["plant_alive"] = self._plant_alive
        details["round_trip_us_last"] = self._rtt_last * 1e6
        details["round_trip_us_max"] = self._rtt_max * 1e6
        details["round_trip_us_mean"] = self._rtt_sum / c["blocks"] * 1e6 if c["blocks"] else math.nan
        details["plant"] = dict(self._plant_info)
        if self._session is None:
            return DriverHealth(ok=False, message="remote driver is closed", details=details)
        if not self._plant_alive:
            return DriverHealth(ok=False, message=f"remote plant is gone (no liveliness token on {self.alive_key})",
                                details=details)
        if self._failure is not None:
            return DriverHealth(ok=False, message=self._failure, details=details)
        return DriverHealth(ok=True, message=f"remote plant on {self.u_key}", details=details)
