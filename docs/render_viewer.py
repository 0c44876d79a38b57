"""Render docs/viewer.png: the page of `neuralmls view` with the bundled teapot posed by
dragging the spout tip's gizmo arrow with the mouse (headless chromium, software WebGL).

usage: python docs/render_viewer.py [RIG]   (default: train the bundled teapot's rig)
"""

import sys
import tempfile
from pathlib import Path

from playwright.sync_api import sync_playwright

from neuralmls.service import demo_paths, train_rig
from neuralmls.view.browser import VIEWPORT, launch
from neuralmls.view.bundle import build_view
from neuralmls.view.server import ViewServer

OUT = Path(__file__).resolve().parent / "viewer.png"


def main(argv):
    asset, cps = demo_paths()
    with tempfile.TemporaryDirectory() as tmp:
        rig = argv[0] if argv else str(Path(tmp) / "teapot.rig")
        if not argv:
            train_rig(asset, cps, rig)
        view = build_view(rig, asset)
        with ViewServer(view.files).start() as server, sync_playwright() as pw:
            browser = launch(pw)
            page = browser.new_context(bypass_csp=True, viewport=VIEWPORT).new_page()
            page.goto(server.url)
            page.wait_for_selector("body.ready", state="attached", timeout=180_000)
            x, y = page.evaluate("window.neuralmls.screen('spout_tip')")
            page.mouse.click(x, y)
            ax, ay = page.evaluate("window.neuralmls.screen('spout_tip', 'Y', 0.45)")
            page.mouse.move(ax, ay)
            page.mouse.down()
            for i in range(1, 9):
                page.mouse.move(ax + 3 * i, ay - 14 * i)
            page.mouse.up()
            page.evaluate("window.neuralmls.idle()")
            page.fill("#pose-name", "spout_up")
            page.mouse.move(5, 5)
            page.evaluate("window.neuralmls.idle()")
            page.screenshot(path=str(OUT))
            browser.close()
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main(sys.argv[1:])
