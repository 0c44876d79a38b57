"""`neuralmls view` in a real browser (Debian's chromium, driven by Playwright, software
WebGL): the page poses the rig with onnxruntime-web from its portable graphs, and after a
drag of the gizmo with the mouse its positions equal `neuralmls deform` of the pose it
saves, for OBJ (OBJLoader's per-corner buffers mapped back), glTF (node transforms baked)
and a USD stage (plain buffers, precomputed logits). A console error or an unhandled
rejection fails every test. Skips with the reason where chromium or Playwright is missing
(make chromium; pip install playwright). Meshes stay small: software WebGL on a shared
machine is slow (the bench measures the large ones)."""

import json
import subprocess
import sys
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

import view_browser

pytest.importorskip("onnx")
if view_browser.missing():
    pytest.skip(view_browser.missing(), allow_module_level=True)

from playwright.sync_api import sync_playwright  # noqa: E402

from neuralmls.cli import main  # noqa: E402
from neuralmls.runtime import Rig  # noqa: E402
from neuralmls.runtime.formats import open_asset  # noqa: E402
from neuralmls.view.bundle import build_view  # noqa: E402
from neuralmls.view.server import ViewServer  # noqa: E402

PARITY = 1e-5  # of the bounding-box diagonal


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as pw:
        b = view_browser.launch(pw)
        yield b
        b.close()


@pytest.fixture
def open_view(browser):
    """open(rig, asset, query="", **build_view options) -> (Page, View), served on
    127.0.0.1 (the page's URL + ``query``); the page's console must stay free of errors."""
    opened = []

    def open_(rig, asset, query="", **kw):
        view = build_view(rig, asset, **kw)
        server = ViewServer(view.files).start()
        page = view_browser.Page(browser, server.url, query=query)
        opened.append((page, server))
        page.wait_ready()
        return page, view

    yield open_
    for page, server in opened:
        errors = list(page.errors)
        page.close()
        server.close()
        assert not errors, errors


def _gltf_teapot(teapot_paths, folder):
    """The teapot as a .gltf + .bin with a node transform (the page bakes it)."""
    import trimesh
    mesh = trimesh.load(teapot_paths[0], process=False, force="mesh")
    scene = trimesh.Scene()
    shift = np.eye(4)
    shift[:3, 3] = [0.02, -0.01, 0.015]
    scene.add_geometry(mesh, node_name="teapot", geom_name="teapot", transform=shift)
    path = folder / "model.gltf"
    files = scene.export(file_type="gltf")
    for name, data in files.items():
        (folder / name).write_bytes(data)
    assert path.exists(), sorted(files)
    return path


def _obj_with_materials(teapot_paths, folder):
    """The teapot OBJ with an MTL of two materials (OBJLoader gives a mesh of per-corner
    vertices with two material groups, which the page maps back to the OBJ's vertices)."""
    lines = teapot_paths[0].read_text().splitlines()
    faces = [i for i, line in enumerate(lines) if line.startswith("f ")]
    lines.insert(faces[len(faces) // 2], "usemtl blue")
    lines.insert(faces[0], "usemtl red")
    path = folder / "teapot.obj"
    path.write_text("mtllib teapot.mtl\n" + "\n".join(lines) + "\n")
    (folder / "teapot.mtl").write_text("newmtl red\nKd 0.8 0.2 0.2\n\nnewmtl blue\nKd 0.2 0.3 0.8\n")
    return path


def _drag_gizmo(page, name, axis="Y", pixels=(0, -45)):
    """Select the control point by clicking its handle, then drag the gizmo's arrow with
    the mouse; returns the targets before and after."""
    p = page.page
    x, y = page.js("n => window.neuralmls.screen(n)", name)
    p.mouse.click(x, y)
    assert page.js("window.neuralmls.state().selected") == name
    before = page.js("window.neuralmls.state().targets")
    for along in (0.45, 0.35, 0.55, 0.25, 0.65):  # find the arrow: the gizmo says when hovered
        ax, ay = page.js("([n, a, t]) => window.neuralmls.screen(n, a, t)", [name, axis, along])
        p.mouse.move(ax, ay)
        if page.js("window.neuralmls.gizmoAxis()") == axis:
            break
    else:
        raise AssertionError(f"the gizmo's {axis} arrow was not found under the mouse")
    p.mouse.down()
    assert page.js("window.neuralmls.dragging()")
    steps = 6
    for i in range(1, steps + 1):
        p.mouse.move(ax + pixels[0] * i / steps, ay + pixels[1] * i / steps)
    p.mouse.up()
    page.js("window.neuralmls.idle()")
    after = page.js("window.neuralmls.state().targets")
    return np.reshape(before, (-1, 3)), np.reshape(after, (-1, 3))


def _save(page, folder, pose_name):
    page.page.fill("#pose-name", pose_name)
    with page.page.expect_download() as info:
        page.page.click("#save")
    path = Path(folder) / info.value.suggested_filename
    info.value.save_as(path)
    return path


def _deform_parity(page, rig, asset, saved, pose_name, out):
    doc = json.loads(saved.read_text())
    assert main(["deform", str(rig), str(asset), "-d", f"{saved}:{pose_name}",
                 "-t", repr(doc["temperature"]), "--mode", doc["mode"], "-o", str(out),
                 "-q"]) == 0
    expected = open_asset(out).points
    got = np.reshape(page.js("window.neuralmls.positions()"), (-1, 3))
    assert got.shape == expected.shape
    diag = float(np.linalg.norm(np.ptp(open_asset(asset).points, axis=0)))
    err = float(np.abs(got - expected).max()) / diag
    assert err <= PARITY, f"page vs neuralmls deform: {err:.2e} of the diagonal"
    return err


def _shown_match(page):
    """Every shown vertex sits at the deformed asset point it was mapped to."""
    pos = np.reshape(page.js("window.neuralmls.positions()"), (-1, 3))
    for shown, index in zip(page.js("window.neuralmls.shownPositions()"),
                            page.js("window.neuralmls.shownMaps()"), strict=True):
        assert np.array_equal(np.reshape(shown, (-1, 3)), pos[np.asarray(index)].astype(np.float32))


def test_obj_drag_save_matches_deform(open_view, teapot_rig, teapot_paths, tmp_path):
    asset = _obj_with_materials(teapot_paths, tmp_path)
    # three workers, each running the network and the graphs on its own slice of the points
    page, view = open_view(teapot_rig, asset, query="?workers=3", logits="page")
    state = page.js("window.neuralmls.state()")
    assert state["display"] == "obj" and not state["precomputed"] and state["workers"] == 3
    assert "asset/teapot.mtl" in view.files
    shown = page.js("window.neuralmls.shownMaps()")
    assert sum(map(len, shown)) > len(open_asset(asset).points)  # one vertex per face corner
    rest = np.reshape(page.js("window.neuralmls.positions()"), (-1, 3))
    assert np.abs(rest - open_asset(asset).points).max() < 1e-6  # identity at rest
    normals0 = page.js("window.neuralmls.shownNormals()")
    before, after = _drag_gizmo(page, "spout_tip", "Y")
    moved = np.abs(after - before).max(axis=1)
    assert moved[0] > 1e-3 and (moved[1:] == 0).all()  # only the selected one moved, along Y
    assert abs(after[0, 0] - before[0, 0]) < 1e-7 and abs(after[0, 2] - before[0, 2]) < 1e-7
    assert page.js("window.neuralmls.timings.pose.length") >= 1
    _shown_match(page)
    assert page.js("window.neuralmls.shownNormals()") != normals0  # normals follow
    saved = _save(page, tmp_path, "drag")
    doc = json.loads(saved.read_text())
    assert doc["deformations"][0]["name"] == "drag"
    _deform_parity(page, teapot_rig, asset, saved, "drag", tmp_path / "out.obj")


def test_gltf_mode_temperature_heat_map(open_view, teapot_rig, teapot_paths, tmp_path):
    asset = _gltf_teapot(teapot_paths, tmp_path)
    page, view = open_view(teapot_rig, asset, query="?workers=2", logits="page")  # heat map: two slices
    assert page.js("window.neuralmls.state().display") == "gltf"
    _drag_gizmo(page, "lid_knob", "X", pixels=(40, 0))
    page.page.select_option("#mode", "similarity")
    page.js("window.neuralmls.idle()")
    page.page.fill("#temperature", "0.5")  # log10 T: T = 3.16
    page.js("window.neuralmls.idle()")
    state = page.js("window.neuralmls.state()")
    assert state["mode"] == "similarity" and abs(state["temperature"] - 10 ** 0.5) < 1e-3
    assert page.js("window.neuralmls.timings.temperature.length") >= 1
    _shown_match(page)
    saved = _save(page, tmp_path, "lid")
    _deform_parity(page, teapot_rig, asset, saved, "lid", tmp_path / "out.gltf")
    # the heat map: the rig's weights of the selected control point at this temperature
    page.page.check("#heat")
    page.js("window.neuralmls.idle()")
    rig = Rig.load(teapot_rig, cache=False)
    points = open_asset(asset).points.astype(np.float32).astype(np.float64)
    expected = rig.weights(points, temperature=state["temperature"])[:, rig.names.index("lid_knob")]
    got = np.asarray(page.js("n => window.neuralmls.weightsOf(n)", "lid_knob"))
    assert np.abs(got - expected).max() < 1e-5
    colors = np.concatenate([np.asarray(c) for c in page.js("window.neuralmls.shownColors()")])
    assert colors.size and np.ptp(colors) > 0.3


def test_usd_stage_precomputed_logits_and_load_pose(open_view, teapot_rig, tmp_path):
    from neuralmls.service import demo_stage
    stage = demo_stage()
    page, view = open_view(teapot_rig, stage, query="?workers=2", logits="precomputed")
    state = page.js("window.neuralmls.state()")
    assert state["display"] == "buffers" and state["precomputed"] and state["workers"] == 2
    assert "logits.bin" in view.files and "graphs/weights.onnx" not in view.files
    _drag_gizmo(page, "handle_top", "Z", pixels=(-35, 10))
    saved = _save(page, tmp_path, "handle")
    _deform_parity(page, teapot_rig, stage, saved, "handle", tmp_path / "out.usda")
    # Load pose: a file of two deformations asks which one
    doc = json.loads(saved.read_text())
    lifted = {"name": "lifted", "offsets": {"lid_knob": [0, 0.05, 0]}}
    doc["deformations"].append(lifted)
    two = tmp_path / "two.json"
    two.write_text(json.dumps(doc))
    page.page.set_input_files("#load-file", str(two))
    page.page.wait_for_selector("#picker.open")
    page.page.select_option("#pick-name", label="lifted")
    page.page.click("#pick-apply")
    page.js("window.neuralmls.idle()")
    targets = np.reshape(page.js("window.neuralmls.state().targets"), (-1, 3))
    rig = Rig.load(teapot_rig, cache=False)
    expected = np.asarray(rig.control_points, dtype=np.float64).copy()
    expected[rig.names.index("lid_knob")] += [0, 0.05, 0]
    assert np.abs(targets - expected).max() < 1e-6
    page.page.click("#reset")
    page.js("window.neuralmls.idle()")
    rest = np.reshape(page.js("window.neuralmls.positions()"), (-1, 3))
    assert np.abs(rest - open_asset(stage).points).max() < 1e-6


def test_initial_pose_from_deformation_file(open_view, teapot_rig, teapot_paths, tmp_path):
    page, view = open_view(teapot_rig, teapot_paths[0], deformation=f"{teapot_paths[1]}:long_spout")
    assert page.js("window.neuralmls.state().precomputed") is False
    assert page.page.input_value("#pose-name") == "long_spout"
    out = tmp_path / "long.obj"
    assert main(["deform", str(teapot_rig), str(teapot_paths[0]), "-d",
                 f"{teapot_paths[1]}:long_spout", "-o", str(out), "-q"]) == 0
    got = np.reshape(page.js("window.neuralmls.positions()"), (-1, 3))
    diag = float(np.linalg.norm(np.ptp(open_asset(teapot_paths[0]).points, axis=0)))
    assert np.abs(got - open_asset(out).points).max() / diag <= PARITY


def test_page_under_its_csp_and_export_single_threaded(browser, teapot_rig, teapot_paths, tmp_path):
    """The page reaches 'ready' under the server's own headers (COOP/COEP, CSP: no test
    script evaluation), and the static export works from a plain static server with no
    special headers: single-threaded wasm."""
    view = build_view(teapot_rig, teapot_paths[0])
    with ViewServer(view.files).start() as server:
        page = view_browser.Page(browser, server.url, bypass_csp=False)
        page.wait_ready()
        assert "one wasm thread each" in page.page.locator("#status").inner_text()
        assert page.js("window.neuralmls.state().workers") == 1  # a small mesh: one worker
        page.close()
    folder = tmp_path / "static"
    assert main(["view", str(teapot_rig), str(teapot_paths[0]), "--export", str(folder), "-q"]) == 0
    handler = partial(_QuietHandler, directory=str(folder))
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        page = view_browser.Page(browser, f"http://127.0.0.1:{httpd.server_address[1]}/")
        page.wait_ready()
        assert page.js("self.crossOriginIsolated") is False
        assert page.js("window.neuralmls.state().threads") == 1
        page.js("window.neuralmls.moveHandle('spout_tip', [0, 0.2, -0.3])")
        assert page.js("window.neuralmls.timings.pose.length") == 1
        errors = list(page.errors)
        page.close()
        assert not errors, errors
    finally:
        httpd.shutdown()
        httpd.server_close()


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002
        pass


def test_view_command_prints_url_and_serves(teapot_rig, teapot_paths, tmp_path):
    """`neuralmls view --no-browser` serves until stopped, on the URL it prints, and Ctrl-C
    stops it (exit 0). Its stderr goes to a file (a pipe nobody reads could fill), and if it
    does not stop, SIGABRT makes faulthandler write every thread's stack into the failure.

    The child gets Ctrl-C's default handling, as at a terminal: a test run started in the
    background by a shell (``make test &``) ignores SIGINT, its children inherit that, and
    Python then leaves SIGINT ignored (as ``nohup`` users expect)."""
    import signal
    import urllib.request
    log = tmp_path / "stderr.txt"
    as_at_a_terminal = ("import signal, sys; signal.signal(signal.SIGINT, "
                        "signal.default_int_handler); from neuralmls.cli import main; "
                        "sys.exit(main(sys.argv[1:]))")
    with open(log, "w") as err:
        proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-c", as_at_a_terminal,
                                 "view", str(teapot_rig), str(teapot_paths[0]), "--no-browser",
                                 "--json"], stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("}"):
                break
        assert lines and lines[-1].startswith("}"), \
            f"no JSON from view: {''.join(lines)!r}\n{log.read_text()[-6000:]}"
        doc = json.loads("".join(lines))
        assert doc["url"].startswith("http://127.0.0.1:")
        with urllib.request.urlopen(doc["url"] + "view.json", timeout=30) as res:
            assert json.loads(res.read())["asset"]["points"] == doc["points"]
            assert res.headers["Cross-Origin-Embedder-Policy"] == "require-corp"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            code = None
        proc.stdout.close()
    stderr = log.read_text()
    assert code == 0, f"view did not stop within 30 s of Ctrl-C (exit {code}):\n{stderr[-6000:]}"
