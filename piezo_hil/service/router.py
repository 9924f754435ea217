"""``piezo-hil router``: the lab's Zenoh router, with the access control of ``[security]`` applied there.

Daemons and clients connect to one address, the router's; it is Zenoh's own router (the
engine of ``zenohd``) opened in router mode from Python. Two kinds of config:

- a piezo-hil TOML (:mod:`piezo_hil.edges.routerconfig`): endpoints and ``[security]``; with
  security the router authenticates every session (Zenoh usrpwd, the ``dictionary_file``)
  and applies :func:`~piezo_hil.service.security.lab_access_control`: operators command
  every rig, every authenticated user observes, a rig's daemon user serves its own rig only.
  :func:`zenohd_config` writes the same settings as a zenohd config (JSON, which is JSON5);
- a zenohd JSON5 file, used as zenohd would use it (mode ``router``, or no mode; a
  ``transport/auth/usrpwd/dictionary_file`` in it is checked like piezo-hil's).

Examples
--------
::

    piezo-hil router --listen tcp/0.0.0.0:7447                  # an open router (no access control)
    piezo-hil router --config configs/router.toml               # the lab's, with [security]
    piezo-hil router --config configs/router.toml --print-zenohd > zenohd.json5 && zenohd -c zenohd.json5
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from piezo_hil.edges.routerconfig import DEFAULT_ROUTER_LISTEN, RouterConfig, load_router_config
from piezo_hil.errors import ConfigError
from piezo_hil.logs import SERVICE
from piezo_hil.service.security import lab_access_control, read_dictionary
from piezo_hil.service.zenoh_session import RECONNECT_MAX_MS, check_endpoint, session_config, zenoh_message

__all__ = ["Router", "router_options", "zenohd_config", "zenohd_text", "load_router", "JSON5_SUFFIXES"]

SESSIONS_POLL_S = 1.0
"""How often (s) the router logs the sessions that connected or left (from its admin space)."""

JSON5_SUFFIXES = (".json5", ".json")
"""``--config`` files read as zenohd configs; anything else is a piezo-hil router TOML."""

log = logging.getLogger(SERVICE)


def router_options(config: RouterConfig) -> dict[str, Any]:
    """The router's Zenoh ``path -> value`` settings beyond endpoints: ``options`` plus security.

    Raises
    ------
    ConfigError
        The dictionary file is unreadable, malformed or readable by others; an operator or
        a daemon user is missing from it; ``options`` set what ``[security]`` owns.
    """
    options = dict(config.zenoh.options)
    sec = config.security
    if not sec.enabled:
        return options
    for path in ("transport/auth/usrpwd", "access_control"):
        if any(k == path or k.startswith(path + "/") for k in options):
            raise ConfigError(f"zenoh.options: {path} is set by [security]; remove it from zenoh.options")
    users = read_dictionary(sec.dictionary_file)
    for what, names in (("operators", sec.operators), ("archivers", sec.archivers), ("daemons", sec.daemons)):
        missing = [u for u in names if u not in users]
        if missing:
            raise ConfigError(f"security.{what}: {missing} not in security.dictionary_file {sec.dictionary_file} "
                              f"(users there: {sorted(users)})")
    options["transport/auth/usrpwd"] = {"dictionary_file": str(Path(sec.dictionary_file).resolve())}
    options["access_control"] = lab_access_control(sec.operators, sec.daemons, sec.observers_read, sec.archivers)
    return options


def zenohd_config(config: RouterConfig) -> dict[str, Any]:
    """The zenohd config (nested, JSON5-ready) equivalent to ``piezo-hil router`` with ``config``."""
    paths: dict[str, Any] = {"mode": "router", "listen/endpoints": list(config.zenoh.listen),
                             "scouting/multicast/enabled": False, "scouting/gossip/enabled": False}
    if config.zenoh.connect:
        paths["connect/endpoints"] = list(config.zenoh.connect)
        paths["connect/retry"] = {"period_init_ms": 100, "period_max_ms": RECONNECT_MAX_MS,
                                  "period_increase_factor": 2}
    paths.update(router_options(config))
    out: dict[str, Any] = {}
    for path, value in paths.items():
        node = out
        *parents, leaf = path.split("/")
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return out


def zenohd_text(config: RouterConfig, source: str = "") -> str:
    """:func:`zenohd_config` as a readable JSON5 file: a header comment, one rule, subject or policy a line."""
    head = ("// zenohd config, written by `piezo-hil router --print-zenohd`"
            + (f" from {source}" if source else "") + ":\n// the same router as `piezo-hil router --config "
            + (source or "FILE") + "` (docs/lab.md).\n")
    return head + _json5(zenohd_config(config), "") + "\n"


def _json5(value: Any, pad: str) -> str:
    inline = _inline(value)
    if not isinstance(value, (dict, list)) or len(inline) + len(pad) <= 110:
        return inline
    inner = pad + "  "
    if isinstance(value, list):
        return "[\n" + ",\n".join(inner + _json5(v, inner) for v in value) + ",\n" + pad + "]"
    return "{\n" + ",\n".join(f"{inner}{_key(k)}: {_json5(v, inner)}" for k, v in value.items()) + ",\n" + pad + "}"


def _key(k: str) -> str:
    return k if k.isidentifier() else json.dumps(k)


def _inline(value: Any) -> str:
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_key(k)}: {_inline(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(_inline(v) for v in value) + "]"
    return json.dumps(value)


def _from_toml(path: Path | None, listen: list[str] | None):
    from piezo_hil.edges.routerconfig import router_config_from_dict

    config = load_router_config(path, listen) if path is not None else router_config_from_dict({}, listen=listen)
    z = config.zenoh
    conf = session_config(z.listen, z.connect or None, "router", router_options(config) or None)
    sec = config.security
    rules = (f"access control: operators {sec.operators}, archivers {sec.archivers}, daemons {sec.daemons}, "
             f"{'every authenticated user' if sec.observers_read else 'only operators'} observes"
             if sec.enabled else "no access control (any session may connect and command)")
    return conf, z.listen, rules


def _zenoh_config(data: dict[str, Any], path: Path):
    import zenoh

    try:
        return zenoh.Config.from_json5(json.dumps(data))
    except Exception as exc:
        raise ConfigError(f"router config {path}: {zenoh_message(exc)}") from None


def _from_json5(path: Path, listen: list[str] | None):
    import json5

    try:
        data = json5.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"router config {path}: cannot read ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise ConfigError(f"router config {path}: not valid JSON5 ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"router config {path}: a zenohd config is a JSON5 object, got {type(data).__name__}")
    mode = data.setdefault("mode", "router")
    if mode != "router":
        raise ConfigError(f"router config {path}: mode = {mode!r}; piezo-hil router runs a router "
                          "(set mode to \"router\" or leave it out)")
    _zenoh_config(data, path)  # zenoh's own check of every key and type first
    if listen:
        data["listen"] = {**(data.get("listen") or {}), "endpoints": list(listen)}
    data.setdefault("listen", {}).setdefault("endpoints", [DEFAULT_ROUTER_LISTEN])
    for what in ("listen", "connect"):
        for ep in (data.get(what) or {}).get("endpoints") or []:
            try:
                check_endpoint(what, ep)
            except ConfigError as err:
                raise ConfigError(f"router config {path}: {err}") from None
    usrpwd = ((data.get("transport") or {}).get("auth") or {}).get("usrpwd") or {}
    if isinstance(usrpwd, dict) and usrpwd.get("dictionary_file"):
        read_dictionary(usrpwd["dictionary_file"])  # mode 600 and the format, as for piezo-hil's own
    conf = _zenoh_config(data, path)
    acl = data.get("access_control") or {}
    rules = "access control from the file" if acl.get("enabled") else "no access control in the file"
    return conf, data["listen"]["endpoints"], rules


def load_router(path: str | Path | None = None, listen: list[str] | None = None):
    """The router's ``zenoh.Config``, its listen endpoints and a line saying what it enforces.

    Parameters
    ----------
    path : str or Path, optional
        A piezo-hil router TOML, or a zenohd JSON5 file (suffix in :data:`JSON5_SUFFIXES`);
        none: an open router on ``listen`` (default :data:`DEFAULT_ROUTER_LISTEN`).
    listen : list of str, optional
        ``--listen``: replaces the file's listen endpoints.

    Raises
    ------
    ConfigError
        Naming the file and what is wrong (a bad endpoint, key, value or security file).
    """
    p = None if path is None else Path(path)
    if p is not None and p.suffix.lower() in JSON5_SUFFIXES:
        return _from_json5(p, listen)
    return _from_toml(p, listen)


class Router:
    """A Zenoh router session serving until :meth:`stop` (or SIGINT / SIGTERM).

    Parameters
    ----------
    conf : zenoh.Config
        From :func:`load_router`.
    listen : list of str
        Shown in the serving line.
    rules : str
        What it enforces, shown in the serving line.
    """

    def __init__(self, conf, listen: list[str], rules: str) -> None:
        self._conf = conf
        self.listen = list(listen)
        self.rules = rules
        self._stop = threading.Event()
        self.started = threading.Event()

    def stop(self) -> None:
        """Ask :meth:`serve` to close the session and return."""
        self._stop.set()

    def _on_signal(self, signum, frame) -> None:
        log.info("signal %s: stopping the router", signal.Signals(signum).name)
        self._stop.set()

    @staticmethod
    def _log_sessions(session, known: dict[str, str]) -> dict[str, str]:
        """Log each session that connected or left since ``known`` (zid -> description); the new map.

        From the router's admin space (``@/<zid>/session/transport/unicast/**``): the remote
        session's id and mode, and its link's address.
        """
        found: dict[str, dict[str, Any]] = {}
        try:
            for reply in session.get(f"@/{session.zid()}/session/transport/unicast/**", timeout=1.0):
                if reply.ok is None:
                    continue
                parts = str(reply.ok.key_expr).split("/")
                info = json.loads(reply.ok.payload.to_bytes())
                entry = found.setdefault(parts[5], {})
                if len(parts) == 6:
                    entry["whatami"] = info.get("whatami", "?")
                else:
                    entry["from"] = info.get("dst")
        except Exception as exc:  # the admin space is a convenience: routing goes on without it
            log.debug("router sessions not read: %s", exc)
            return known
        now = {zid: f"{e.get('whatami', '?')} {zid} from {e.get('from', '?')}" for zid, e in found.items()}
        for zid in now.keys() - known.keys():
            log.info("session connected: %s", now[zid])
        for zid in known.keys() - now.keys():
            log.info("session left: %s", known[zid])
        return now

    def serve(self, install_signals: bool = True) -> int:
        """Open the router session and route until stopped; the exit status (0, or 1 if it cannot open)."""
        import zenoh

        try:
            session = zenoh.open(self._conf)
        except Exception as exc:
            print(f"piezo-hil router: cannot open the router on {self.listen}: {zenoh_message(exc)}",
                  file=sys.stderr, flush=True)
            return 1
        previous = {}
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, self._on_signal)
        try:
            print(f"piezo-hil router: serving the lab on {', '.join(self.listen)}; {self.rules}; "
                  f"zenoh id {session.zid()}", flush=True)
            self.started.set()
            known: dict[str, str] = {}
            while not self._stop.wait(SESSIONS_POLL_S):
                known = self._log_sessions(session, known)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            session.close()
        print("piezo-hil router: stopped", flush=True)
        return 0
