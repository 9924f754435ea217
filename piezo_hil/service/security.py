"""Access control of the daemon's Zenoh interface, built from ``[security]`` in the daemon config.

Zenoh does the enforcing; this module only writes its configuration:

- authentication, ``transport/auth/usrpwd``: a session that connects to the daemon must
  present a user name and password listed in ``security.dictionary_file`` (one
  ``user:password`` per line, Zenoh's own format). Zenoh checks them when the transport
  opens, so a session without valid credentials does not connect at all: it sees no
  telemetry, no status, no liveliness token, and its commands reach nothing;
- authorisation, ``access_control``: everything is denied by default; users listed in
  ``security.operators`` may query ``piezo/<rig>/cmd`` (and get its replies), and every
  authenticated user (with ``security.observers_read``, the default) or only the
  operators may subscribe to ``telemetry`` and ``status``, see the ``alive`` token, and
  list and fetch ``runs``; operators and ``security.archivers`` may confirm a run archived.
  A denied command query is dropped by Zenoh before the daemon sees it: the client gets
  no reply.

The access rules match the user name that *authenticated to the daemon*: they apply to
sessions that connect to the daemon's ``listen`` endpoints. Behind a zenohd router the
daemon sees only the router, so there the router's own configuration must hold the rules:
:func:`lab_access_control` builds them for every rig (``piezo-hil router``, :mod:`piezo_hil.service.router`).

The daemon's own credentials (``security.user`` / ``password_file``), for a router or
peer that requires them, are used with or without ``security.enabled``. Dictionary and
password files that other users may read or write are refused.

Clients pass their credentials with :func:`client_options` (``Client(user=..., password=...)``,
``piezo-hil send --user NAME --password-file FILE``, or the environment variables
:data:`USER_ENV`, :data:`PASSWORD_FILE_ENV`, :data:`PASSWORD_ENV`).

Examples
--------
>>> rules = access_control("lab1", ["alice"])
>>> rules["default_permission"], [p["subjects"] for p in rules["policies"]]
('deny', [['authenticated'], ['operators'], ['operators']])
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from piezo_hil.errors import ConfigError

__all__ = [
    "USER_ENV",
    "PASSWORD_FILE_ENV",
    "PASSWORD_ENV",
    "read_dictionary",
    "read_password",
    "access_control",
    "lab_access_control",
    "session_options",
    "client_options",
    "client_credentials",
]

USER_ENV = "PIEZO_HIL_USER"
"""Environment variable: the client's Zenoh user name."""
PASSWORD_FILE_ENV = "PIEZO_HIL_PASSWORD_FILE"
"""Environment variable: a file holding the client's password (first line)."""
PASSWORD_ENV = "PIEZO_HIL_PASSWORD"
"""Environment variable: the client's password itself (prefer the file: the environment leaks)."""

_OBSERVE_IN = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_OBSERVE_OUT = ["put", "liveliness_token"]
_CLAIMS = ["liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def _read_secret(p: Path, what: str) -> str:
    """The text of a file holding secrets; refused if other users may read or write it."""
    try:
        mode = p.stat().st_mode
        if mode & 0o077:
            raise ConfigError(f"{what} {p}: mode {mode & 0o777:04o} lets other users read or write it; "
                              f"it holds passwords: chmod 600 {p}")
        return p.read_text()
    except OSError as err:
        raise ConfigError(f"{what} {p}: cannot read ({err.strerror or err})") from None


def read_dictionary(path: str | os.PathLike) -> dict[str, str]:
    """The ``user:password`` lines of a Zenoh usrpwd dictionary file (blank lines skipped).

    Raises
    ------
    ConfigError
        If the file cannot be read or other users may read or write it (any of the mode
        bits ``0o077``), a line has no ``:`` or an empty user or password, a user appears
        twice, or there is no user at all.
    """
    p = Path(path)
    text = _read_secret(p, "security.dictionary_file")
    users: dict[str, str] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ConfigError(f"security.dictionary_file {p}, line {n}: expected user:password")
        if user in users:
            raise ConfigError(f"security.dictionary_file {p}, line {n}: user {user!r} listed twice")
        users[user] = password
    if not users:
        raise ConfigError(f"security.dictionary_file {p}: no user:password line")
    return users


def read_password(path: str | os.PathLike, what: str = "password file") -> str:
    """The first line of a password file, without its line ending.

    Raises
    ------
    ConfigError
        If the file cannot be read, other users may read or write it (any of the mode
        bits ``0o077``), or its first line is empty.
    """
    p = Path(path)
    text = _read_secret(p, what)
    password = text.splitlines()[0].strip() if text.strip() else ""
    if not password:
        raise ConfigError(f"{what} {p}: the first line (the password) is empty")
    return password


def access_control(rig: str, operators: Sequence[str], observers_read: bool = True,
                   archivers: Sequence[str] = ()) -> dict[str, Any]:
    """Zenoh's ``access_control`` block for one rig (deny by default).

    Parameters
    ----------
    rig : str
        Keys ``piezo/<rig>/...``.
    operators : sequence of str
        User names allowed to query ``cmd``; they may also observe.
    observers_read : bool
        Every authenticated session may read telemetry, status and the token, list the
        runs and fetch them (True), or only the operators (False).
    archivers : sequence of str
        Users besides the operators allowed to confirm a run archived (``runs/*/archived``),
        which lets retention delete it on the rig.
    """
    if not operators:
        raise ConfigError("security.operators: at least one user must be allowed to send commands")
    prefix = f"piezo/{rig}"
    rules = [
        {"id": "observe-in", "permission": "allow", "flows": ["ingress"], "messages": _OBSERVE_IN,
         "key_exprs": [f"{prefix}/**"]},
        # another daemon's token for this rig must reach this one (it faults: piezo_hil.daemon)
        {"id": "rig-claims", "permission": "allow", "flows": ["ingress", "egress"], "messages": _CLAIMS,
         "key_exprs": [f"{prefix}/alive"]},
        {"id": "observe-out", "permission": "allow", "flows": ["egress"], "messages": _OBSERVE_OUT,
         "key_exprs": [f"{prefix}/telemetry", f"{prefix}/status", f"{prefix}/alive"]},
        {"id": "command-in", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [f"{prefix}/cmd"]},
        {"id": "command-out", "permission": "allow", "flows": ["egress"], "messages": ["reply", "declare_queryable"],
         "key_exprs": [f"{prefix}/cmd"]},
        # discovery of every rig at once (an archive, `piezo-hil runs --connect`): only this rig answers
        {"id": "discover-in", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_query", "query"],
         "key_exprs": ["piezo/*/alive", "piezo/*/runs"]},
        # runs: list and fetch (service.runs); confirming one archived lets retention delete it
        {"id": "runs-in", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [f"{prefix}/runs", f"{prefix}/runs/*"]},
        {"id": "runs-out", "permission": "allow", "flows": ["egress"], "messages": ["reply", "declare_queryable"],
         "key_exprs": [f"{prefix}/runs", f"{prefix}/runs/*"]},
        {"id": "archive-in", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [f"{prefix}/runs/*/archived"]},
        {"id": "archive-out", "permission": "allow", "flows": ["egress"], "messages": ["reply", "declare_queryable"],
         "key_exprs": [f"{prefix}/runs/*/archived"]},
    ]
    subjects = [{"id": "operators", "usernames": list(operators)}]
    confirmers = ["operators"]
    if archivers:
        subjects.append({"id": "archivers", "usernames": list(archivers)})
        confirmers.append("archivers")
    observers = ["operators"]
    if observers_read:
        subjects.insert(0, {"id": "authenticated"})  # usrpwd admits no one else
        observers = ["authenticated"]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": [{"rules": ["observe-in", "observe-out", "rig-claims", "discover-in", "runs-in", "runs-out"],
                      "subjects": observers},
                     {"rules": ["command-in", "command-out"], "subjects": ["operators"]},
                     {"rules": ["archive-in", "archive-out", "discover-in", "runs-in", "runs-out", "observe-in",
                                "observe-out"],
                      "subjects": confirmers}],
    }


def lab_access_control(operators: Sequence[str], daemons: Sequence[str],
                       observers_read: bool = True, archivers: Sequence[str] = ()) -> dict[str, Any]:
    """Zenoh's ``access_control`` block of a lab router serving every rig (deny by default).

    Parameters
    ----------
    operators : sequence of str
        Users who may query ``piezo/*/cmd`` on every rig; they may also observe.
    daemons : sequence of str
        Users rig daemons log in as: user ``D`` may publish ``piezo/D/telemetry`` and
        ``status``, hold the token ``piezo/D/alive``, and answer ``piezo/D/cmd`` and
        ``piezo/D/runs/**`` (the archive's keys), for its own rig ``D`` only.
    observers_read : bool
        Every authenticated session may subscribe to telemetry and status, see the tokens,
        list and fetch the runs (``piezo/*/runs``, ``piezo/*/runs/<name>``) (True), or only
        the operators (False). Nobody but a rig's daemon may publish on its keys or declare
        its token.
    archivers : sequence of str
        Users besides the operators who may confirm a run archived
        (``piezo/*/runs/<name>/archived``, which lets the rig's retention delete it).

    Examples
    --------
    >>> rules = lab_access_control(["alice"], ["rig1"])
    >>> [p["subjects"] for p in rules["policies"]]
    [['authenticated'], ['operators'], ['operators'], ['daemons'], ['daemon-rig1']]
    """
    if not operators:
        raise ConfigError("security.operators: at least one user must be allowed to send commands")
    if not daemons:
        raise ConfigError("security.daemons: at least one user rig daemons log in as")
    observed = ["piezo/*/telemetry", "piezo/*/status", "piezo/*/alive"]
    rules = [
        {"id": "observe-in", "permission": "allow", "flows": ["ingress"], "messages": _OBSERVE_IN,
         "key_exprs": observed},
        {"id": "observe-out", "permission": "allow", "flows": ["egress"], "messages": _OBSERVE_OUT,
         "key_exprs": observed},
        {"id": "runs-in", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": ["piezo/*/runs", "piezo/*/runs/*"]},
        {"id": "runs-out", "permission": "allow", "flows": ["egress"], "messages": ["reply"],
         "key_exprs": ["piezo/*/runs", "piezo/*/runs/*"]},
        {"id": "archive-in", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": ["piezo/*/runs/*/archived"]},
        {"id": "archive-out", "permission": "allow", "flows": ["egress"], "messages": ["reply"],
         "key_exprs": ["piezo/*/runs/*/archived"]},
        {"id": "command-in", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": ["piezo/*/cmd"]},
        {"id": "command-out", "permission": "allow", "flows": ["egress"], "messages": ["reply"],
         "key_exprs": ["piezo/*/cmd"]},
    ]
    subjects = [{"id": "operators", "usernames": list(operators)}]
    observers = ["operators"]
    if observers_read:
        subjects.insert(0, {"id": "authenticated"})  # usrpwd admits no one else
        observers = ["authenticated"]
    # what reaches every daemon: subscriptions (a daemon sends only what someone listens to)
    # and the runs queries (a wildcard one lists every rig's runs); commands only by name below
    rules.append({"id": "daemon-out", "permission": "allow", "flows": ["egress"], "messages": ["declare_subscriber"],
                  "key_exprs": ["piezo/**"]})
    rules.append({"id": "daemon-runs-out", "permission": "allow", "flows": ["egress"], "messages": ["query"],
                  "key_exprs": ["piezo/*/runs/**"]})
    subjects.append({"id": "daemons", "usernames": list(daemons)})
    confirmers = ["operators"]
    if archivers:
        subjects.append({"id": "archivers", "usernames": list(archivers)})
        confirmers.append("archivers")
    policies = [{"rules": ["observe-in", "observe-out", "runs-in", "runs-out"], "subjects": observers},
                {"rules": ["command-in", "command-out"], "subjects": ["operators"]},
                {"rules": ["archive-in", "archive-out", "observe-in", "observe-out", "runs-in", "runs-out"],
                 "subjects": confirmers},
                {"rules": ["daemon-out", "daemon-runs-out"], "subjects": ["daemons"]}]
    for user in daemons:
        p = f"piezo/{user}"
        rules += [
            {"id": f"serve-in-{user}", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
             "key_exprs": [f"{p}/telemetry", f"{p}/status"]},
            {"id": f"answer-in-{user}", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_queryable", "reply"], "key_exprs": [f"{p}/cmd", f"{p}/runs/**"]},
            {"id": f"command-out-{user}", "permission": "allow", "flows": ["egress"], "messages": ["query"],
             "key_exprs": [f"{p}/cmd"]},
            # its token, its start-up query for another daemon of this rig, and another's claim
            {"id": f"claims-{user}", "permission": "allow", "flows": ["ingress", "egress"], "messages": _CLAIMS,
             "key_exprs": [f"{p}/alive"]},
        ]
        subjects.append({"id": f"daemon-{user}", "usernames": [user]})
        policies.append({"rules": [f"serve-in-{user}", f"answer-in-{user}", f"command-out-{user}", f"claims-{user}"],
                         "subjects": [f"daemon-{user}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def session_options(config) -> dict[str, Any]:
    """Zenoh ``path -> value`` settings of the daemon's session: ``zenoh.options`` plus security.

    Parameters
    ----------
    config : DaemonConfig
        If ``security.user`` is set, its password file is read: the daemon presents these
        credentials when it connects to a router or peer that requires authentication,
        with or without ``security.enabled``. With ``security.enabled`` the dictionary
        file is read too (every operator must be in it) and access control is applied.

    Raises
    ------
    ConfigError
        Unreadable or malformed files, files other users may read, an operator missing
        from the dictionary, or ``zenoh.options`` setting the same paths.
    """
    options = dict(config.zenoh.options)
    sec = config.security
    owned = (["transport/auth/usrpwd"] if sec.enabled or sec.user is not None else []) + (
        ["access_control"] if sec.enabled else [])
    for path in owned:
        if any(k == path or k.startswith(path + "/") for k in options):
            raise ConfigError(f"zenoh.options: {path} is set by [security]; remove it from zenoh.options")
    auth: dict[str, Any] = {}
    if sec.enabled:
        users = read_dictionary(sec.dictionary_file)
        missing = [u for u in sec.operators if u not in users]
        if missing:
            raise ConfigError(f"security.operators: {missing} not in security.dictionary_file "
                              f"{sec.dictionary_file} (users there: {sorted(users)})")
        auth["dictionary_file"] = str(Path(sec.dictionary_file).resolve())
        missing = [u for u in sec.archivers if u not in users]
        if missing:
            raise ConfigError(f"security.archivers: {missing} not in security.dictionary_file "
                              f"{sec.dictionary_file} (users there: {sorted(users)})")
        options["access_control"] = access_control(config.rig, sec.operators, sec.observers_read, sec.archivers)
    if sec.user is not None:
        auth["user"] = sec.user
        auth["password"] = read_password(sec.password_file, "security.password_file")
    if auth:
        options["transport/auth/usrpwd"] = auth
    return options


def client_options(user: str, password: str) -> dict[str, Any]:
    """Zenoh settings that make a client session authenticate as ``user``."""
    if not user or ":" in user:
        raise ConfigError(f"user {user!r}: must be non-empty and contain no ':'")
    if not password:
        raise ConfigError(f"user {user!r}: empty password")
    return {"transport/auth/usrpwd": {"user": user, "password": password}}


def client_credentials(user: str | None = None, password_file: str | os.PathLike | None = None,
                       environ: Mapping[str, str] | None = None) -> tuple[str, str] | None:
    """The client's ``(user, password)`` from arguments, else the environment; None without a user.

    ``user`` falls back to :data:`USER_ENV`; the password comes from ``password_file``,
    else the file named by :data:`PASSWORD_FILE_ENV`, else :data:`PASSWORD_ENV`.

    Raises
    ------
    ConfigError
        A user without a password (or a password without a user), or an unreadable file.
    """
    env = os.environ if environ is None else environ
    user = user or env.get(USER_ENV) or None
    pw_file = password_file or env.get(PASSWORD_FILE_ENV) or None
    if user is None:
        if password_file is not None:
            raise ConfigError(f"--password-file without --user (or {USER_ENV})")
        return None
    if pw_file is not None:
        return user, read_password(pw_file)
    password = env.get(PASSWORD_ENV)
    if not password:
        raise ConfigError(f"user {user!r} has no password: give --password-file, {PASSWORD_FILE_ENV} or {PASSWORD_ENV}")
    return user, password
