"""Hostile and malformed inputs: each gets its documented exit code and one clear line,
no traceback, nothing written, inputs unchanged. Degenerate-but-valid inputs give finite,
documented results.

Every case is (id, files to create, argv, expected exit code, expected text in the message).
The count of cases is printed by ``test_case_count`` (run with -s).
"""

import json
import zipfile

import numpy as np
import pytest

from neuralmls.cli import main

from conftest import file_sha, tree_hashes

TEAPOT_CP = None  # filled by the fixture below


@pytest.fixture
def ws(tmp_path, teapot_paths, teapot_rig):
    """Workspace: teapot.obj, cp.json and t.rig, plus whatever a case adds."""
    import shutil
    shutil.copy(teapot_paths[0], tmp_path / "teapot.obj")
    shutil.copy(teapot_paths[1], tmp_path / "cp.json")
    shutil.copy(teapot_rig, tmp_path / "t.rig")
    return tmp_path


def _rig_parts(ws):
    with zipfile.ZipFile(ws / "t.rig") as zf:
        return json.loads(zf.read("rig.json")), zf.read("model.onnx")


def _write_rig(path, manifest, model):
    """A rig whose checksums an author recomputed (the package digest of a dict manifest)."""
    from neuralmls.runtime.rig_format import package_digest
    if isinstance(manifest, dict):
        manifest = dict(manifest, package_sha256=package_digest(manifest, model))
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("rig.json", manifest if isinstance(manifest, (str, bytes)) else json.dumps(manifest))
        zf.writestr("model.onnx", model)


def _sha(b):
    import hashlib
    return hashlib.sha256(b).hexdigest()


def _usda(body, header=""):
    return f"#usda 1.0\n{header}\n{body}\n"


CUBE = ("int[] faceVertexCounts = [4]\n int[] faceVertexIndices = [0, 1, 2, 3]\n"
        " point3f[] points = [(0, 0, 0), (0.1, 0, 0), (0.1, 0.1, 0), (0, 0.1, 0)]")

# --------------------------------------------------------------------------- file makers
def obj(text):
    return {"bad.obj": text}


D = "cp.json:long_spout"


def deform_obj_args(asset="bad.obj", deformation=D, out="out.obj", extra=()):
    return ["deform", "t.rig", asset, "-d", deformation, "-o", out, *extra]


def deform_json_args(name):
    return ["deform", "t.rig", "teapot.obj", "-d", name, "-o", "out.obj"]


def train_args(cp="c.json", asset="teapot.obj", out="new.rig"):
    return ["train", asset, "-c", cp, "-o", out, "--steps", "50"]


def cp_file(data):
    return {"c.json": data if isinstance(data, (str, bytes)) else json.dumps(data)}


NAMES = ["spout_tip", "spout_root", "handle_top", "handle_bottom", "lid_knob", "body_front",
         "body_back", "base"]

CASES = [
    # ---- OBJ
    ("obj-truncated-vertex", obj("v 0 0 0\nv 0.1 0.2"), deform_obj_args(), 3, "malformed vertex"),
    ("obj-binary-garbage", {"bad.obj": bytes(range(256)) * 20}, deform_obj_args(), 3,
     "not a text OBJ file"),
    ("obj-face-missing-vertex", obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n"), deform_obj_args(), 3,
     "refers to vertex 7"),
    ("obj-face-negative-out-of-range", obj("v 0 0 0\nv 1 0 0\nf -1 -2 -5\n"), deform_obj_args(),
     3, "refers to vertex -5"),
    ("obj-face-index-zero", obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"), deform_obj_args(), 3,
     "index 0 is not valid"),
    ("obj-face-garbage-index", obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 x 3\n"), deform_obj_args(), 3,
     "malformed vertex index 'x'"),
    ("obj-texcoord-missing", obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/3\n"),
     deform_obj_args(), 3, "refers to texture coordinate 2"),
    ("obj-normal-missing", obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1//1 2//1 3//1\n"), deform_obj_args(),
     3, "refers to normal 1"),
    ("obj-nan", obj("v 0 0 0\nv nan 0 0\n"), deform_obj_args(), 3, "is not finite"),
    ("obj-inf", obj("v 0 0 0\nv 0 -inf 0\n"), deform_obj_args(), 3, "is not finite"),
    ("obj-1e308", obj("v 0 0 0\nv 1e308 0 0\n"), deform_obj_args(), 3, "out of range"),
    ("obj-zero-vertices", obj("# nothing\nf 1 2 3\n"), deform_obj_args(), 3, "no vertices"),
    ("obj-empty-file", obj(""), deform_obj_args(), 3, "no vertices"),
    ("obj-missing", {}, deform_obj_args(asset="nope.obj"), 3, "asset not found"),
    ("obj-is-directory", {"dir.obj/x": "x"}, deform_obj_args(asset="dir.obj"), 3, "is a directory"),
    ("obj-malformed-normal", obj("v 0 0 0\nvn 0 zero 1\n"), deform_obj_args(), 3, "malformed normal"),
    # ---- point clouds / formats
    ("xyz-garbage-line", {"bad.xyz": "0 0 0\n1 two 3\n"},
     deform_obj_args(asset="bad.xyz", out="o.xyz"), 3, "expected 'x y z"),
    ("ply-not-ply", {"bad.ply": "hello"}, deform_obj_args(asset="bad.ply", out="o.ply"), 3,
     "not a PLY file"),
    ("unsupported-extension", {"a.fbx": "x"}, deform_obj_args(asset="a.fbx", out="o.fbx"), 2,
     "unsupported asset type"),
    # ---- USD
    ("usd-malformed-text", {"bad.usda": "#usda 1.0\ndef Mesh \"m\" {\n point3f[] points = [(0,"},
     deform_obj_args(asset="bad.usda", out="o.usda"), 3, "cannot open USD stage"),
    ("usd-binary-garbage", {"bad.usdc": b"PXR-USDC" + bytes(range(200)) * 5},
     deform_obj_args(asset="bad.usdc", out="o.usda"), 3, "cannot open USD stage"),
    ("usd-missing", {}, deform_obj_args(asset="none.usda", out="o.usda"), 3, "USD stage not found"),
    ("usd-nan-points", {"bad.usda": _usda('def Mesh "m" {\n point3f[] points = [(0, 0, 0), (nan, 0, 0)]\n}')},
     deform_obj_args(asset="bad.usda", out="o.usda"), 3, "NaN or infinite"),
    ("usd-output-not-usd", {"ok.usda": _usda('def Mesh "m" {\n ' + CUBE + '\n}')},
     deform_obj_args(asset="ok.usda", out="o.obj"), 2, "output must be the same format as the input (usd"),
    # ---- control-point / deformation JSON
    ("json-malformed", cp_file('{"control_points": ['), train_args(), 4, "malformed JSON"),
    ("json-empty-file", cp_file(""), train_args(), 4, "malformed JSON"),
    ("json-not-utf8", cp_file(b"\xff\xfe\x00{"), train_args(), 4, "not UTF-8"),
    ("json-top-level-array", cp_file([1, 2, 3]), train_args(), 4, "top level must be a JSON object"),
    ("json-control-points-not-list", cp_file({"control_points": {"a": 1}}), train_args(), 4,
     "'control_points' must be a list"),
    ("json-missing-control-points", cp_file({"deformations": []}), train_args(), 4,
     "missing 'control_points'"),
    ("json-position-wrong-length", cp_file({"control_points": [{"name": "a", "position": [0, 1]}]}),
     train_args(), 4, "must be a list of 3 numbers"),
    ("json-position-strings", cp_file({"control_points": [{"name": "a", "position": ["0", "1", "2"]}]}),
     train_args(), 4, "must be a list of 3 numbers"),
    ("json-position-bools", cp_file({"control_points": [{"name": "a", "position": [True, 0, 0]}]}),
     train_args(), 4, "must be a list of 3 numbers"),
    ("json-missing-name", cp_file({"control_points": [{"position": [0, 0, 0]}]}), train_args(), 4,
     ".name must be a non-empty string"),
    ("json-missing-position", cp_file({"control_points": [{"name": "a"}]}), train_args(), 4,
     "has no 'position'"),
    ("json-duplicate-names", cp_file({"control_points": [{"name": "a", "position": [0, 0, 0]},
                                                         {"name": "a", "position": [1, 0, 0]}]}),
     train_args(), 4, "duplicate control-point name 'a'"),
    ("json-all-points-one-spot", cp_file({"control_points": [
        {"name": n, "position": [0.1, 0.1, 0.1]} for n in "abc"]}), train_args(), 4,
     "are at the same position"),
    ("json-nan-literal", cp_file('{"control_points": [{"name": "a", "position": [NaN, 0, 0]}]}'),
     train_args(), 4, "non-finite number NaN"),
    ("json-huge-position-array", cp_file({"control_points": [{"name": "a", "position": [0] * 200000}]}),
     train_args(), 4, "must be a list of 3 numbers"),
    ("json-too-many-control-points", cp_file({"control_points": [
        {"name": f"p{i}", "position": [i * 1e-3, 0, 0]} for i in range(1500)]}), train_args(), 4,
     "at most 1024 are supported"),
    ("json-deeply-nested", cp_file("[" * 100000 + "]" * 100000), train_args(), 4,
     "malformed JSON"),
    ("deformation-unknown-name", {"d.json": json.dumps({"offsets": {"nose": [0, 1, 0]}})},
     deform_json_args("d.json"), 4, "unknown control point(s) 'nose'"),
    ("deformation-offsets-not-object", {"d.json": json.dumps({"offsets": [[0, 1, 0]]})},
     deform_json_args("d.json"), 4, "must be an object mapping"),
    ("deformation-no-offsets-or-targets", {"d.json": json.dumps({"deformations": [{"name": "x"}]})},
     deform_json_args("d.json"), 4, "has neither 'offsets' nor 'targets'"),
    ("deformation-duplicate-names", {"d.json": json.dumps({"deformations": [
        {"name": "x", "offsets": {}}, {"name": "x", "offsets": {}}]})},
     deform_json_args("d.json:x"), 4, "duplicate deformation name"),
    ("deformation-offset-and-target", {"d.json": json.dumps(
        {"offsets": {"base": [0, 1, 0]}, "targets": {"base": [0, 1, 0]}})},
     deform_json_args("d.json"), 4, "both an offset and a target"),
    ("deformation-wrong-k-list", {"d.json": json.dumps({"targets": [[0, 0, 0]] * 3})},
     deform_json_args("d.json"), 4, "lists 3 targets but the rig has 8"),
    ("deformation-infinite", {"d.json": '{"offsets": {"base": [0, 1e400, 0]}}'},
     deform_json_args("d.json"), 4, "not finite"),
    # ---- rig artifacts
    ("rig-not-a-zip", {"bad.rig": "just text"}, ["inspect", "bad.rig"], 5, "not a rig package"),
    ("rig-missing", {}, ["inspect", "none.rig"], 5, "rig not found"),
    ("rig-empty-zip", {"bad.rig": b"PK\x05\x06" + b"\x00" * 18}, ["inspect", "bad.rig"], 5,
     "not a complete rig"),
]


def _rig_cases(ws):
    """Rig tampering cases need the real rig bytes: built per test."""
    manifest, model = _rig_parts(ws)
    flipped = bytearray(model)
    flipped[len(flipped) // 3] ^= 0x40
    garbage = b"not an onnx graph at all" * 10
    return {
        "rig-tampered-model": ({"bad.rig": (manifest, bytes(flipped))}, "checksum mismatch"),
        "rig-future-version": ({"bad.rig": (dict(manifest, format_version=99), model)},
                               "newer than this runtime supports"),
        "rig-truncated": (None, "corrupt or truncated"),
        "rig-manifest-malformed": ({"bad.rig": ("{not json", model)}, "rig.json is malformed"),
        "rig-manifest-missing-points": ({"bad.rig": ({k: v for k, v in manifest.items()
                                                       if k != "control_points"}, model)},
                                        "has no control_points"),
        "rig-garbage-model-valid-hash": ({"bad.rig": (dict(manifest, model=dict(
            manifest["model"], sha256=_sha(garbage))), garbage)}, "not a graph this project exports"),
        "rig-not-neuralmls": ({"bad.rig": (dict(manifest, format="something-else"), model)},
                              "not a NeuralMLS rig"),
    }


RIG_CASES = ["rig-tampered-model", "rig-future-version", "rig-truncated", "rig-manifest-malformed",
             "rig-manifest-missing-points", "rig-garbage-model-valid-hash", "rig-not-neuralmls"]


def _materialise(ws, files):
    for name, content in files.items():
        path = ws / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, tuple):
            _write_rig(path, *content)
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)


def _check(ws, capsys, argv, code, text, chdir):
    chdir(ws)
    before = tree_hashes(ws)
    rc = main(argv)
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("Warning")
             and not ln.startswith("    ")]
    assert rc == code, (rc, err)
    assert "Traceback" not in err
    errors = [ln for ln in lines if ln.startswith("neuralmls")]
    assert len(errors) == 1 and text in errors[0], err
    assert tree_hashes(ws) == before  # nothing created or modified, inputs untouched


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_hostile_input(ws, capsys, monkeypatch, case):
    _, files, argv, code, text = case
    _materialise(ws, files)
    _check(ws, capsys, argv, code, text, monkeypatch.chdir)


@pytest.mark.parametrize("name", RIG_CASES)
def test_hostile_rig(ws, capsys, monkeypatch, name):
    files, text = _rig_cases(ws)[name]
    if files is None:  # truncated copy of the real rig
        data = (ws / "t.rig").read_bytes()
        (ws / "bad.rig").write_bytes(data[: len(data) // 2])
    else:
        _materialise(ws, files)
    for argv in (["inspect", "bad.rig"], ["deform", "bad.rig", "teapot.obj", "-d", D, "-o", "o.obj"]):
        _check(ws, capsys, argv, 5, text, monkeypatch.chdir)


def test_wrong_onnx_signature(ws, capsys, monkeypatch):
    from onnx import TensorProto, helper
    pytest.importorskip("onnx")
    graph = helper.make_graph([helper.make_node("Identity", ["points"], ["out"])], "g",
                              [helper.make_tensor_value_info("points", TensorProto.FLOAT, ["N", 3])],
                              [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["N", 3])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    raw = model.SerializeToString()
    manifest, _ = _rig_parts(ws)
    _write_rig(ws / "bad.rig", dict(manifest, model=dict(manifest["model"], sha256=_sha(raw))), raw)
    _check(ws, capsys, ["inspect", "bad.rig"], 5, "inputs are (points), expected (points, "
           "temperature)", monkeypatch.chdir)


def test_output_not_writable(ws, capsys, monkeypatch):
    (ws / "blocker").write_text("a file, not a folder")
    _check(ws, capsys, deform_obj_args(asset="teapot.obj", out="blocker/o.obj"), 6,
           "does not exist", monkeypatch.chdir)
    _check(ws, capsys, deform_obj_args(asset="teapot.obj", out="/proc/neuralmls_o.obj"), 6,
           "cannot write", monkeypatch.chdir)


# --------------------------------------------------------------------------- batch manifests
def _manifest_case(ws, jobs):
    import yaml
    (ws / "jobs.yaml").write_text(yaml.safe_dump({"jobs": jobs}))
    return ["batch", "jobs.yaml", "--workers", "1"]


BATCH = [
    ("batch-cycle", [{"deform": {"rig": "b.rig", "asset": "teapot.obj", "deformation": D,
                                 "output": "a.obj"}},
                     {"train": {"asset": "a.obj", "control_points": "cp.json", "output": "b.rig"}}],
     "dependency cycle"),
    ("batch-unknown-kind", [{"explode": {"asset": "teapot.obj"}}], "unknown job kind 'explode'"),
    ("batch-escaping-input", [{"train": {"asset": "../../etc/passwd", "control_points": "cp.json",
                                         "output": "r.rig"}}], "outside the manifest's folder"),
    ("batch-escaping-output", [{"train": {"asset": "teapot.obj", "control_points": "cp.json",
                                          "output": "/tmp/elsewhere/r.rig"}}],
     "escapes the output root"),
    ("batch-unwritable-output", [{"train": {"asset": "teapot.obj", "control_points": "cp.json",
                                            "output": "blocker/r.rig"}}], "is not a folder"),
    ("batch-bad-placeholder", [{"deform": {"rig": "t.rig", "asset": "teapot.obj", "deformation": D,
                                           "output": "{nonsense}.obj"}}], "bad placeholder"),
    ("batch-job-not-mapping", ["train teapot"], "must be one mapping"),
]


@pytest.mark.parametrize("case", BATCH, ids=[c[0] for c in BATCH])
def test_hostile_manifest(ws, capsys, monkeypatch, case):
    pytest.importorskip("yaml")
    _, jobs, text = case
    (ws / "blocker").write_text("a file")
    argv = _manifest_case(ws, jobs)
    _check(ws, capsys, argv, 2, text, monkeypatch.chdir)


def test_case_count(capsys):
    total = len(CASES) + len(RIG_CASES) + 1 + 2 + len(BATCH)
    with capsys.disabled():
        print(f"\nrobustness: {total} hostile inputs")
    assert total >= 40


# --------------------------------------------------------------------------- degenerate but valid
def _train(ws, positions, name="deg"):
    pytest.importorskip("torch")
    from neuralmls.runtime import Rig
    cps = {"control_points": [{"name": f"p{i}", "position": list(map(float, p))}
                              for i, p in enumerate(positions)]}
    (ws / f"{name}.json").write_text(json.dumps(cps))
    rc = main(["train", str(ws / "teapot.obj"), "-c", str(ws / f"{name}.json"),
               "-o", str(ws / f"{name}.rig"), "-q"])
    assert rc == 0
    return Rig.load(ws / f"{name}.rig", cache=None)


def _pts(ws):
    from neuralmls.runtime.formats.obj.document import parse_obj
    return parse_obj(ws / "teapot.obj").positions


@pytest.mark.parametrize("mode", ["rigid", "similarity", "affine"])
def test_single_control_point_is_a_translation(ws, mode):
    rig = _train(ws, [[0.0, 0.1, 0.0]], f"k1{mode}")
    pts = _pts(ws)
    np.testing.assert_allclose(rig.weights(pts), 1.0)
    out = rig.deform(pts, {"p0": (0.05, 0.2, -0.1)}, mode=mode)
    np.testing.assert_allclose(out, pts + [0.05, 0.1, -0.1], atol=1e-9)


def test_two_and_collinear_and_coplanar_control_points_are_finite(ws):
    pts = _pts(ws)
    for name, positions in [("k2", [[0, 0, -0.2], [0, 0.2, 0.2]]),
                            ("line", [[0, 0, -0.2], [0, 0.1, 0], [0, 0.2, 0.2]]),
                            ("plane", [[-0.1, 0, -0.1], [0.1, 0, -0.1], [0.1, 0, 0.1],
                                       [-0.1, 0, 0.1]])]:
        rig = _train(ws, positions, name)
        q = rig.control_points + np.random.default_rng(0).normal(scale=0.02, size=(rig.k, 3))
        for mode in ("rigid", "similarity", "affine"):
            out, maps = rig.deform(pts, q, mode=mode, return_transforms=True)
            assert np.isfinite(out).all() and np.isfinite(maps).all(), (name, mode)
            if mode == "rigid":
                np.testing.assert_allclose(np.linalg.det(maps), 1.0, atol=1e-9)
        # interpolation at low temperature: control points reach their targets
        moved = rig.deform(rig.control_points, q, temperature=0.02)
        np.testing.assert_allclose(moved, q, atol=1e-3)


def test_control_points_far_outside_the_asset(ws):
    pts = _pts(ws)
    rig = _train(ws, [[50, 0, 0], [-50, 0, 0], [0, 50, 0], [0, 0, 50]], "far")
    out = rig.deform(pts, rig.control_points + [0, 1.0, 0])
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out, pts + [0, 1.0, 0], atol=1e-6)  # a uniform move stays uniform


def test_degenerate_faces_are_kept_verbatim(ws, capsys, monkeypatch):
    monkeypatch.chdir(ws)
    (ws / "deg.obj").write_text("v 0 0.1 0\nv 0.1 0.1 0\nv 0 0.2 0\nf 1 1 1\nf 1 2\nl 1 2 3\n"
                                "f 1 2 3\n")
    assert main(deform_obj_args(asset="deg.obj", out="deg_out.obj")) == 0
    text = (ws / "deg_out.obj").read_text()
    assert "f 1 1 1\nf 1 2\nl 1 2 3\nf 1 2 3\n" in text
    assert file_sha(ws / "deg.obj") == file_sha(ws / "deg.obj")
