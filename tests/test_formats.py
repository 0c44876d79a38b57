"""One asset interface for every format: registry, option checks, one deform loop, and the
callers (CLI, batch manifests, preview, training) reaching every format the same way."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from neuralmls.cli import main
from neuralmls.runtime import Rig, deform_file, open_asset
from neuralmls.runtime.errors import UsageError
from neuralmls.runtime.formats import AssetOptions, format_for, formats, suffixes

from conftest import USD, write_json

TEAPOT_USD = USD / "teapot" / "Teapot.usd"


def _need(path):
    if not Path(path).exists():
        pytest.skip(f"shared USD data not found: {path}")
    return Path(path)


def test_every_registered_suffix_resolves_to_its_format():
    for fmt in formats():
        for suffix in fmt.suffixes:
            assert format_for(f"a/b{suffix.upper()}") is fmt
    with pytest.raises(UsageError, match="unsupported asset type '.fbx'") as err:
        format_for("x.fbx")
    for suffix in suffixes():
        assert suffix in str(err.value)


def test_one_piece_files_and_stages_answer_the_same_interface(teapot_paths):
    obj = open_asset(teapot_paths[0])
    assert obj.pieces == [""] and obj.points.shape[1] == 3 and len(obj.triangles())
    stage = open_asset(_need(TEAPOT_USD))
    assert len(stage.pieces) >= 1 and stage.points.shape == (sum(
        len(s.points) for s in stage.samples()), 3)
    tris = stage.triangles()
    assert tris.min() >= 0 and tris.max() < len(stage.points)
    # the stage is the OBJ's teapot in world space: the same surface the rig was trained on
    assert len(stage.points) == len(obj.points)


def test_scene_options_are_refused_by_formats_without_scenes(teapot_paths):
    with pytest.raises(UsageError, match=r"flatten cannot be used with obj files \(only usd\)$"):
        open_asset(teapot_paths[0], AssetOptions(flatten=True))
    with pytest.raises(UsageError,
                       match=r"prim, purpose cannot be used with obj files \(only usd, gltf\)$"):
        open_asset(teapot_paths[0], AssetOptions(prims=("/a",), purposes=("render",)))
    with pytest.raises(UsageError, match="unknown purpose"):
        open_asset(_need(TEAPOT_USD), AssetOptions(purposes=("nope",)))


def test_cli_refuses_scene_flags_and_frames_for_an_obj(teapot_rig, teapot_paths, tmp_path, capsys):
    asset, cp = teapot_paths
    out = tmp_path / "o.obj"
    assert main(["deform", str(teapot_rig), str(asset), "-d", f"{cp}:tall_lid", "-o", str(out),
                 "--flatten"]) == 2
    assert "flatten cannot be used with obj files (only usd)" in capsys.readouterr().err
    frames = write_json(tmp_path / "frames.json", {"deformations": [
        {"name": "a", "time": 1, "offsets": {}}, {"name": "b", "time": 2, "offsets": {}}]})
    assert main(["deform", str(teapot_rig), str(asset), "-d", str(frames), "-o", str(out),
                 "--animate"]) == 2
    assert "obj files hold one pose" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".*"))


def test_reports_share_one_shape_across_formats(teapot_rig, teapot_paths, tmp_path, capsys):
    asset, cp = teapot_paths
    stage = _need(TEAPOT_USD)
    docs = []
    for src, out in ((asset, tmp_path / "t.obj"), (stage, tmp_path / "t.usda")):
        assert main(["deform", str(teapot_rig), str(src), "-d", f"{cp}:tall_lid", "-o",
                     str(out), "--json"]) == 0
        docs.append(json.loads(capsys.readouterr().out))
    common = {"input", "output", "format", "points", "pieces", "frames", "mode", "temperature",
              "max_displacement", "control_point_error", "target_displacement", "seconds",
              "warnings", "notes", "deformed", "skipped", "deformation"}
    assert common <= set(docs[0]) and common <= set(docs[1])
    assert docs[0]["format"] == "obj" and docs[1]["format"] == "usd"
    assert docs[1]["flatten"] is False and docs[1]["skinned"] == []
    # the same teapot, the same rig: the same motion and control-point error
    assert docs[0]["points"] == docs[1]["points"]
    assert docs[0]["max_displacement"] == pytest.approx(docs[1]["max_displacement"], rel=1e-6)
    assert docs[0]["control_point_error"] == pytest.approx(docs[1]["control_point_error"],
                                                           rel=1e-6)


def test_deform_file_api_takes_frames_for_stages(teapot_rig, teapot_paths, tmp_path):
    from pxr import Usd, UsdGeom
    rig = Rig.load(teapot_rig)
    stage = _need(TEAPOT_USD)
    q = rig.control_points + np.array([0.0, 0.3, 0.0])
    report = deform_file(rig, stage, None, tmp_path / "a.usda",
                         frames=[(1.0, rig.control_points), (10.0, q)])
    assert report.frames == 2 and report.format == "usd"
    out = Usd.Stage.Open(str(tmp_path / "a.usda"))
    prim = out.GetPrimAtPath(report.deformed[0])
    attr = UsdGeom.PointBased(prim).GetPointsAttr()
    assert attr.GetTimeSamples() == [1.0, 10.0]
    a, b = (np.array(attr.Get(t)) for t in (1.0, 10.0))
    assert np.abs(b - a).max() > 0.05


def test_preview_renders_a_stage(teapot_rig, teapot_paths, tmp_path):
    pytest.importorskip("pyvista")
    from neuralmls.preview import preview_available
    if not preview_available():
        pytest.skip("no off-screen rendering here")
    stage = _need(TEAPOT_USD)
    out = tmp_path / "stage.png"
    assert main(["preview", str(teapot_rig), str(stage), "-d",
                 f"{teapot_paths[1]}:tall_lid", "-o", str(out), "-q"]) == 0
    from PIL import Image
    img = np.asarray(Image.open(out).convert("RGB"), dtype=float)
    assert img.shape[0] > 100 and img.std() > 5  # a picture, not a blank frame


def test_manifest_refuses_scene_fields_for_an_obj_before_running(teapot_paths, tmp_path):
    pytest.importorskip("yaml")
    from neuralmls.manifest import ManifestError, load_jobs
    asset, cp = teapot_paths
    (tmp_path / "r.rig").write_bytes(b"x")
    cases = [({"prim": ["/a"]}, "prim cannot be used with obj files (only usd, gltf)"),
             ({"flatten": True}, "flatten cannot be used with obj files (only usd)"),
             ({"animate": True}, "obj files hold one pose"),
             ({"output": "o.usda"}, "output must be the same format as the input (obj")]
    for extra, text in cases:
        job = dict({"rig": "r.rig", "asset": str(asset), "deformation": f"{cp}:tall_lid",
                    "output": "o.obj"}, **extra)
        manifest = write_json(tmp_path / "m.json", {"jobs": [{"deform": job}]})
        with pytest.raises(ManifestError, match="jobs\\[0\\].*" + re.escape(text)):
            load_jobs(manifest, allow_outside=True)


def test_formats_declare_their_options_and_one_check_refuses_the_rest():
    from neuralmls.runtime.formats import check_options, declared_options, formats_taking
    assert [o.key for o in declared_options()] == ["prim", "purpose", "instancing", "flatten"]
    assert [o.key for o in declared_options("train")] == ["prim", "purpose"]
    assert formats_taking("prim") == ["usd", "gltf"] and formats_taking("flatten") == ["usd"]
    by_key = {o.key: o for o in declared_options()}
    assert by_key["prim"].field == "prims" and by_key["prim"].kind == "multi"
    assert by_key["instancing"].choices == ("transform", "deinstance")
    usd, gltf, obj = format_for("a.usda"), format_for("a.glb"), format_for("a.obj")
    check_options(usd, AssetOptions(prims=("/a",), flatten=True, instancing="deinstance"))
    check_options(gltf, AssetOptions(prims=("/a",)))
    with pytest.raises(UsageError, match=r"^flatten cannot be used with gltf files \(only usd\)$"):
        check_options(gltf, AssetOptions(flatten=True))
    with pytest.raises(UsageError, match=r"^instancing must be one of transform, deinstance$"):
        check_options(usd, AssetOptions(instancing="nope"))
    with pytest.raises(UsageError, match=r"^x\.obj: obj files hold one pose: animate needs"):
        check_options(obj, None, path="x.obj", animate=True)
    check_options(usd, None, animate=True)


def test_needs_is_one_explicit_value():
    from neuralmls.runtime.formats import ALL_MAPS, MAPS_AT_POINTS, NOTHING, Needs
    assert [n.what for n in (NOTHING, MAPS_AT_POINTS, ALL_MAPS)] == ["nothing", "points", "all"]
    assert Needs.jacobian(np.zeros((2, 3))).what == "jacobian"
    with pytest.raises(ValueError):
        Needs("some")
    with pytest.raises(ValueError):
        Needs("all", np.zeros((2, 3)))  # normals go with the Jacobian only
    with pytest.raises(ValueError):
        Needs("jacobian")


def test_an_opened_asset_knows_its_format(teapot_paths):
    asset = open_asset(teapot_paths[0])
    assert asset.format is format_for(teapot_paths[0])


def test_deform_obj_and_deform_usd_are_deprecated_aliases_of_deform(teapot_rig, teapot_paths,
                                                                   tmp_path):
    from neuralmls.runtime.deform import deform, deform_obj, deform_usd
    rig = Rig.load(teapot_rig)
    asset, _ = teapot_paths
    deform(rig, asset, rig.control_points, tmp_path / "a.obj")
    with pytest.warns(DeprecationWarning, match="deform_obj is deprecated"):
        deform_obj(rig, asset, rig.control_points, tmp_path / "b.obj")
    assert (tmp_path / "a.obj").read_bytes() == (tmp_path / "b.obj").read_bytes()
    stage = _need(TEAPOT_USD)
    deform(rig, stage, rig.control_points, tmp_path / "a.usda",
           options=AssetOptions(flatten=True))
    with pytest.warns(DeprecationWarning, match="deform_usd is deprecated"):
        deform_usd(rig, stage, targets=rig.control_points, output=tmp_path / "b.usda",
                   flatten=True)
    assert (tmp_path / "a.usda").read_bytes() == (tmp_path / "b.usda").read_bytes()
