"""Bench section: ``neuralmls view`` in headless chromium (software WebGL), measured by the
page itself (``performance.now``, ``window.neuralmls.timings``).

For each mesh size (the bundled teapot, subdivided until it has at least that many
vertices): page ready (from navigation, weights included), the median pose update (a
control point moved through the page's own update path, until the new positions are
drawn and ``gl.finish`` returns) and the median temperature change; once served by
``neuralmls view`` (COOP/COEP) and once as the static export from a plain static server
(no special headers). Either way the page runs its graphs in one worker per core (up to
4), each onnxruntime-web with one wasm thread. Targets (issue #24), reported, not
asserted: ready <= 10 s, pose and temperature <= 100 ms median, for >= 50k vertices.
"""

import os
import statistics
import tempfile
import threading
import time
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

TARGETS = {"ready_s": 10.0, "pose_ms": 100.0, "temperature_ms": 100.0}
POSES = 10
TEMPERATURES = (0.3, 0.6, 1.2, 2.4, 4.0, 0.8)


def teapot_with(points_at_least):
    """(vertices, triangles): the bundled teapot midpoint-subdivided, the last level only
    on as many faces as reach ``points_at_least`` vertices."""
    import trimesh

    from neuralmls.runtime.formats.obj.document import parse_obj

    from neuralmls.service import demo_paths
    doc = parse_obj(demo_paths()[0])
    v, f = np.asarray(doc.positions, dtype=np.float64), np.asarray(doc.triangles())
    while len(v) < points_at_least:
        full_v, full_f = trimesh.remesh.subdivide(v, f)
        if len(full_v) <= points_at_least * 1.1:
            v, f = full_v, full_f
            continue
        per_face = (len(full_v) - len(v)) / len(f)
        m = min(len(f), int((points_at_least - len(v)) / per_face * 1.05) + 1)
        while True:
            part_v, part_f = trimesh.remesh.subdivide(v, f, face_index=np.arange(m))
            if len(part_v) >= points_at_least or m == len(f):
                break
            m = min(len(f), int(m * 1.1) + 1)
        v, f = part_v, part_f
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 - the base class's signature
        pass


def _measure(browser, url, names, rest, timeout_s):
    from .browser import VIEWPORT
    context = browser.new_context(bypass_csp=True, viewport=VIEWPORT)
    page = context.new_page()
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(url)
        page.wait_for_selector("body.ready, body.failed", state="attached",
                               timeout=timeout_s * 1000)
        if page.locator("body.failed").count() or errors:
            return {"error": (errors or [page.locator("#note").inner_text()])[0][:300]}
        ready_ms = page.evaluate("window.neuralmls.timings.ready")
        state = page.evaluate("window.neuralmls.state()")
        moved = names[0]
        span = float(np.ptp(rest, axis=0).max())
        for i in range(POSES):
            target = (rest[0] + span * 0.02 * (i + 1) * np.array([0.3, 1.0, -0.5])).tolist()
            page.evaluate("([n, p]) => window.neuralmls.moveHandle(n, p)", [moved, target])
        for t in TEMPERATURES:
            page.evaluate("t => window.neuralmls.setTemperature(t)", t)
        timings = page.evaluate("window.neuralmls.timings")
        phases = {k: statistics.median(v) for k, v in timings["phases"].items()}
        return {"ready_s": ready_ms / 1000.0, "steps_ms": timings["steps"], "phases_ms": phases,
                "pose_ms": statistics.median(timings["pose"]),
                "pose_all_ms": timings["pose"],
                "temperature_ms": statistics.median(timings["temperature"]),
                "workers": state["workers"], "threads": state["threads"],
                "precomputed_logits": state["precomputed"],
                "errors": errors}
    finally:
        context.close()


def bench_view(rig_path, console=None, log=None, sizes=(50_000, 120_000), timeout_s=300):
    """{size: {"points", "served": {...}, "static": {...}}} or {"skipped": why}."""
    from .browser import launch, missing
    say = (lambda text: log(console, text)) if log else (lambda text: None)
    why = missing()
    if why:
        say(f"10. neuralmls view: skipped ({why})")
        return {"skipped": why}
    from playwright.sync_api import sync_playwright

    from neuralmls.runtime import Rig
    from neuralmls.runtime.formats.obj import write_mesh
    from .bundle import build_view, write_export
    from .server import ViewServer
    rig = Rig.load(rig_path, cache=False)
    rest = np.asarray(rig.control_points, dtype=np.float64)
    out = {"targets": TARGETS}
    say("10. neuralmls view in headless chromium (software WebGL), measured by the page "
        f"(ready from navigation; median of {POSES} pose updates and {len(TEMPERATURES)} "
        "temperature changes, each until drawn)")
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        browser = launch(pw)
        try:
            for size in sizes:
                v, f = teapot_with(size)
                asset = Path(tmp) / f"teapot_{len(v)}.obj"
                write_mesh(asset, v, f, digits=9)
                t0 = time.perf_counter()
                view = build_view(rig_path, asset)
                build_s = time.perf_counter() - t0
                entry = {"points": len(v), "triangles": len(f), "view_build_s": build_s,
                         "view_mb": view.total_bytes / 1e6}
                with ViewServer(view.files).start() as server:
                    entry["served"] = _measure(browser, server.url, rig.names, rest, timeout_s)
                folder = Path(tmp) / f"export_{len(v)}"
                write_export(view, folder)
                httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(_Quiet, directory=str(folder)))
                thread = threading.Thread(target=httpd.serve_forever, daemon=True)
                thread.start()
                try:
                    entry["static"] = _measure(browser, f"http://127.0.0.1:{httpd.server_address[1]}/",
                                               rig.names, rest, timeout_s)
                finally:
                    httpd.shutdown()
                    httpd.server_close()
                entry["load_average"] = list(os.getloadavg())  # a shared machine's contention
                out[str(size)] = entry
                for kind in ("served", "static"):
                    r = entry[kind]
                    if "error" in r:
                        say(f"   {len(v):>8,} points, {kind}: error: {r['error']}")
                        continue
                    say(f"   {len(v):>8,} points, {kind:<6} ({r['workers']} worker"
                        f"{'s' if r['workers'] > 1 else ''}, logits "
                        f"{'precomputed' if r['precomputed_logits'] else 'in the page'}): ready "
                        f"{r['ready_s']:.1f} s (target <= 10), pose {r['pose_ms']:.0f} ms "
                        f"(<= 100), temperature {r['temperature_ms']:.0f} ms (<= 100); load "
                        f"average {entry['load_average'][0]:.1f}")
        finally:
            browser.close()
    return out
