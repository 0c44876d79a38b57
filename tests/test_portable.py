"""Portable rigs (neuralmls export): the exported ONNX graphs, run by plain onnxruntime
(a script importing only onnxruntime and numpy, tests/portable_run.py) and by
onnxruntime-node (tests/portable_run.js), give Rig.deform's results; the MLS graph holds
on the MLS tests' hard cases; the graphs pass onnx.checker and their graph_check
profiles; README's examples run as written; errors are one line."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SHAPES, file_sha, rewrite_rig, shape_dir

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from neuralmls.cli import main  # noqa: E402
from neuralmls.runtime import Rig, mls  # noqa: E402
from neuralmls.runtime.control_points import load_control_points  # noqa: E402
from neuralmls.runtime.graph_check import (GraphRejected, check_graph,  # noqa: E402
                                           check_portable_graph)

SHAPE_NAMES = sorted(p.name for p in SHAPES.iterdir() if (p / "model.obj").exists()) \
    if SHAPES.is_dir() else ["teapot"]
NODE_SHAPES = ("teapot", "chair_b")
TEMPERATURES = (0.3, 1.0, 4.0)
LOW_T = 0.05
MODES = ("rigid", "similarity", "affine")
RUNNER = ROOT / "tests" / "portable_run.py"
NODE_RUNNER = ROOT / "tests" / "portable_run.js"
ORT_NODE = ROOT / ".node" / "node_modules" / "onnxruntime-node"


def _points(name):
    import trimesh
    mesh = trimesh.load(shape_dir(name) / "model.obj", process=False, force="mesh")
    # the graphs take float32 points: the runtime gets the same values
    return np.asarray(mesh.vertices, dtype=np.float32).astype(np.float64)


def _deformations(rig, name):
    spec = load_control_points(shape_dir(name) / "control_points.json")
    return {d.name: d.resolve(rig.names, rig.control_points) for d in spec.deformations}


def _export(rig_path, folder):
    assert main(["export", str(rig_path), "-o", str(folder), "-q"]) == 0
    return json.loads((folder / "portable.json").read_text())


def _run(folder, work, points, runs, node=False):
    """Run ``runs`` [(graph, targets, T)] through a runner -> [(deformed, linear)]."""
    work.mkdir(exist_ok=True)
    points.astype("<f4").tofile(work / "points.f32")
    job = {"points": "points.f32", "runs": [
        {"graph": g, "targets": np.asarray(q, float).ravel().tolist(), "temperature": t,
         "out": f"o{i}.f32", "linear": f"l{i}.f32"} for i, (g, q, t) in enumerate(runs)]}
    (work / "job.json").write_text(json.dumps(job))
    if node:
        cmd = ["node", str(NODE_RUNNER), str(ORT_NODE), str(folder), str(work / "job.json")]
    else:
        cmd = [sys.executable, str(RUNNER), str(folder), str(work / "job.json")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    if not node:
        assert json.loads(proc.stdout.strip().splitlines()[-1]) == []  # onnxruntime + numpy only
    n = len(points)
    return [(np.fromfile(work / f"o{i}.f32", "<f4").reshape(n, 3),
             np.fromfile(work / f"l{i}.f32", "<f4").reshape(n, 3, 3)) for i in range(len(runs))]


def _covariance(points, weights, p, q):
    """S (n, 3, 3) of rigid MLS in float64, moments about the dominant control point."""
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum(axis=1, keepdims=True)
    r = w.argmax(axis=1)
    dp, dq = p[None] - p[r][:, None], q[None] - q[r][:, None]
    mp, mq = np.einsum("nk,nka->na", w, dp), np.einsum("nk,nka->na", w, dq)
    return np.einsum("nk,nka,nkb->nab", w, dp, dq) - mp[:, :, None] * mq[:, None, :]


def _objective_gap(s, rot, rot_ref):
    """max relative shortfall of tr(R S) below the runtime's tr(R_ref S) (rows with S != 0)."""
    got = np.einsum("nab,nba->n", rot.astype(np.float64), s)
    best = np.einsum("nab,nba->n", rot_ref, s)
    scale = np.linalg.norm(s, axis=(1, 2))
    live = scale > 1e-300
    if not live.any():
        return 0.0
    return float(((best - got)[live] / np.maximum(np.abs(best[live]), scale[live])).max())


@pytest.fixture(scope="module")
def exported(trained_rig, tmp_path_factory):
    """Factory: (rig path, export folder, metadata) for a shared shape."""
    cache = {}

    def get(name):
        if name not in cache:
            path = trained_rig(name)
            folder = tmp_path_factory.mktemp("portable") / name
            cache[name] = (path, folder, _export(path, folder))
        return cache[name]
    return get


# --------------------------------------------------------------------------- parity
@pytest.mark.parametrize("name", SHAPE_NAMES)
def test_python_parity_on_every_shared_shape(exported, tmp_path, name):
    """Every deformation, T in {0.3, 1, 4}, every mode (the composed graphs; the
    MLS-from-logits graphs at T = 1): within 1e-5 of the diagonal; at T = 0.05 (rigid,
    similarity) within 1e-3, with the rotation's objective within 1e-6 of the runtime's."""
    rig_path, folder, meta = exported(name)
    rig = Rig.load(rig_path, cache=False)
    pts = _points(name)
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    cases = [(f"deform_{mode}", q, t, d) for d, q in _deformations(rig, name).items()
             for t in TEMPERATURES for mode in MODES]
    cases += [(f"mls_{mode}", q, 1.0, d) for d, q in _deformations(rig, name).items()
              for mode in MODES]  # the same MLS nodes, fed the logits
    cases += [(f"deform_{mode}", q, LOW_T, d) for d, q in _deformations(rig, name).items()
              for mode in ("rigid", "similarity")]
    results = _run(folder, tmp_path, pts, [(g, q, t) for g, q, t, _ in cases])
    worst = {}
    for (graph, q, t, d), (out, lin) in zip(cases, results, strict=True):
        mode = graph.split("_", 1)[1]
        ref, maps = rig.deform(pts, q, temperature=t, mode=mode, return_transforms=True)
        err = float(np.linalg.norm(out - ref, axis=1).max()) / diag
        limit = 1e-5 if t != LOW_T else 1e-3
        assert err <= limit, f"{name} {d} {graph} T={t}: {err:.3g} of the diagonal"
        worst[(graph, t)] = max(worst.get((graph, t), 0.0), err)
        if t == LOW_T and mode == "rigid":
            s = _covariance(pts, rig.weights(pts, t), rig.control_points, q)
            gap = _objective_gap(s, lin, maps)
            assert gap <= 1e-6, f"{name} {d} T={t}: tr(RS) {gap:.3g} below the runtime's"
    print(name, {f"{g}@{t:g}": f"{e:.1e}" for (g, t), e in sorted(worst.items())})


@pytest.mark.skipif(shutil.which("node") is None or not ORT_NODE.exists(),
                    reason="node or onnxruntime-node not found (make onnxruntime-node)")
@pytest.mark.parametrize("name", NODE_SHAPES)
def test_node_parity(exported, tmp_path, name):
    rig_path, folder, _ = exported(name)
    rig = Rig.load(rig_path, cache=False)
    pts = _points(name)
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    cases = [(f"deform_{mode}", q, t) for q in _deformations(rig, name).values()
             for t in TEMPERATURES for mode in MODES]
    cases += [("mls_rigid", q, 1.0) for q in _deformations(rig, name).values()]
    node = _run(folder, tmp_path / "node", pts, cases, node=True)
    for (graph, q, t), (out, _) in zip(cases, node, strict=True):
        ref = rig.deform(pts, q, temperature=t, mode=graph.split("_", 1)[1])
        err = float(np.linalg.norm(out - ref, axis=1).max()) / diag
        assert err <= 1e-5, f"{name} {graph} T={t} under onnxruntime-node: {err:.3g}"


def _legacy(src, dst, form):
    """The rig at src as a lockless rig or a format-2 rig with the singular lock."""
    def edit(m):
        m = json.loads(json.dumps(m))
        radius = m["defaults"].pop("lock")["radius"]
        if form == "singular":
            m["defaults"]["lock_radius"] = radius
            m["format_version"] = 2
        return m
    return rewrite_rig(src, dst, manifest=edit)


@pytest.mark.parametrize("form", ["none", "singular"])
def test_rigs_written_before_export_with_their_lock(exported, tmp_path, form):
    rig_path, _, _ = exported("teapot")
    path = _legacy(rig_path, tmp_path / f"{form}.rig", form)
    before = file_sha(path)
    folder = tmp_path / "export"
    meta = _export(path, folder)
    assert meta["defaults"]["lock"] == (None if form == "none" else {
        "form": "singular", "radius": json.loads(json.dumps(
            Rig.load(path, cache=False).manifest["defaults"]["lock_radius"]))})
    rig = Rig.load(path, cache=False)
    pts = np.vstack([_points("teapot"), rig.control_points])  # exactly at the locks too
    q = next(iter(_deformations(rig, "teapot").values()))
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    session = ort.InferenceSession(str(folder / "weights.onnx"), providers=["CPUExecutionProvider"])
    for t in TEMPERATURES:
        w, _ = session.run(None, {"points": pts.astype(np.float32),
                                  "temperature": np.array(t, np.float32)})
        np.testing.assert_allclose(w, rig.weights(pts, t), atol=2e-6)
    runs = [(f"deform_{m}", q, t) for m in MODES for t in TEMPERATURES]
    for (graph, _, t), (out, _) in zip(runs, _run(folder, tmp_path / "w", pts, runs), strict=True):
        ref = rig.deform(pts, q, temperature=t, mode=graph.split("_", 1)[1])
        assert np.linalg.norm(out - ref, axis=1).max() / diag <= 1e-5, (graph, t)
    assert file_sha(path) == before


def test_weights_graph_carries_the_blend_lock(exported):
    """At and below the default temperature each control point is one-hot at itself."""
    rig_path, folder, meta = exported("teapot")
    rig = Rig.load(rig_path, cache=False)
    assert meta["defaults"]["lock"]["form"] == "blend"
    session = ort.InferenceSession(str(folder / "weights.onnx"), providers=["CPUExecutionProvider"])
    for t in (0.5 * rig.default_temperature, rig.default_temperature, 3.0):
        w, logits = session.run(None, {"points": rig.control_points.astype(np.float32),
                                       "temperature": np.array(t, np.float32)})
        np.testing.assert_allclose(w, rig.weights(rig.control_points, t), atol=2e-6)
        np.testing.assert_allclose(logits, rig.logits(rig.control_points), atol=1e-4)
        if t <= rig.default_temperature:
            np.testing.assert_allclose(np.diagonal(w), 1.0, atol=1e-6)


# --------------------------------------------------------------------------- hard cases
def _mls_session(p, mode):
    """An MLS graph that takes the weights directly: points, weights, targets."""
    from onnx import TensorProto, helper

    from neuralmls.exporters.portable_graph import GraphBuilder, mls_nodes
    k = len(p)
    b = GraphBuilder("t/")
    out, lin = mls_nodes(b, "points", "weights", "targets", p, mode)
    graph = helper.make_graph(b.nodes, "hard_case", [
        helper.make_tensor_value_info("points", TensorProto.FLOAT, ["N", 3]),
        helper.make_tensor_value_info("weights", TensorProto.FLOAT, ["N", k]),
        helper.make_tensor_value_info("targets", TensorProto.FLOAT, [k, 3])],
        [helper.make_tensor_value_info(out, TensorProto.FLOAT, ["N", 3]),
         helper.make_tensor_value_info(lin, TensorProto.FLOAT, ["N", 3, 3])], b.initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


def _hard_cases():
    rng = np.random.default_rng(7)
    cases = {}
    # half-turn ties (test_mls): every optimum a half turn, chosen by the tie rule
    p = np.full((7, 3), -18.691427)
    p[0, 0] = 0.0
    q = np.zeros((7, 3))
    q[0, 0], q[4, 0] = 1.0, 7.0
    w = np.ones((2, 7))
    w[:, 0] += 1e-6
    cases["half-turn tie"] = (np.zeros((2, 3)), w, p, q)
    line = np.linspace(-1, 1, 5)[:, None] * np.array([[0.3, -0.5, 0.8]])
    x = rng.normal(size=(400, 3))
    cases["collinear"] = (x, rng.random((400, 5)) ** 4 + 1e-6, line, line @ np.diag([1, -1, -1]) + 0.1)
    cases["collinear flipped"] = (x, rng.random((400, 5)) ** 4, line, -line)
    plane = np.c_[rng.normal(size=(6, 2)), np.zeros(6)]
    cases["coplanar"] = (x, rng.random((400, 6)) ** 4 + 1e-6, plane, plane + rng.normal(size=(6, 3)) * 0.3)
    cases["k = 1"] = (x, np.ones((400, 1)), np.zeros((1, 3)), np.array([[1.0, 2, 3]]))
    p2 = rng.normal(size=(2, 3))
    cases["k = 2"] = (x, rng.random((400, 2)) + 1e-3, p2, p2 + rng.normal(size=(2, 3)))
    p6 = rng.normal(size=(6, 3))
    q6 = p6 + rng.normal(size=(6, 3))
    cases["one-hot weights"] = (p6, np.eye(6), p6, q6)
    near = np.eye(6) * (1 - 1e-7) + 1e-7 * rng.random((6, 6)) * (1 - np.eye(6))
    cases["points at control points"] = (p6, near, p6, q6)
    cases["zero covariance"] = (x, rng.random((400, 6)) + 1e-3, p6, np.tile(q6[:1], (6, 1)))
    for eps in (1e-8, 1e-20, 1e-35):
        u = rng.random((50, 6))
        u[:, 2] = 0.0
        w = u * eps
        w[:, 2] = 1.0
        cases[f"nearly one-hot {eps:g}"] = (p6[2] + 0.1 * rng.normal(size=(50, 3)), w, p6,
                                            p6 @ _rotation(rng).T + 0.2 * rng.normal(size=(6, 3)))
    cases["random targets"] = (x, rng.random((400, 6)) ** 4 + 1e-6, p6, rng.normal(size=(6, 3)) * 2)
    return cases


def _rotation(rng):
    from conftest import random_rotation
    return random_rotation(rng)


@pytest.mark.parametrize("case", sorted(_hard_cases()))
@pytest.mark.parametrize("mode", MODES)
def test_mls_graph_on_the_hard_cases(case, mode):
    x, w, p, q = _hard_cases()[case]
    w32 = np.asarray(w, dtype=np.float32)
    x = np.asarray(x, np.float32).astype(np.float64)
    p, q = np.asarray(p, float), np.asarray(q, float)
    ref, maps = mls.deform(x, w32, p, q, mode=mode, return_transforms=True)
    out, lin = _mls_session(p, mode).run(None, {"points": x.astype(np.float32), "weights": w32,
                                                "targets": q.astype(np.float32)})
    both = np.vstack([x, p, q])
    diag = max(float(np.linalg.norm(both.max(axis=0) - both.min(axis=0))), 1e-12)
    err = float(np.linalg.norm(out - ref, axis=1).max()) / diag
    assert err <= 1e-3, f"{case} {mode}: {err:.3g} of the diagonal"
    if mode == "rigid":
        assert _objective_gap(_covariance(x, w32, p, q), lin, maps) <= 1e-6
        np.testing.assert_allclose(np.linalg.det(lin.astype(np.float64)), 1.0, atol=1e-5)


def test_rotation_graph_matches_the_runtime_on_degenerate_covariances():
    """The rotation alone on the covariances of test_mls (small, rank 2, rank 1, ties)."""
    from onnx import TensorProto, helper

    from neuralmls.exporters.portable_graph import GraphBuilder, rotation_nodes
    b = GraphBuilder("r/")
    rot = b.concat(rotation_nodes(b, b.columns("s", 9), b.const(np.zeros((1, 1)))))
    graph = helper.make_graph(b.nodes, "rotation", [
        helper.make_tensor_value_info("s", TensorProto.DOUBLE, ["N", 9])],
        [helper.make_tensor_value_info(rot, TensorProto.DOUBLE, ["N", 9])], b.initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    s = rng.normal(size=(20000, 3, 3))
    s[::7] *= 1e-6
    s[::11, :, 2] = 0.0
    s[::13] = np.einsum("ni,nj->nij", rng.normal(size=(len(s[::13]), 3)),
                        rng.normal(size=(len(s[::13]), 3)))
    ties = np.zeros((20, 3, 3))
    ties[:, 0, 0] = -1.0
    ties += 1e-15 * rng.standard_normal(ties.shape)
    s = np.concatenate([s, ties, np.zeros((1, 3, 3))])
    r = session.run(None, {"s": s.reshape(-1, 9)})[0].reshape(-1, 3, 3)
    ref = mls.best_rotation(s)
    assert _objective_gap(s, r, mls.best_rotation_svd(s)) <= 1e-9
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)
    np.testing.assert_allclose(r[-21:-1], np.broadcast_to(np.diag([-1.0, 1, -1]), (20, 3, 3)),
                               atol=1e-9)  # the runtime's pick among the tied half turns
    np.testing.assert_allclose(r[-1], np.eye(3))
    unique = np.ones(len(s), bool)
    unique[:20000][::13] = False
    assert np.abs(r - ref)[unique].max() <= 1e-6


# --------------------------------------------------------------------------- trust
def test_every_exported_graph_passes_its_checks(exported):
    _, folder, meta = exported("teapot")
    k = len(meta["control_points"]["names"])
    assert set(meta["graphs"]) == {"weights", *(f"{g}_{m}" for g in ("mls", "deform") for m in MODES)}
    for key, entry in meta["graphs"].items():
        data = (folder / entry["file"]).read_bytes()
        model = onnx.load_from_string(data)
        onnx.checker.check_model(model, full_check=True)
        assert {o.domain for o in model.opset_import} == {""}
        assert [o.version for o in model.opset_import] == [17]
        assert not {"Loop", "Scan", "If"} & {n.op_type for n in model.graph.node}
        for value in [*model.graph.input, *model.graph.output]:
            dims = value.type.tensor_type.shape.dim
            assert all(d.dim_value or d.dim_param == "N" for d in dims)
            assert [d.dim_param for d in dims[1:]] == [""] * (len(dims) - 1)  # only N dynamic
        assert entry["nodes"] == len(model.graph.node)
        if key == "weights":
            check_graph(data, k)
            with pytest.raises(GraphRejected):
                check_portable_graph(data, k)
        else:
            summary = check_portable_graph(data, k)
            assert summary.outputs == ("deformed", "linear")
            with pytest.raises(GraphRejected):
                check_graph(data, k)


def _edited(data, edit):
    model = onnx.load_from_string(data)
    edit(model.graph)
    return model.SerializeToString()


def _portable_cases():
    from onnx import helper
    return {
        "loop": (lambda g: g.node.append(helper.make_node("Loop", ["a", "b"], ["c"])),
                 "operator 'Loop'"),
        "batch-by-batch MatMul": (lambda g: g.node.append(helper.make_node(
            "MatMul", [g.node[0].output[0], g.node[0].output[0]], ["gram"])),
            "MatMul weight must be a 2-D initializer"),
        "too many nodes": (lambda g: g.node.extend(
            helper.make_node("Neg", [g.input[0].name], [f"n{i}"]) for i in range(1600)),
            "nodes (at most 1536)"),
        "rank-3 reshape elsewhere": (lambda g: g.node.append(helper.make_node(
            "Reshape", [g.input[0].name, next(t.name for t in g.initializer
                                               if t.data_type == 7)], ["r3"])),
            "Reshape only of [N, 9]"),
        "custom domain": (lambda g: g.node.append(helper.make_node(
            "Neg", [g.input[0].name], ["evil"], domain="evil.ops")), "domain"),
    }


@pytest.mark.parametrize("case", sorted(_portable_cases()))
def test_the_portable_profile_refuses_what_it_does_not_know(exported, case):
    _, folder, meta = exported("teapot")
    k = len(meta["control_points"]["names"])
    edit, text = _portable_cases()[case]
    data = _edited((folder / "mls_rigid.onnx").read_bytes(), edit)
    with pytest.raises(GraphRejected, match=re.escape(text)):
        check_portable_graph(data, k)


def test_the_weights_profile_takes_only_the_locks_ops(exported):
    """MLS ops (Sqrt, ArgMax, float64) stay refused in a weighting graph."""
    from onnx import helper
    _, folder, meta = exported("teapot")
    k = len(meta["control_points"]["names"])
    data = (folder / "weights.onnx").read_bytes()
    for node, text in ((helper.make_node("Sqrt", ["logits"], ["root"]), "operator 'Sqrt'"),
                       (helper.make_node("ArgMax", ["logits"], ["top"], axis=1), "operator 'ArgMax'"),
                       (helper.make_node("Cast", ["logits"], ["wide"], to=11), "Cast to data type 11"),
                       (helper.make_node("MatMul", ["logits", "logits"], ["gram"]),
                        "MatMul weight must be a 2-D initializer")):
        with pytest.raises(GraphRejected, match=re.escape(text)):
            check_graph(_edited(data, lambda g, node=node: g.node.append(node)), k)


# --------------------------------------------------------------------------- CLI
def test_inspect_lists_the_graphs(exported, capsys):
    _, folder, meta = exported("teapot")
    assert main(["inspect", str(folder)]) == 0
    out = capsys.readouterr().out
    assert meta["rig"]["sha256"] in out
    for entry in meta["graphs"].values():
        assert entry["file"] in out
    assert "targets float32 [8, 3]" in out and "linear float32 [N, 3, 3]" in out
    assert main(["inspect", str(folder), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["graphs"]["weights"]["outputs"][0]["name"] == "weights"
    assert main(["inspect", str(folder), "--expect-sha256", meta["rig"]["sha256"]]) == 0
    capsys.readouterr()
    _one_line_error(capsys, ["inspect", str(folder), "--expect-sha256", "0" * 64], 5,
                    "not the expected")


def _one_line_error(capsys, argv, code, text):
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and text in err and "Traceback" not in err, err


def test_export_errors_are_one_line_and_write_nothing(exported, tmp_path, capsys):
    rig_path, folder, _ = exported("teapot")
    before = file_sha(rig_path)
    _one_line_error(capsys, ["export", str(rig_path), "-o", str(tmp_path / "no" / "dir")], 6,
                    "parent folder does not exist")
    assert not (tmp_path / "no").exists()
    (tmp_path / "file").write_text("x")
    _one_line_error(capsys, ["export", str(rig_path), "-o", str(tmp_path / "file")], 6,
                    "not a folder")
    assert (tmp_path / "file").read_text() == "x"
    bad = tmp_path / "bad.rig"
    bad.write_bytes(Path(rig_path).read_bytes()[:-10])
    _one_line_error(capsys, ["export", str(bad), "-o", str(tmp_path / "out")], 5, "bad.rig")
    assert not (tmp_path / "out").exists()
    _one_line_error(capsys, ["export", str(rig_path), "-o", str(tmp_path / "o2"), "--modes",
                             "rigid,bogus"], 2, "modes are")
    assert file_sha(rig_path) == before
    # a graph edited after the export: inspect refuses the folder
    edited = tmp_path / "edited"
    shutil.copytree(folder, edited)
    (edited / "mls_rigid.onnx").write_bytes((edited / "mls_rigid.onnx").read_bytes() + b"\0")
    _one_line_error(capsys, ["inspect", str(edited)], 5, "does not match its sha256")
    _one_line_error(capsys, ["inspect", str(tmp_path)], 5, "portable.json")


# --------------------------------------------------------------------------- README
def _readme_blocks():
    """README's Python example (its section "Using a rig without this package") and the
    Node one of docs/portable.md, the page that section links to."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Using a rig without this package", 1)[1].split("\n## ", 1)[0]
    assert "(docs/portable.md)" in section
    page = (ROOT / "docs" / "portable.md").read_text()
    return {**dict(re.findall(r"```(js)\n(.*?)```", page, re.S)),
            **dict(re.findall(r"```(python)\n(.*?)```", section, re.S))}


def test_readme_examples_run_as_written(exported, tmp_path):
    """README's Python (onnxruntime + numpy) and docs/portable.md's Node examples, in a
    folder holding the export as teapot_portable/ and the asset's points as points.f32."""
    rig_path, folder, _ = exported("teapot")
    blocks = _readme_blocks()
    assert set(blocks) == {"python", "js"}
    assert len(blocks["python"].strip().splitlines()) <= 20
    shutil.copytree(folder, tmp_path / "teapot_portable")
    rig = Rig.load(rig_path, cache=False)
    pts = _points("teapot")
    pts.astype("<f4").tofile(tmp_path / "points.f32")
    (tmp_path / "example.py").write_text(blocks["python"])
    proc = subprocess.run([sys.executable, "example.py"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    q = rig.control_points.copy()
    q[0] += (0.0, 0.1, 0.0)  # what the examples do: lift the first control point
    ref = rig.deform(pts, q)
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    out = np.fromfile(tmp_path / "deformed.f32", "<f4").reshape(-1, 3)
    assert np.linalg.norm(out - ref, axis=1).max() / diag <= 1e-5
    if shutil.which("node") is None or not ORT_NODE.exists():
        pytest.skip("node or onnxruntime-node not found (make onnxruntime-node)")
    (tmp_path / "deformed.f32").unlink()
    (tmp_path / "example.js").write_text(blocks["js"])
    env = dict(os.environ, NODE_PATH=str(ORT_NODE.parent))
    proc = subprocess.run(["node", "example.js"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = np.fromfile(tmp_path / "deformed.f32", "<f4").reshape(-1, 3)
    assert np.linalg.norm(out - ref, axis=1).max() / diag <= 1e-5


def test_export_needs_onnx_not_torch(exported, tmp_path):
    """The export runs where torch cannot be imported; without onnx it is exit 8."""
    rig_path, _, _ = exported("teapot")
    block = ("import sys\nclass B:\n    def find_spec(self, name, path=None, target=None):\n"
             "        if name.split('.')[0] in BLOCKED:\n"
             "            raise ImportError(f'No module named {name!r} (blocked by test)')\n"
             "sys.meta_path.insert(0, B())\nfrom neuralmls.cli import main\n")
    for blocked, code in ((("torch",), 0), (("torch", "onnx"), 8)):
        out = tmp_path / "-".join(blocked)
        script = (f"BLOCKED = {blocked!r}\n" + block
                  + f"rc = main(['export', {str(rig_path)!r}, '-o', {str(out)!r}, '-q'])\n"
                  "print(rc, 'torch' in sys.modules)\n")
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                              timeout=300)
        assert proc.stdout.split() == [str(code), "False"], proc.stdout + proc.stderr[-2000:]
        assert (out / "portable.json").exists() == (code == 0)
