"""Make docs/console.png: the real console page, on a real daemon, in headless Chromium.

Starts ``piezo-hil serve`` (simulated cantilever) and ``piezo-hil web`` on free loopback
ports, arms, runs a sine with trigger off and a step with trigger on, and screenshots the
page; the PNG is quantised to a small palette to stay small.

    .venv/bin/python tools/console_screenshot.py [--out docs/console.png]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import sys

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from piezo_hil.testing import ConsoleProcess, DaemonProcess, free_port  # noqa: E402
from tests.conftest import daemon_config  # noqa: E402  (the shipped config, a 500 ms overrun buffer)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "console.png")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        cfg = daemon_config(Path(tmp), "sim", port)
        daemon = DaemonProcess(cfg, rig="sim", listen=f"tcp/127.0.0.1:{port}", cwd=ROOT)
        console = None
        try:
            daemon.wait_serving()
            c = daemon.client()
            c.command({"type": "arm", "label": "demo"})
            c.command({"type": "shaper", "name": "zvd"})
            c.command({"type": "sine", "amplitude_um": 6.0, "frequency_hz": 10.0, "offset_um": 0.0, "cycles": 100})
            console = ConsoleProcess("sim", f"tcp/127.0.0.1:{port}", free_port(), cwd=ROOT)
            console.wait_serving(60)
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=["--no-sandbox"])
                page = browser.new_page(viewport={"width": 1280, "height": 820})
                page.goto(console.url)
                page.select_option("[data-testid=window]", "0.2")
                time.sleep(2.0)
                page.click("[data-testid=pause]")
                page.click("#runs-refresh")
                time.sleep(0.5)
                page.screenshot(path=str(args.out))
                browser.close()
            c.command({"type": "disarm"})
            c.close()
        finally:
            if console is not None:
                console.stop()
            daemon.stop()
    from PIL import Image

    Image.open(args.out).convert("RGB").quantize(colors=128).save(args.out, optimize=True)
    print(f"{args.out}: {args.out.stat().st_size // 1024} kB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
