"""Who may use the console: the origin check, and the Zenoh identities pages act as.

- Origin: a browser sends ``Origin`` with every WebSocket handshake and POST. The console
  accepts only its own origin: ``Origin`` must equal ``http://<Host>`` and the host must be
  an address literal, ``localhost``, this machine's name, or one given with
  ``--allow-origin`` (so a page elsewhere, or a DNS name rebound onto this machine, cannot
  drive the rig through a lab user's browser). Requests without ``Origin`` (scripts) pass.
- Identities: without credentials on the command line and with a daemon that refuses
  anonymous sessions (``[security]`` on), each browser logs in with its Zenoh user name and
  password; the console opens Zenoh sessions as that user (Zenoh enforces what the user may
  do) and gives the browser a random session cookie. The password goes to Zenoh only: it
  is never stored, logged or sent back.
"""

from __future__ import annotations

import ipaddress
import secrets
import socket
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from urllib.parse import urlsplit

from piezo_hil.apps.web.link import RigLink

__all__ = ["origin_allowed", "Identity", "Logins", "COOKIE"]

COOKIE = "piezo_console"
"""Name of the session cookie of a logged-in browser (HttpOnly, SameSite=Strict)."""


def _local_names() -> set[str]:
    names = {"localhost"}
    for f in (socket.gethostname, socket.getfqdn):
        try:
            names.add(f().lower())
        except OSError:
            pass
    return names


def _is_address(host: str) -> bool:
    try:
        ipaddress.ip_address(host.strip("[]"))
        return True
    except ValueError:
        return False


def origin_allowed(origin: str | None, host: str | None, extra: Iterable[str] = ()) -> bool:
    """Whether a request with headers ``Origin: origin`` and ``Host: host`` comes from the console's own page.

    Examples
    --------
    >>> origin_allowed("http://127.0.0.1:8080", "127.0.0.1:8080")
    True
    >>> origin_allowed("http://evil.example", "127.0.0.1:8080")
    False
    >>> origin_allowed(None, "127.0.0.1:8080")
    True
    """
    if origin is None:
        return True
    if not host:
        return False
    parts = urlsplit(origin)
    if parts.scheme not in ("http", "https") or parts.netloc.lower() != host.lower():
        return False
    name = (parts.hostname or "").lower()
    return _is_address(name) or name in _local_names() or name in {e.lower() for e in extra}


class Identity:
    """The Zenoh user a page acts as, with one :class:`RigLink` per rig (opened on first use).

    Parameters
    ----------
    connect : sequence of str
        Zenoh endpoints.
    user, password : str, optional
        Credentials, or None for an anonymous session. The password is kept only until the
        links it may be needed for are open, in this object, never logged.
    """

    def __init__(self, connect: Sequence[str], user: str | None = None, password: str | None = None) -> None:
        self.connect = list(connect)
        self.user = user
        self._password = password
        self._links: dict[str, RigLink] = {}
        self._lock = threading.Lock()
        self.last_used = time.monotonic()

    def link(self, rig: str) -> RigLink:
        """The rig's link, opened now if needed (blocking; raises ``DaemonUnreachable``)."""
        with self._lock:
            self.last_used = time.monotonic()
            link = self._links.get(rig)
            if link is None or link.closed:
                link = RigLink(rig, self.connect, self.user, self._password)
                self._links[rig] = link
            return link

    def links(self) -> list[RigLink]:
        """The links opened so far."""
        with self._lock:
            return list(self._links.values())

    def close(self) -> None:
        """Close every link."""
        with self._lock:
            links, self._links = list(self._links.values()), {}
        for link in links:
            link.close()


class Logins:
    """The logged-in browsers: random cookie value -> :class:`Identity`."""

    def __init__(self, connect: Sequence[str]) -> None:
        self.connect = list(connect)
        self._by_token: dict[str, Identity] = {}
        self._lock = threading.Lock()

    def login(self, user: str, password: str, probe: Callable[[Identity], object]) -> tuple[str, Identity]:
        """Open an identity for ``user`` and check it with ``probe(identity)`` (raises when refused).

        Returns the new cookie value and the identity.
        """
        ident = Identity(self.connect, user, password)
        try:
            probe(ident)
        except BaseException:
            ident.close()
            raise
        token = secrets.token_urlsafe(32)
        with self._lock:
            self._by_token[token] = ident
        return token, ident

    def get(self, token: str | None) -> Identity | None:
        """The identity of a cookie value, or None."""
        if not token:
            return None
        with self._lock:
            return self._by_token.get(token)

    def logout(self, token: str | None) -> None:
        """Forget a cookie and close its sessions."""
        with self._lock:
            ident = self._by_token.pop(token or "", None)
        if ident is not None:
            ident.close()

    def close(self) -> None:
        """Close every login's sessions."""
        with self._lock:
            idents, self._by_token = list(self._by_token.values()), {}
        for ident in idents:
            ident.close()
