"""``piezo-hil plant``: serve a plant (default: the simulated cantilever) to a ``remote`` driver.

The plant process hosts any registered driver (``--driver``, default ``sim``,
options from ``--config``) and answers the block protocol of
:mod:`piezo_hil.blockproto` on ``piezo/<rig>/plant/...``: each ``u`` block of
voltages is run through the hosted driver and answered with a ``y`` block of
deflections for the same samples. A daemon with ``[driver] name = "remote"``
then runs its loop against it exactly as against a real-time target.

Per block, in arrival order (one Zenoh callback at a time):

- a block of an unknown stream is answered ``NOT_OPEN`` (a restarted plant, or
  another loop took over; the remote driver opens a new stream);
- a repeated block already simulated is answered from a small cache
  (``REPLAYED``) without advancing the physics;
- a block that skips samples (the loop lost some) first holds the last voltage
  over the missing samples, as a DAC holds its output, then is answered with
  ``GAP_FILLED``; gaps longer than ``--max-gap-ms`` are refused (``ERROR``);
- a :class:`~piezo_hil.errors.DriverError` of the hosted driver (e.g. an
  injected sim fault) is answered ``ERROR`` with its message.

Example, two terminals::

    piezo-hil plant --listen tcp/127.0.0.1:7448
    piezo-hil serve --config configs/daemon_remote.toml
"""

from __future__ import annotations

import json
import logging
import math
import secrets
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from piezo_hil.edges import strictjson
from piezo_hil.service.blockproto import (
    FLAG_ERROR,
    FLAG_GAP_FILLED,
    FLAG_NOT_OPEN,
    FLAG_REPLAYED,
    HEADER,
    decode_header,
    encode_plant_block,
    message_block,
    plant_key,
)
from piezo_hil.edges.driver import Driver
from piezo_hil.errors import ConfigError, DriverError
from piezo_hil.paths import read_toml
from piezo_hil.logs import SERVICE, Throttle

__all__ = ["PlantServer", "load_plant_options"]

_CACHE_BLOCKS = 8

log = logging.getLogger(SERVICE)


class PlantServer:
    """Answers the remote block protocol with a hosted driver.

    Parameters
    ----------
    driver : Driver
        The plant (typically the ``sim`` driver); opened on the loop's ``open`` request.
    session : zenoh.Session
        An open session; the server declares its keys on :meth:`start`.
    rig : str
        Keys are ``piezo/<rig>/plant/{u,y,ctl,alive}``.
    max_gap_s : float
        Longest run of missing samples the plant bridges by holding the last voltage (s).
    """

    def __init__(self, driver: Driver, session, rig: str = "sim", *, max_gap_s: float = 1.0) -> None:
        if not (math.isfinite(max_gap_s) and max_gap_s >= 0.0):
            raise ConfigError(f"max_gap_s: {max_gap_s!r} must be finite and >= 0")
        self.driver = driver
        self.rig = rig
        self._session = session
        self._max_gap_s = float(max_gap_s)
        self._lock = threading.Lock()
        self._stream: int | None = None
        self._fs = 0.0
        self._block_size = 0
        self._next: int | None = None
        self._last_u = 0.0
        self._stalled = False
        self._warm = False
        self._cache: OrderedDict[int, bytes] = OrderedDict()
        self._u = np.zeros(0)
        self._y = np.zeros(0)
        self._decls: list[Any] = []
        self._error_throttle = Throttle()
        self.stats = dict.fromkeys(
            ("opens", "blocks", "samples", "gap_blocks", "gap_samples", "replayed_blocks", "errors",
             "not_open_blocks", "bad_payloads", "ignored_while_stalled"), 0)

    @property
    def stream(self) -> int | None:
        """The open stream id, or None."""
        return self._stream

    def start(self) -> None:
        """Declare the ``u`` subscriber, ``y`` publisher, ``ctl`` queryable, then the ``alive`` token."""
        import zenoh

        s = self._session
        self._pub = s.declare_publisher(plant_key(self.rig, "y"), express=True,
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        priority=zenoh.Priority.REAL_TIME, reliability=zenoh.Reliability.RELIABLE)
        self._decls = [
            self._pub,
            s.declare_subscriber(plant_key(self.rig, "u"), self._on_u),
            s.declare_queryable(plant_key(self.rig, "ctl"), self._on_ctl),
        ]
        # last, so a loop that sees the token finds everything else declared
        self._token = s.liveliness().declare_token(plant_key(self.rig, "alive"))

    def stop(self) -> None:
        """Withdraw the token first, then the keys, then close the hosted driver (0 V)."""
        token = getattr(self, "_token", None)
        if token is not None:
            token.undeclare()
            self._token = None
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls = []
        with self._lock:
            if self._stream is not None:
                self._stream = None
                self.driver.close()

    # ------------------------------------------------------------------ blocks

    def _on_u(self, sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            h = decode_header(payload)
        except ValueError:
            with self._lock:
                self.stats["bad_payloads"] += 1
            return
        with self._lock:
            if self._stalled:
                self.stats["ignored_while_stalled"] += 1
                return
            reply = self._serve(h, payload)
            self._pub.put(reply)

    def _serve(self, h, payload: bytes) -> bytes:
        st = self.stats
        k, n = h.first_sample, h.n
        if self._stream is None or h.stream != self._stream:
            st["not_open_blocks"] += 1
            return message_block(h.stream, k, FLAG_NOT_OPEN,
                                  f"the plant on {plant_key(self.rig, 'ctl')} has no open stream {h.stream} "
                                  "(it restarted, or another loop opened it); open the driver again")
        if n == 0 or n > self._block_size or h.flags:
            return self._error(h, f"block {k}: {n} samples with flags {h.flags}; expected 1 to "
                                  f"block_size={self._block_size} samples and no flags")
        flags = 0
        if self._next is not None and k < self._next:
            cached = self._cache.get(k)
            if cached is not None and decode_header(cached).n == n:
                st["replayed_blocks"] += 1
                return cached[:20] + (FLAG_REPLAYED).to_bytes(4, "little") + cached[24:]
            return self._error(h, f"block {k} is behind the plant (next sample {self._next}) "
                                  f"and not among the last {_CACHE_BLOCKS} blocks")
        if self._next is not None and k > self._next:
            gap = k - self._next
            if gap > self._max_gap_s * self._fs:
                return self._error(h, f"block {k} skips {gap} samples after sample {self._next - 1}, "
                                      f"more than max_gap_s={self._max_gap_s:g} s ({self._max_gap_s * self._fs:.0f})")
            try:
                self._hold(gap)
            except DriverError as exc:
                return self._error(h, str(exc))
            flags |= FLAG_GAP_FILLED
            st["gap_blocks"] += 1
            st["gap_samples"] += gap
        u, y = self._u[:n], self._y[:n]
        u[:] = np.frombuffer(payload, "<f8" if h.itemsize == 8 else "<f4", n, HEADER.size)
        try:
            self.driver.write_block(k, u)
            self._next = k + n
            self._last_u = float(u[-1])
            self.driver.read_block(k, y)
        except DriverError as exc:
            return self._error(h, str(exc))
        except Exception as exc:  # the plant keeps serving; the loop faults with the cause
            return self._error(h, f"{type(exc).__name__}: {exc}")
        st["blocks"] += 1
        st["samples"] += n
        reply = encode_plant_block(h.stream, k, y, flags, h.itemsize)
        self._cache[k] = reply
        if len(self._cache) > _CACHE_BLOCKS:
            self._cache.popitem(last=False)
        return reply

    def _hold(self, gap: int) -> None:
        """Run the missing samples with the last voltage held (output discarded)."""
        hold = self._u
        hold[:] = self._last_u
        while gap > 0:
            m = min(gap, self._block_size)
            self.driver.write_block(self._next, hold[:m])
            self.driver.read_block(self._next, self._y[:m])
            self._next += m
            gap -= m

    def _error(self, h, text: str) -> bytes:
        self.stats["errors"] += 1
        self._error_throttle.log(log, logging.WARNING, "block %d of stream %d answered ERROR: %s", h.first_sample,
                                 h.stream, text)
        return message_block(h.stream, h.first_sample, FLAG_ERROR, text)

    # ------------------------------------------------------------------ control

    def _on_ctl(self, query) -> None:
        try:
            req = strictjson.loads(query.payload.to_bytes() if query.payload is not None else b"")
            if not isinstance(req, dict):
                raise ValueError("expected a JSON object")
            op = req.get("op")
            log.debug("ctl request %r", op)
            handler = getattr(self, f"_op_{op}", None) if isinstance(op, str) else None
            if handler is None:
                reply = {"ok": False, "error": f"op: unknown operation {op!r}; expected one of "
                                                f"{sorted(n[4:] for n in dir(self) if n.startswith('_op_'))}"}
            else:
                with self._lock:
                    reply = handler(req)
        except ValueError as exc:
            reply = {"ok": False, "error": f"request is not a JSON object: {exc}"}
        except (ConfigError, DriverError) as exc:
            reply = {"ok": False, "error": str(exc)}
        except Exception as exc:
            reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        query.reply(plant_key(self.rig, "ctl"), json.dumps(reply, default=str))

    def _op_open(self, req: dict) -> dict:
        fs = req.get("sample_rate_hz")
        bs = req.get("block_size")
        if not isinstance(fs, (int, float)) or isinstance(fs, bool) or not math.isfinite(fs) or fs <= 0:
            return {"ok": False, "error": f"sample_rate_hz: {fs!r} must be a finite number > 0"}
        if not isinstance(bs, int) or isinstance(bs, bool) or bs < 1:
            return {"ok": False, "error": f"block_size: {bs!r} must be an integer >= 1"}
        if self._stream is not None:
            self._stream = None
            self.driver.close()
        if not self._warm:
            self._warm_up(float(fs), bs)
        self.driver.open(float(fs), bs)  # DriverError -> {"ok": false}
        self._fs, self._block_size = float(fs), bs
        self._u, self._y = np.zeros(bs), np.zeros(bs)
        self._next, self._last_u = None, 0.0
        self._cache.clear()
        self._stream = secrets.randbits(32)
        self.stats["opens"] += 1
        log.info("stream %d open: driver %r at %g Hz, %d-sample blocks", self._stream, self.driver.name, self._fs, bs)
        return {"ok": True, "stream": self._stream, "driver": self.driver.name,
                "self_clocked": bool(self.driver.self_clocked), "sample_rate_hz": self._fs, "block_size": bs}

    def _warm_up(self, fs: float, bs: int) -> None:
        """Run one 0 V block through a throw-away open, so the first real block is not late.

        The sim driver compiles (or loads) its numba kernel on its first block, which
        takes far longer than a block timeout; the reopen that follows resets the plant.
        """
        self.driver.open(fs, bs)
        try:
            zeros = np.zeros(bs)
            self.driver.write_block(0, zeros)
            self.driver.read_block(0, np.zeros(bs))
        finally:
            self.driver.close()
        self._warm = True

    def _op_close(self, req: dict) -> dict:
        stream = req.get("stream")
        if self._stream is not None and (stream is None or stream == self._stream):
            self._stream = None
            self.driver.close()
        return {"ok": True}

    def _op_health(self, req: dict) -> dict:
        h = self.driver.health()
        return {"ok": True, "open": self._stream is not None, "stream": self._stream, "stalled": self._stalled,
                "next_sample": self._next, "stats": dict(self.stats),
                "driver": {"name": self.driver.name, "ok": h.ok, "message": h.message, "details": h.details}}

    def _op_stall(self, req: dict) -> dict:
        enabled = req.get("enabled", True)
        if not isinstance(enabled, bool):
            return {"ok": False, "error": f"enabled: {enabled!r} must be true or false"}
        self._stalled = enabled
        return {"ok": True, "stalled": enabled}

    def _op_inject(self, req: dict) -> dict:
        inject = getattr(self.driver, "inject", None)
        if inject is None:
            return {"ok": False, "error": f"driver {self.driver.name!r} has no fault injection"}
        params = {k: v for k, v in req.items() if k not in ("op", "fault")}
        spec = inject(req.get("fault"), **params)  # ConfigError -> {"ok": false}
        return {"ok": True, "fault": spec.model_dump() if hasattr(spec, "model_dump") else str(spec)}

    def _op_clear_faults(self, req: dict) -> dict:
        clear = getattr(self.driver, "clear_faults", None)
        if clear is None:
            return {"ok": False, "error": f"driver {self.driver.name!r} has no fault injection"}
        clear(req.get("fault"))
        return {"ok": True}


# --------------------------------------------------------------------------- command line


def load_plant_options(path: str | Path | None) -> dict[str, Any]:
    """Options of the hosted driver from a TOML file (None: the driver's defaults).

    For the ``sim`` driver a cantilever file such as ``configs/sim_cantilever.toml``
    is such a file (its ``seed`` and parameter sections are sim options). A relative
    ``config`` entry is resolved against the file's folder.

    Raises
    ------
    ConfigError
        Unreadable file or invalid TOML.
    """
    if path is None:
        return {}
    path = Path(path)
    data = read_toml(path, f"plant --config {path}")
    cfg = data.get("config")
    if isinstance(cfg, str) and not Path(cfg).is_absolute():
        data["config"] = str((path.resolve().parent / cfg).resolve())
    return data
