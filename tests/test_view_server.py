"""The server of `neuralmls view` refuses what is not its own (no browser needed): paths
outside the view (traversal in every spelling), a wrong Host header (DNS rebinding),
methods other than GET/HEAD, and a bind to anything but the loopback; it sends COOP/COEP,
writes nothing, and the view's files are what the page needs (checksums, logits)."""

import hashlib
import http.client
import json

import numpy as np
import pytest

from neuralmls.cli import main
from neuralmls.runtime.errors import UsageError
from neuralmls.view.server import ViewServer, check_host

FILES = {"index.html": b"<!doctype html>page", "view.json": b"{}", "asset/model.obj": b"v 0 0 0\n"}


def _get(server, path, host=None, method="GET"):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
    conn.putheader("Host", host if host is not None else f"127.0.0.1:{server.port}")
    conn.endheaders()
    res = conn.getresponse()
    body = res.read()
    conn.close()
    return res, body


@pytest.fixture
def server():
    with ViewServer(FILES).start() as s:
        yield s


def test_serves_own_files_with_isolation_headers(server):
    res, body = _get(server, "/")
    assert res.status == 200 and body == FILES["index.html"]
    assert res.headers["Cross-Origin-Opener-Policy"] == "same-origin"
    assert res.headers["Cross-Origin-Embedder-Policy"] == "require-corp"
    assert "default-src 'self'" in res.headers["Content-Security-Policy"]
    res, body = _get(server, "/asset/model.obj?x=1")
    assert res.status == 200 and body == FILES["asset/model.obj"]
    for host in (f"localhost:{server.port}", f"LOCALHOST:{server.port}"):
        assert _get(server, "/view.json", host=host)[0].status == 200
    res, body = _get(server, "/view.json", method="HEAD")
    assert res.status == 200 and body == b""


@pytest.mark.parametrize("path", [
    "/../view.json", "/asset/../view.json", "/%2e%2e/%2e%2e/etc/passwd", "/../../../../etc/passwd",
    "/asset/..%2f..%2fetc%2fpasswd", "//etc/passwd", "/etc/passwd", "/asset\\..\\view.json",
    "/asset/", "/asset", "/index.html%00", "/ort/", "/view.json/", "http://evil/view.json",
])
def test_paths_outside_the_view_are_refused(server, path):
    res, body = _get(server, path)
    assert res.status == 404, (path, res.status)
    assert b"root:" not in body


@pytest.mark.parametrize("host", ["evil.example:{port}", "127.0.0.1", "127.0.0.1:1",
                                  "attacker.localhost:{port}", "", "127.0.0.1:{port}.evil.com"])
def test_wrong_host_header_is_refused(server, host):
    res, body = _get(server, "/view.json", host=host.format(port=server.port))
    assert res.status == 421
    assert body != FILES["view.json"]


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "OPTIONS"])
def test_only_get_and_head(server, method):
    assert _get(server, "/view.json", method=method)[0].status == 405


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.10", "example.com", "10.0.0.1", ""])
def test_non_loopback_bind_is_refused(host):
    with pytest.raises(UsageError, match="loopback"):
        check_host(host)
    with pytest.raises(UsageError, match="loopback"):
        ViewServer(FILES, host=host)


def test_loopback_binds():
    assert check_host("localhost") == "127.0.0.1" and check_host("127.0.0.2") == "127.0.0.2"
    with ViewServer(FILES, host="localhost").start() as s:
        assert s.url.startswith("http://127.0.0.1:") and _get(s, "/")[0].status == 200


def test_cli_refuses_non_loopback_bind_before_any_work(capsys, tmp_path):
    code = main(["view", str(tmp_path / "missing.rig"), str(tmp_path / "missing.obj"),
                 "--host", "0.0.0.0", "--no-browser"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "loopback" in err and "--export" in err


def test_cli_errors_are_one_line(capsys, tmp_path, teapot_paths):
    code = main(["view", str(tmp_path / "missing.rig"), str(teapot_paths[0]), "--no-browser"])
    err = capsys.readouterr().err
    assert code != 0 and err.startswith("neuralmls: error:") and err.count("\n") == 1
    code = main(["view", "r.rig", "a.obj", "--port", "70000"])
    assert code == 2 and "0-65535" in capsys.readouterr().err


def test_view_files_and_export(teapot_rig, teapot_paths, tmp_path):
    """What the page needs, checksummed; a large mesh's logits precomputed (those of the
    runtime); the export writes the same files and nothing outside its folder; serving
    writes nothing."""
    pytest.importorskip("onnx")
    from neuralmls.runtime import Rig
    from neuralmls.runtime.formats import open_asset
    from neuralmls.view.bundle import build_view
    view = build_view(teapot_rig, teapot_paths[0], logits="precomputed")
    meta = json.loads(view.files["view.json"])
    assert meta == view.meta
    for entry in [meta["mesh"], meta["logits"], *meta["graphs"].values()]:
        assert hashlib.sha256(view.files[entry["file"]]).hexdigest() == entry["sha256"]
    points = open_asset(teapot_paths[0]).points
    n, k = len(points), len(meta["control_points"]["names"])
    assert meta["asset"]["points"] == n
    mesh = np.frombuffer(view.files["mesh.bin"][:12 * n], "<f4").reshape(n, 3)
    assert np.array_equal(mesh, points.astype(np.float32))
    logits = np.frombuffer(view.files["logits.bin"], "<f4").reshape(n, k)
    rig = Rig.load(teapot_rig, cache=False)
    assert np.abs(logits - rig.logits(points.astype(np.float32).astype(np.float64))).max() < 1e-5
    assert "graphs/weights.onnx" not in view.files and "graphs/pose_rigid.onnx" in view.files
    small = build_view(teapot_rig, teapot_paths[0])  # auto: a small mesh runs the network
    assert small.meta["logits"] is None and "graphs/weights.onnx" in small.files
    before = sorted(p.name for p in tmp_path.iterdir())
    with ViewServer(small.files).start() as s:
        for path in small.files:
            res, body = _get(s, "/" + path)
            assert res.status == 200 and body == small.files[path]
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    out = tmp_path / "export"
    assert main(["view", str(teapot_rig), str(teapot_paths[0]), "--export", str(out), "-q"]) == 0
    written = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert written == set(small.files)
    assert json.loads((out / "view.json").read_text())["rig"] == small.meta["rig"]


def test_asset_references_stay_in_the_asset_folder(tmp_path, teapot_rig):
    """An OBJ whose mtllib and textures point outside its folder: those are not served."""
    pytest.importorskip("onnx")
    from neuralmls.view.bundle import shown_files
    (tmp_path / "secret.txt").write_text("secret")
    folder = tmp_path / "asset"
    folder.mkdir()
    (folder / "m.mtl").write_text("newmtl a\nmap_Kd ../secret.txt\nmap_Ka tex.png\n")
    (folder / "tex.png").write_bytes(b"\x89PNG")
    (folder / "x.obj").write_text("mtllib ../secret.txt m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    display, files = shown_files("obj", folder / "x.obj")
    assert sorted(files) == ["asset/m.mtl", "asset/tex.png", "asset/x.obj"]
    assert display["materials"] == ["asset/m.mtl"]


def test_export_never_replaces_its_inputs(teapot_rig, teapot_paths, tmp_path, capsys):
    """An export folder where the asset itself would be written over is refused, with
    nothing written."""
    pytest.importorskip("onnx")
    import shutil
    folder = tmp_path / "out"
    (folder / "asset").mkdir(parents=True)
    asset = folder / "asset" / "model.obj"
    shutil.copy(teapot_paths[0], asset)
    (folder / "asset" / "m.mtl").write_text("newmtl red\nKd 0.8 0.2 0.2\n")
    asset.write_text("mtllib m.mtl\n" + asset.read_text())  # served as it is: asset/model.obj
    before = asset.read_bytes()
    code = main(["view", str(teapot_rig), str(asset), "--export", str(folder), "-q"])
    err = capsys.readouterr().err
    assert code != 0 and err.startswith("neuralmls: error:") and err.count("\n") == 1
    assert asset.read_bytes() == before and sorted(p.name for p in folder.iterdir()) == ["asset"]


def test_prepare_graph_gives_the_rigs_weights(teapot_rig, teapot_paths):
    """The page's prepare graph (points, logits, temperature -> weights and the rest part
    of MLS, no network) under plain onnxruntime gives Rig.weights, lock included, at
    several temperatures: what the heat map shows."""
    pytest.importorskip("onnx")
    import onnxruntime as ort

    from neuralmls.exporters.portable import prepare_graph
    from neuralmls.runtime import Rig
    from neuralmls.runtime.formats import open_asset
    from neuralmls.runtime.rig_format import read_rig
    manifest, model = read_rig(teapot_rig)
    rig = Rig.load(teapot_rig, cache=False)
    proto = prepare_graph(manifest, model, "rigid", anchors=rig.anchor_logits)
    session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    points = open_asset(teapot_paths[0]).points.astype(np.float32)
    points = np.vstack([points, np.asarray(rig.control_points, dtype=np.float32)])  # in the lock
    logits = rig.logits(points.astype(np.float64)).astype(np.float32)
    for t in (0.3, 1.0, 4.0):
        got = session.run(["weights"], {"points": points, "logits": logits,
                                        "temperature": np.array(t, np.float32)})[0]
        assert np.abs(got - rig.weights(points.astype(np.float64), temperature=t)).max() < 1e-5


def test_prepare_then_pose_graph_is_the_mls_graph(teapot_rig, teapot_paths):
    """The page's split (the prepare graph once per temperature and mode, the pose graph
    once per pose) computes exactly what the portable mls_<mode> graph does, bit for bit,
    in every mode, at several temperatures, for the rest pose, a small pose and one far
    off."""
    pytest.importorskip("onnx")
    import onnxruntime as ort

    from neuralmls.exporters.portable import build_graphs, pose_graph, prepare_graph
    from neuralmls.runtime import Rig
    from neuralmls.runtime.formats import open_asset
    from neuralmls.runtime.rig_format import read_rig
    manifest, model = read_rig(teapot_rig)
    rig = Rig.load(teapot_rig, cache=False)

    def session(proto):
        return ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    graphs = build_graphs(manifest, model, anchors=rig.anchor_logits)
    points = open_asset(teapot_paths[0]).points.astype(np.float32)
    points = np.vstack([points, np.asarray(rig.control_points, dtype=np.float32)])
    logits = rig.logits(points.astype(np.float64)).astype(np.float32)
    rest = np.asarray(rig.control_points, dtype=np.float32)
    rng = np.random.default_rng(3)
    poses = [rest, rest + rng.normal(0, 0.05, rest.shape).astype(np.float32),
             rest * np.float32(-3.0)]
    for mode in ("rigid", "similarity", "affine"):
        mls = session(graphs[f"mls_{mode}"])
        prepare = session(prepare_graph(manifest, model, mode, anchors=rig.anchor_logits))
        pose = session(pose_graph(manifest, mode))
        for t in (0.3, 1.0, 4.0):
            temperature = np.array(t, np.float32)
            _, w_rest, onehot, terms = prepare.run(
                ["weights", "rest", "onehot", "terms"],
                {"points": points, "logits": logits, "temperature": temperature})
            assert terms.dtype == np.float64
            for targets in poses:
                want = mls.run(None, {"points": points, "logits": logits, "targets": targets,
                                      "temperature": temperature})
                got = pose.run(None, {"rest": w_rest, "onehot": onehot, "terms": terms,
                                      "targets": targets})
                for a, b in zip(want, got, strict=True):
                    assert a.dtype == b.dtype and np.array_equal(a, b), (mode, t)
