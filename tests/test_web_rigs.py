"""``piezo-hil web --all``: the rigs found by their liveliness tokens, each with its own page.

Two real daemons on one Zenoh network (the second connects to the first) and one console
connected to the first: its index lists both rigs, and each rig's page shows and commands
that rig only (checked through Zenoh clients of each).
"""

from __future__ import annotations

import time

import pytest

from piezo_hil.testing import ConsoleProcess
from tests.conftest import ROOT, DaemonProcess, Observer, daemon_config, free_port, wait_for
from tests.web_helpers import PageProbe, artifacts

MODULE = "test_web_rigs"


@pytest.fixture(scope="module")
def rigs(tmp_path_factory, browser):
    art = artifacts(MODULE)
    tmp = tmp_path_factory.mktemp("webrigs")
    pa, pb = free_port(), free_port()
    a, b = f"ra{pa}", f"rb{pb}"
    da = DaemonProcess(daemon_config(tmp, a, pa), log_path=art / "daemon-a.log")
    db = DaemonProcess(daemon_config(tmp, b, pb, {"zenoh": {"connect": [f"tcp/127.0.0.1:{pa}"]}}),
                       log_path=art / "daemon-b.log")
    console = None
    try:
        da.wait_serving()
        db.wait_serving()
        console = ConsoleProcess(None, f"tcp/127.0.0.1:{pa}", free_port(), log_path=art / "console.log", cwd=ROOT)
        console.wait_serving(60)
        yield {"a": (a, pa), "b": (b, pb)}, console, art
    finally:
        rcs = [console.stop() if console is not None else 0, db.stop(), da.stop()]
    assert rcs == [0, 0, 0], rcs


def test_the_index_lists_every_rig_and_each_page_drives_its_own(rigs, browser):
    names, console, art = rigs
    (a, pa), (b, pb) = names["a"], names["b"]
    probe = PageProbe(browser, console.url)
    try:
        wait_for(lambda: {a, b} <= set(probe.page.locator("#rig-list a").all_inner_texts()), 20, "both rigs listed")
        probe.shot(art / "index.png")
        probe.page.click(f"#rig-list a:text('{b}')")
        probe.page.wait_for_url(f"**/rig/{b}")
        probe.wait_text("state", lambda t: t.startswith("disarmed"), what=f"rig {b}'s state")
        obs_a, obs_b = Observer(pa, a), Observer(pb, b)
        try:
            probe.page.click("[data-testid=arm]")
            assert probe.wait_reply("arm").startswith("arm: ok"), probe.text("reply")
            obs_b.wait_status(lambda s: s["state"] == "armed", what=f"{b} armed", since=0)
            time.sleep(0.3)
            assert obs_a.client.status()["state"] == "disarmed", "the other rig was not touched"
            probe.page.click("[data-testid=disarm]")
            assert probe.wait_reply("disarm").startswith("disarm: ok")
            obs_b.wait_status(lambda s: s["state"] == "disarmed", what=f"{b} disarmed")
        finally:
            obs_a.close()
            obs_b.close()
        assert probe.errors == [], probe.errors
    finally:
        probe.shot(art / "rig-page.png")
        probe.close()
