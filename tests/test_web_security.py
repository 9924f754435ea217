"""The console with ``[security]`` on: each browser logs in as its Zenoh user; observers cannot command.

A real daemon with user/password authentication and access control, and ``piezo-hil web``
started without credentials: the daemon refuses its anonymous session, so the page asks for
a user name and password and the console opens Zenoh sessions as that user. Zenoh enforces
the rest: an observer sees status and telemetry but its commands never reach the daemon.
No password reaches the page (HTML, WebSocket frames, replies) or the console's log.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from piezo_hil.service.client import Client
from piezo_hil.testing import ConsoleProcess
from tests.conftest import ROOT, DaemonProcess, daemon_config, free_port, wait_for
from tests.web_helpers import PageProbe, artifacts

MODULE = "test_web_security"
USERS = {"operator": "op-Secret-7781", "viewer": "view-Secret-5530"}


def _secret_file(path, text: str):
    path.write_text(text)
    path.chmod(0o600)
    return path


@pytest.fixture(scope="module")
def secured(tmp_path_factory, browser):
    art = artifacts(MODULE)
    tmp = tmp_path_factory.mktemp("websec")
    _secret_file(tmp / "users.txt", "".join(f"{u}:{p}\n" for u, p in USERS.items()))
    port = free_port()
    name = f"ws{port}"
    cfg = daemon_config(tmp, name, port, {"security": {"enabled": True, "dictionary_file": str(tmp / "users.txt"),
                                                       "operators": ["operator"]}})
    daemon = DaemonProcess(cfg, log_path=art / "daemon.log")
    console = None
    try:
        daemon.wait_serving()
        console = ConsoleProcess(name, f"tcp/127.0.0.1:{port}", free_port(), "--log-level", "debug",
                                 log_path=art / "console.log", cwd=ROOT)
        console.wait_serving(60)
        op = Client(name, f"tcp/127.0.0.1:{port}", user="operator", password=USERS["operator"])
        try:
            yield SimpleNamespace(daemon=daemon, console=console, op=op, name=name, art=art, port=port, tmp=tmp)
        finally:
            op.close()
    finally:
        rcs = [console.stop() if console is not None else 0, daemon.stop()]
    assert rcs == [0, 0], f"exit status of console, daemon: {rcs}"


def _login(browser, url: str, user: str, password: str) -> PageProbe:
    probe = PageProbe(browser, url)
    probe.page.wait_for_selector("#login-form", state="visible", timeout=15_000)
    probe.page.fill("#login-user", user)
    probe.page.fill("#login-password", password)
    probe.page.click("#login-send")
    return probe


def test_a_wrong_password_is_refused_with_its_reason(secured, browser, request):
    probe = _login(browser, secured.console.url, "operator", "not-the-password")
    try:
        probe.wait_js("document.getElementById('login-error').textContent.length > 0", what="the login's error")
        error = probe.page.inner_text("#login-error")
        assert "authentication failed" in error and "'operator'" in error, error
        assert "not-the-password" not in probe.page.content()
    finally:
        probe.shot(secured.art / f"{request.node.name}.png")
        probe.close()


def test_an_observer_sees_everything_and_cannot_command(secured, browser, request):
    before = secured.op.status()
    probe = _login(browser, secured.console.url, "viewer", USERS["viewer"])
    try:
        probe.wait_text("state", lambda t: t == "disarmed", what="the status for the observer")
        wait_for(lambda: probe.page.evaluate("window.piezoConsole.frames()") > 10, 15, "telemetry for the observer")
        probe.page.click("[data-testid=arm]")
        reply = probe.wait_reply("arm")
        assert reply.startswith("arm: refused") and "among the daemon's security.operators" in reply, reply
        probe.page.click("[data-testid=step-send]")
        assert "security.operators" in probe.wait_reply("step")
        probe.page.click("[data-testid=disarm]")
        assert probe.wait_reply("disarm").startswith("disarm: refused")
        assert probe.errors == [], probe.errors
    finally:
        probe.shot(secured.art / f"{request.node.name}.png")
        probe.close()
    after = secured.op.status()
    assert after["state"] == "disarmed" and after["run"] is None
    received = after["loop"]["commands"]["received"] - before["loop"]["commands"]["received"]
    assert received == 1, "none of the observer's commands reached the daemon (1: the operator's status)"


def test_an_operator_commands_and_no_secret_reaches_the_page_or_the_log(secured, browser, request):
    probe = _login(browser, secured.console.url, "operator", USERS["operator"])
    try:
        probe.wait_text("state", lambda t: t.startswith("disarmed"), what="the status for the operator")
        probe.page.click("[data-testid=arm]")
        assert probe.wait_reply("arm").startswith("arm: ok"), probe.text("reply")
        wait_for(lambda: secured.op.status()["state"] == "armed", 10, "armed")
        probe.page.fill("[data-testid=step-target]", "3")
        probe.page.click("[data-testid=step-send]")
        assert probe.wait_reply("step").startswith("step: ok")
        probe.page.click("[data-testid=disarm]")
        assert probe.wait_reply("disarm").startswith("disarm: ok")
        wait_for(lambda: secured.op.status()["state"] == "disarmed", 10, "disarmed")
        time.sleep(0.5)
        html = probe.page.content()
        cookies = probe.page.context.cookies()
        frames = list(probe.frames_text)
        assert probe.errors == [], probe.errors
    finally:
        probe.shot(secured.art / f"{request.node.name}.png")
        probe.close()
    assert [c["httpOnly"] for c in cookies] == [True], "the session cookie is out of the page's reach"
    assert len(frames) > 10 and any('"type": "status"' in f for f in frames)
    log = (secured.art / "console.log").read_text()
    assert "logged in" in log and "arm accepted" in log
    for secret in USERS.values():
        assert secret not in html, "a password in the page"
        assert not any(secret in f for f in frames), "a password in a WebSocket frame"
        assert secret not in log, "a password in the console's log"
        assert all(secret not in c["value"] for c in cookies)


def test_a_console_started_with_credentials_acts_as_that_user_without_a_login(secured, browser, request):
    pw = _secret_file(secured.tmp / "viewer.pw", USERS["viewer"] + "\n")
    console = ConsoleProcess(secured.name, f"tcp/127.0.0.1:{secured.port}", free_port(), "--user", "viewer",
                             "--password-file", str(pw), log_path=secured.art / "console-viewer.log", cwd=ROOT)
    try:
        console.wait_serving(60)
        probe = PageProbe(browser, console.url)
        try:
            probe.wait_text("state", lambda t: t.startswith("disarmed"), what="the status, with no login")
            assert probe.page.locator("#login").is_hidden()
            assert "as viewer" in probe.page.inner_text("#who")
            probe.page.click("[data-testid=arm]")
            assert "security.operators" in probe.wait_reply("arm")
            assert probe.errors == [], probe.errors
        finally:
            probe.shot(secured.art / f"{request.node.name}.png")
            probe.close()
    finally:
        assert console.stop() == 0
    assert secured.op.status()["state"] == "disarmed"
    assert USERS["viewer"] not in (secured.art / "console-viewer.log").read_text()
