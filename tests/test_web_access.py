"""The console's origin check and its ``--listen`` parsing."""

from __future__ import annotations

import argparse
import socket

import pytest

from piezo_hil.apps.web.access import origin_allowed
from piezo_hil.cli.web import host_port


@pytest.mark.parametrize("origin, host", [
    ("http://127.0.0.1:8080", "127.0.0.1:8080"),
    ("http://localhost:8080", "localhost:8080"),
    ("http://[::1]:8080", "[::1]:8080"),
    ("http://192.168.1.20:9000", "192.168.1.20:9000"),
    (f"http://{socket.gethostname()}:8080", f"{socket.gethostname()}:8080"),
    (None, "127.0.0.1:8080"),  # not a browser: no cross-site request to guard against
])
def test_the_pages_own_origin_is_allowed(origin, host):
    assert origin_allowed(origin, host)


@pytest.mark.parametrize("origin, host", [
    ("http://evil.example", "127.0.0.1:8080"),                 # another site
    ("http://127.0.0.1:9999", "127.0.0.1:8080"),               # another port
    ("http://evil.example:8080", "evil.example:8080"),         # a DNS name rebound onto this machine
    ("null", "127.0.0.1:8080"),                                # a sandboxed frame or a file:// page
    ("ftp://127.0.0.1:8080", "127.0.0.1:8080"),
    ("http://127.0.0.1:8080", None),
])
def test_other_origins_are_refused(origin, host):
    assert not origin_allowed(origin, host)


def test_an_alias_given_with_allow_origin_is_allowed():
    assert not origin_allowed("http://rig3.lab:8080", "rig3.lab:8080")
    assert origin_allowed("http://rig3.lab:8080", "rig3.lab:8080", ["RIG3.lab"])


def test_listen_takes_host_and_port():
    assert host_port("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert host_port("[::1]:8081") == ("::1", 8081)
    assert host_port("0.0.0.0:80") == ("0.0.0.0", 80)
    for bad in ("8080", "host:", ":8080", "host:0", "host:70000", "host:http"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected HOST:PORT"):
            host_port(bad)
