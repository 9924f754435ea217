"""What the console's browser tests share: Chromium through Playwright, artifacts, page helpers.

Debian's ``chromium`` (``/usr/bin/chromium``, installed by ``.ci/run``) is driven by
Playwright's Python package; Playwright's own browser download is never used. Each test
saves a screenshot next to the module's logs in ``test-artifacts/<module>/`` (ignored by git).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest

from tests.conftest import ROOT

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = ROOT / "test-artifacts"


def artifacts(module: str) -> Path:
    """``test-artifacts/<module>/``, emptied."""
    d = ARTIFACTS / module
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    return d


def launch_browser():
    """``(playwright, browser)``: headless Debian Chromium, or a skip saying why it cannot run."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is in the test extra: "
                                   "pip install -e '.[test]'")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent: `apt-get install -y chromium` (.ci/run does it)")
    pw = sync_api.sync_playwright().start()
    try:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
    except Exception:
        pw.stop()
        raise
    return pw, browser


class PageProbe:
    """A Playwright page with its console messages, page errors and WebSocket frames kept."""

    def __init__(self, browser, url: str) -> None:
        self.page = browser.new_page(viewport={"width": 1400, "height": 900})
        self.errors: list[str] = []
        self.messages: list[str] = []
        self.frames_text: list[str] = []
        self.page.on("console", self._console)
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        self.page.on("websocket", self._socket)
        self.page.goto(url)

    def _console(self, msg) -> None:
        self.messages.append(f"{msg.type}: {msg.text}")
        if msg.type in ("error", "warning"):
            self.errors.append(f"console {msg.type}: {msg.text}")

    def _socket(self, ws) -> None:
        for event in ("framereceived", "framesent"):
            ws.on(event, lambda payload: self.frames_text.append(payload) if isinstance(payload, str) else None)

    def text(self, testid: str) -> str:
        return self.page.inner_text(f"[data-testid={testid}]")

    def wait_text(self, testid: str, predicate, timeout_s: float = 15.0, what: str = "") -> str:
        """Poll the element's text until ``predicate(text)``; the text."""
        deadline = time.monotonic() + timeout_s
        while True:
            t = self.text(testid)
            if predicate(t):
                return t
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what or testid}; it shows {t!r}")
            time.sleep(0.05)

    def wait_js(self, expression: str, timeout_s: float = 15.0, what: str = "") -> object:
        """Poll a JavaScript expression until truthy; its value. (Not ``wait_for_function``: it
        evaluates a string with ``eval``, which the console's Content-Security-Policy forbids.)"""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.page.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what or expression}")
            time.sleep(0.05)

    def wait_reply(self, command: str, timeout_s: float = 15.0) -> str:
        """The reply element once it shows a reply to ``command``."""
        return self.wait_text("reply", lambda t: t.startswith(f"{command}: "), timeout_s, f"the reply to {command}")

    def shot(self, path: Path) -> None:
        self.page.screenshot(path=str(path))

    def close(self) -> None:
        self.page.close()
