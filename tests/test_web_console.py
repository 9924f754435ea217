"""``piezo-hil web`` in a real headless Chromium against a real daemon on loopback.

One daemon (``serve``, 20 kHz, paced) and one console (``web``) for the module, each a
subprocess logging to ``test-artifacts/test_web_console/``; each test opens the page, acts
through its ``data-testid`` hooks, checks the daemon through a Zenoh client of its own, and
saves a screenshot beside the logs.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import numpy as np
import pytest

from piezo_hil.analysis import step_metrics
from piezo_hil.apps.web.decimate import envelope, samples_per_column
from piezo_hil.edges.telemetry import SIGNALS
from piezo_hil.testing import ConsoleProcess
from tests.conftest import ROOT, DaemonProcess, Observer, daemon_config, free_port, telemetry_arrays, wait_for
from tests.test_emergency_stop import Flooder
from tests.web_helpers import PageProbe, artifacts

MODULE = "test_web_console"


@pytest.fixture(scope="module")
def rig(tmp_path_factory, browser):
    art = artifacts(MODULE)
    tmp = tmp_path_factory.mktemp("web")
    port = free_port()
    name = f"web{port}"
    daemon = DaemonProcess(daemon_config(tmp, name, port), log_path=art / "daemon.log")
    console = None
    obs = None
    try:
        daemon.wait_serving()
        console = ConsoleProcess(name, f"tcp/127.0.0.1:{port}", free_port(), "--log-level", "debug",
                                 log_path=art / "console.log", cwd=ROOT)
        console.wait_serving(60)
        obs = Observer(port, name, telemetry=True)
        yield SimpleNamespace(daemon=daemon, console=console, obs=obs, port=port, name=name, art=art, tmp=tmp)
    finally:
        if obs is not None:
            obs.close()
        rcs = [console.stop() if console is not None else 0, daemon.stop()]
    assert rcs == [0, 0], f"exit status of console, daemon: {rcs}\n{console.log_tail() if console else ''}"


@pytest.fixture
def page(rig, browser, request):
    probe = PageProbe(browser, rig.console.url)
    try:
        probe.wait_text("state", lambda t: t in ("disarmed", "armed", "fault", "disarmed (ramping)"),
                        what="the daemon's state on the page")
        yield probe
    finally:
        probe.shot(rig.art / f"{request.node.name}.png")
        probe.close()


def _rest(obs: Observer) -> dict:
    """Disarm (if needed) and wait until the output has ramped to 0 V."""
    obs.send({"type": "disarm"})
    return obs.wait_status(lambda s: s["state"] == "disarmed" and not s["ramping"], what="disarmed at rest")


def _arm(obs: Observer, label: str) -> dict:
    _rest(obs)
    reply = obs.send({"type": "arm", "label": label})
    assert reply["ok"], reply
    return reply


def test_the_page_loads_with_no_console_errors(rig, page):
    wait_for(lambda: page.page.evaluate("window.piezoConsole.frames()") > 20, 15, "frames on the page")
    assert page.text("state") == rig.obs.client.status()["state"]
    assert page.text("fault").startswith("none")
    assert int(page.text("sample")) > 0
    options = page.page.eval_on_selector_all("[data-testid=shaper] option", "els => els.map(e => e.value)")
    assert {"none", "zv", "zvd", "zvdd"} <= set(options)
    for hook in ("state", "sample", "fault", "arm", "disarm", "step-target", "step-send", "shaper", "reply"):
        assert page.page.locator(f"[data-testid={hook}]").count() == 1, hook
    assert page.errors == [], page.errors


@pytest.mark.parametrize("window", ["0.01", "0.1"])
def test_the_scope_shows_the_telemetry_samples(rig, page, window):
    obs = rig.obs
    _arm(obs, f"scope-{window}")
    sine = obs.send({"type": "sine", "amplitude_um": 5.0, "frequency_hz": 50.0, "offset_um": 0.0, "cycles": 1000})
    assert sine["ok"], sine
    page.page.select_option("[data-testid=window]", window)
    w = float(window) * 20_000
    width = page.page.evaluate("Math.max(300, document.getElementById('scope-wrap').clientWidth - 2)")
    want = samples_per_column(int(w), width)  # until the new view's frames come, the old columns are trimmed
    span = "(d => [d.cols.length * d.spc, d.spc])(window.piezoConsole.data())"
    wait_for(lambda: (lambda n, spc: spc == want and 0.9 * w <= n <= 1.1 * w + 3)(*page.page.evaluate(span)), 10,
             "the window's samples on the scope")
    page.page.click("[data-testid=pause]")
    time.sleep(0.3)  # the paused scope no longer changes
    d = page.page.evaluate("window.piezoConsole.data()")
    xy = page.page.evaluate("window.piezoConsole.xy()")
    spc, cols = d["spc"], np.asarray(d["cols"], dtype=np.int64)
    tel = telemetry_arrays(list(obs.telemetry))
    assert spc == samples_per_column(int(w), width) == (1 if window == "0.01" else spc)
    first, last = int(cols[0]) * spc, int(cols[-2] + 1) * spc  # the newest column may be partial
    k0 = first - int(np.searchsorted(tel["sample"], first))  # tel index = sample - k0 over the shown span
    assert tel["sample"][first - k0] == first and tel["sample"][last - 1 - k0] == last - 1, \
        "the observer saw every shown sample (no gap)"
    checked = 0
    for name in SIGNALS:
        x = tel[name][first - k0:last - k0]
        lo, hi = envelope(x, spc)
        got_lo = np.array([np.nan if v is None else v for v in d["series"][name]["lo"][:-1]])
        got_hi = np.array([np.nan if v is None else v for v in d["series"][name]["hi"][:-1]])
        np.testing.assert_array_equal(got_lo, lo.astype(np.float64), err_msg=f"{name} minima")
        np.testing.assert_array_equal(got_hi, hi.astype(np.float64), err_msg=f"{name} maxima")
        checked += x.size
    assert np.ptp(tel["reference_um"][first - k0:last - k0]) > 0.5, "the sine moved the reference on the scope"
    # the XY plot: (reference, deflection) pairs of samples of its span, ending with the newest
    i0, i1 = (int(np.searchsorted(tel["sample"], k)) for k in (xy["first"], xy["end"]))
    pairs = set(zip(tel["reference_um"][i0:i1].astype(float).tolist(), tel["deflection_um"][i0:i1].astype(float).tolist()))
    assert len(xy["x"]) > 100 and all(p in pairs for p in zip(xy["x"], xy["y"])), "XY points are telemetry samples"
    assert (xy["x"][-1], xy["y"][-1]) == (float(tel["reference_um"][i1 - 1]), float(tel["deflection_um"][i1 - 1]))
    print(f"\n{checked} samples on the scope ({window} s window, {spc} samples/column) equal the telemetry")
    page.page.click("[data-testid=pause]")
    _rest(obs)
    assert page.errors == [], page.errors


def test_arm_then_step_from_the_page_changes_the_daemon(rig, page):
    obs = rig.obs
    _rest(obs)
    page.page.fill("#arm-label", "from-the-page")
    since = obs.mark()
    page.page.click("[data-testid=arm]")
    assert page.wait_reply("arm").startswith("arm: ok"), page.text("reply")
    armed = obs.wait_status(lambda s: s["state"] == "armed", what="armed", since=since)
    assert armed["run"]["label"] == "from-the-page"
    page.page.fill("[data-testid=step-target]", "4.25")
    since = obs.mark()
    page.page.click("[data-testid=step-send]")
    assert page.wait_reply("step").startswith("step: ok"), page.text("reply")
    st = obs.wait_status(lambda s: s["reference"]["kind"] == "hold" and s["reference"].get("value_um") == 4.25,
                         what="the reference at 4.25 um", since=since)
    assert st["state"] == "armed"
    page.wait_text("state", lambda t: t == "armed")
    page.page.click("[data-testid=disarm]")
    assert page.wait_reply("disarm").startswith("disarm: ok")
    obs.wait_status(lambda s: s["state"] == "disarmed", what="disarmed")
    assert page.errors == [], page.errors


def test_disarm_from_the_page_gets_through_a_flood(rig, page):
    obs = rig.obs
    _arm(obs, "flooded")
    obs.send({"type": "step", "target_um": 6.0})
    flood = Flooder(rig.port, rig.name)
    try:
        time.sleep(0.5)
        page.page.click("[data-testid=disarm]")
        reply = page.wait_reply("disarm")
        st = obs.wait_status(lambda s: s["state"] == "disarmed", what="disarmed during the flood")
    finally:
        stats = flood.stop()
    assert reply.startswith("disarm: ok"), reply
    assert "state=disarmed" in reply
    assert st["state"] == "disarmed"
    assert stats["shed"] > 0.5 * stats["sent"] > 100, f"the flood went beyond the rate limit: {stats}"
    assert page.errors == [], page.errors


def test_every_control_reaches_the_daemon(rig, page, tmp_path):
    obs = rig.obs
    _arm(obs, "controls")
    csv = tmp_path / "path.csv"
    csv.write_text("time_s,position_um\n" + "".join(f"{i * 1e-3:.3f},{(i % 40) * 0.1:.1f}\n" for i in range(200)))
    page.page.set_input_files("#traj-file", str(csv))
    since = obs.mark()
    page.page.click("[data-testid=traj-send]")
    assert page.wait_reply("trajectory").startswith("trajectory: ok"), page.text("reply")
    st = obs.wait_status(lambda s: s["reference"]["kind"] == "trajectory", what="the trajectory", since=since)
    assert st["reference"]["samples"] >= 199 * 20, st["reference"]
    for field, value in (("#sine-amp", "2"), ("#sine-freq", "25"), ("#sine-off", "1"), ("#sine-cycles", "4")):
        page.page.fill(field, value)
    page.page.click("[data-testid=sine-send]")
    assert page.wait_reply("sine").startswith("sine: ok")
    st = obs.wait_status(lambda s: s["reference"]["kind"] == "sine", what="the sine", since=since)
    assert (st["reference"]["amplitude_um"], st["reference"]["frequency_hz"]) == (2.0, 25.0)
    page.page.uncheck("[data-testid=hysteresis]")
    assert page.wait_reply("hysteresis_compensation").startswith("hysteresis_compensation: ok")
    obs.wait_status(lambda s: s["hysteresis_compensation"] is False, what="PI inverse off", since=since)
    page.page.check("[data-testid=hysteresis]")
    obs.wait_status(lambda s: s["hysteresis_compensation"] is True, what="PI inverse on again", since=since)
    page.page.fill("#run-label", "cut-here")
    page.page.click("[data-testid=run-start]")
    assert page.wait_reply("run_start").startswith("run_start: ok")
    obs.wait_status(lambda s: (s["run"] or {}).get("label") == "cut-here", what="the labelled run", since=since)
    page.page.click("[data-testid=run-stop]")
    assert page.wait_reply("run_stop").startswith("run_stop: ok")
    obs.wait_status(lambda s: s["run"] and s["run"].get("label") != "cut-here", what="the run stopped", since=since)
    bad = tmp_path / "bad.csv"
    bad.write_text("0.000,1\n0.001,2\n0.003,3\n")
    page.page.set_input_files("#traj-file", str(bad))
    page.page.click("[data-testid=traj-send]")
    assert "not evenly spaced" in page.wait_reply("trajectory")
    _rest(obs)
    assert page.errors == [], page.errors


def test_pause_then_zoom_shows_the_zoomed_span_at_full_resolution(rig, page):
    page.page.select_option("[data-testid=window]", "1")
    page.wait_js("(d => d.spc > 10 && d.cols.length > 500)(window.piezoConsole.data())", what="a 1 s window")
    page.page.click("[data-testid=pause]")
    before = page.page.evaluate("window.piezoConsole.data()")
    box = page.page.locator("#scope .u-over").bounding_box()
    y = box["y"] + box["height"] / 2
    page.page.mouse.move(box["x"] + 0.40 * box["width"], y)
    page.page.mouse.down()
    page.page.mouse.move(box["x"] + 0.45 * box["width"], y, steps=5)
    page.page.mouse.up()
    after = page.wait_js("(d => d.spc < 5 ? d : null)(window.piezoConsole.data())", what="the zoom frame")
    span = (after["cols"][0] * after["spc"], (after["cols"][-1] + 1) * after["spc"])
    held = (before["cols"][0] * before["spc"], (before["cols"][-1] + 1) * before["spc"])
    assert held[0] <= span[0] < span[1] <= held[1] and span[1] - span[0] < 0.1 * (held[1] - held[0]), (span, held)
    assert after["paused"]
    page.page.click("[data-testid=pause]")
    assert page.errors == [], page.errors


def test_a_refused_command_shows_the_daemons_error(rig, page):
    obs = rig.obs
    _arm(obs, "refusals")
    for target in ("99", "-40"):
        expected = obs.send({"type": "step", "target_um": float(target)})
        assert expected["ok"] is False
        page.page.fill("[data-testid=step-target]", target)
        page.page.click("[data-testid=step-send]")
        want = f"step: refused: {expected['error']}"
        page.wait_text("reply", lambda t: t == want, what=f"the refusal {want!r}")
    page.page.select_option("[data-testid=shaper]", "zvdd")
    assert page.wait_reply("shaper").startswith("shaper: ok")
    assert obs.wait_status(lambda s: s["shaper"]["name"] == "zvdd", what="shaper zvdd")
    _rest(obs)
    page.page.fill("[data-testid=step-target]", "2")
    page.page.click("[data-testid=step-send]")
    shown = page.wait_text("reply", lambda t: t.startswith("step: refused"), what="the refusal while disarmed")
    assert "disarmed" in shown
    obs.send({"type": "shaper", "name": "zvd"})
    assert page.errors == [], page.errors


def test_trigger_mode_freezes_on_the_step_and_writes_its_metrics(rig, page):
    obs = rig.obs
    _arm(obs, "trigger")
    page.page.select_option("[data-testid=window]", "0.05")
    page.page.check("[data-testid=trigger]")
    time.sleep(0.3)
    page.page.fill("[data-testid=step-target]", "5")
    page.page.click("[data-testid=step-send]")
    reply = page.wait_reply("step")
    assert reply.startswith("step: ok"), reply
    text = page.wait_text("metrics", lambda t: "overshoot" in t or "step at" in t, what="the step's metrics")
    d = page.page.evaluate("window.piezoConsole.data()")
    assert d["frozen"]
    step_sample = int(text.split("step at sample ")[1].split(":")[0])
    tel = telemetry_arrays(list(obs.telemetry))
    i = int(np.searchsorted(tel["sample"], step_sample - 1))
    assert tel["sample"][i + 900] == step_sample + 899, "the observer's telemetry has no gap there"
    y = tel["deflection_um"][i:i + 901].astype(np.float64)
    m = step_metrics(np.arange(y.size - 1) / 20_000.0, y[1:], initial=float(y[0]))
    shown = float(text.split("overshoot ")[1].split(" %")[0])
    assert shown == pytest.approx(m.overshoot_percent, abs=0.01), text
    span = (d["cols"][0] * d["spc"], (d["cols"][-1] + 1) * d["spc"])
    assert span[0] < step_sample < span[1], "the frozen trace holds the step"
    page.page.uncheck("[data-testid=trigger]")
    _rest(obs)
    assert page.errors == [], page.errors


def test_the_runs_panel_opens_a_runs_report_and_downloads_its_mcap(rig, page, tmp_path):
    obs = rig.obs
    arm = _arm(obs, "for-report")
    obs.send({"type": "step", "target_um": 5.0})
    time.sleep(0.4)
    obs.send({"type": "step", "target_um": -3.0})
    time.sleep(0.4)
    _rest(obs)
    name = arm["run"].rsplit("/", 1)[-1]
    row = page.page.locator("#runs-body tr", has_text=name)
    wait_for(lambda: (page.page.click("[data-testid=runs-refresh]"), row.count() == 1
                      and row.locator("[data-testid=run-report]").count() == 1)[1], 20, f"{name} finished in the list")
    assert "for-report" in row.inner_text()
    row.locator("[data-testid=run-report]").click()
    page.page.wait_for_selector("#report-body table", timeout=60_000)
    body = page.page.inner_text("#report-body")
    assert name in body and "Steps" in body and "overshoot" in body, body[:500]
    page.wait_js("[...document.querySelectorAll('#report-body img')].some(i => i.complete && i.naturalWidth > 0)",
                 30, "a figure of the report loaded")
    with page.page.expect_download(timeout=60_000) as dl:
        row.locator("[data-testid=run-download]").click()
    got = tmp_path / "download.mcap"
    dl.value.save_as(got)
    assert got.read_bytes() == (rig.tmp / "runs" / name).read_bytes(), "the MCAP came through whole"
    assert page.errors == [], page.errors


def test_a_websocket_from_another_origin_is_refused(rig):
    import asyncio

    import aiohttp

    base = f"http://127.0.0.1:{rig.console.port}"

    async def attempt(origin):
        async with aiohttp.ClientSession() as s:
            try:
                async with s.ws_connect(f"{base}/ws/{rig.name}", headers={"Origin": origin}) as ws:
                    msg = await ws.receive(timeout=10)
                    return json.loads(msg.data)["type"]
            except aiohttp.WSServerHandshakeError as exc:
                return exc.status

    async def login(origin):
        async with aiohttp.ClientSession() as s:
            async with s.post(f"{base}/api/login", json={"user": "x", "password": "y"},
                              headers={"Origin": origin}) as r:
                return r.status

    def run(coro):  # Playwright's sync API holds this thread's event loop
        with ThreadPoolExecutor(1) as pool:
            return pool.submit(asyncio.run, coro).result(30)

    assert run(attempt("http://evil.example")) == 403
    assert run(attempt(f"http://evil.example:{rig.console.port}")) == 403
    assert run(attempt(base)) == "hello"
    assert run(login("http://evil.example")) == 403
    log = (rig.art / "console.log").read_text()
    assert "WebSocket from origin 'http://evil.example' refused" in log
