"""USD stages: world-space deformation written as a non-destructive override layer."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, Vt  # noqa: E402

from neuralmls.cli import main  # noqa: E402
from neuralmls.runtime import Rig  # noqa: E402
from neuralmls.runtime import deform_usd  # noqa: E402
from neuralmls.runtime.control_points import load_frames  # noqa: E402
from neuralmls.runtime.formats.usd import load_stage_points  # noqa: E402
from neuralmls.runtime.transforms import to_world  # noqa: E402

from conftest import USD, tree_hashes, write_json  # noqa: E402

HERE = Path(__file__).parent
SEDAN = USD / "mini_car_kit" / "assets" / "vehicles" / "sedan" / "asset" / "sedanFullAsset.usda"
BOX_LO, BOX_HI = np.array([-1.0, -3.0, -1.0]), np.array([33.0, 7.0, 26.0])


def need(path):
    if not Path(path).exists():
        pytest.skip(f"shared USD data not found: {path}")
    return Path(path)


def world_points(stage_path_or_stage, prim_path, time=None):
    stage = (stage_path_or_stage if isinstance(stage_path_or_stage, Usd.Stage)
             else Usd.Stage.Open(str(stage_path_or_stage)))
    prim = stage.GetPrimAtPath(prim_path)
    t = Usd.TimeCode.EarliestTime() if time is None else Usd.TimeCode(time)
    m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t)).reshape(4, 4)
    local = np.array(UsdGeom.PointBased(prim).GetPointsAttr().Get(t), dtype=np.float64)
    return to_world(local, m)


def _train(asset, cps, out):
    pytest.importorskip("torch")
    from neuralmls.service import train_rig
    train_rig(asset, cps, out)
    return out


@pytest.fixture(scope="session")
def sedan_rig(tmp_path_factory):
    need(SEDAN)
    return _train(SEDAN, HERE / "data" / "sedan_control_points.json",
                  tmp_path_factory.mktemp("usd") / "sedan.rig")


@pytest.fixture(scope="session")
def box_cp(tmp_path_factory):
    """Control points on the corners and centre of a box covering the schema test stages."""
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    pts = np.vstack([BOX_LO + corners * (BOX_HI - BOX_LO), (BOX_LO + BOX_HI) / 2])
    data = {"control_points": [{"name": f"c{i}", "position": p.tolist()} for i, p in enumerate(pts)],
            "deformations": [{"name": "twist", "offsets": {"c0": [1.0, 0.5, 0.0], "c8": [0.0, 1.5, 0.5],
                                                          "c7": [-2.0, 0.0, 1.0]}}]}
    return write_json(tmp_path_factory.mktemp("usd") / "box.json", data)


@pytest.fixture(scope="session")
def box_rig(tmp_path_factory, teapot_paths, box_cp):
    return _train(teapot_paths[0], box_cp, tmp_path_factory.mktemp("usd") / "box.rig")


def _targets(rig, cp, name):
    from neuralmls.runtime.control_points import load_deformation
    return load_deformation(f"{cp}:{name}", rig.names, rig.control_points)[1]


def test_sedan_override_layer_wheels_deform_in_place(sedan_rig, tmp_path):
    kit = need(USD / "mini_car_kit")
    before = tree_hashes(kit)
    rig = Rig.load(sedan_rig)
    cp = HERE / "data" / "sedan_control_points.json"
    q = _targets(rig, cp, "wheel")
    out = tmp_path / "sedan_wheel.usda"
    report = deform_usd(rig, SEDAN, targets=q, output=out)
    assert tree_hashes(kit) == before  # input files byte-identical, shared wheel layer untouched

    layer = Sdf.Layer.FindOrOpen(str(out))
    assert len(layer.subLayerPaths) == 1 and not Path(layer.subLayerPaths[0]).is_absolute()
    assert layer.pseudoRoot.GetInfo("upAxis") == "Y" and layer.pseudoRoot.GetInfo("metersPerUnit") == 1
    for prim_spec in layer.rootPrims:
        assert prim_spec.specifier == Sdf.SpecifierOver
    stage = Usd.Stage.Open(str(out))
    assert not stage.GetCompositionErrors()

    src = Usd.Stage.Open(str(SEDAN))
    wheels = [p for p in report.deformed if "wheel" in p]
    assert len(wheels) == 4
    moved = []
    for path in report.deformed:
        rest = world_points(src, path)
        got = world_points(stage, path)
        np.testing.assert_allclose(got, rig.deform(rest, q), atol=1e-3 * np.ptp(rest).max() + 1e-4)
        # topology untouched
        a, b = UsdGeom.Mesh(src.GetPrimAtPath(path)), UsdGeom.Mesh(stage.GetPrimAtPath(path))
        assert list(a.GetFaceVertexIndicesAttr().Get()) == list(b.GetFaceVertexIndicesAttr().Get())
        assert list(a.GetFaceVertexCountsAttr().Get()) == list(b.GetFaceVertexCountsAttr().Get())
        # extent contains the points
        ext = np.array(b.GetExtentAttr().Get())
        local = np.array(b.GetPointsAttr().Get())
        assert np.all(local >= ext[0] - 1e-5) and np.all(local <= ext[1] + 1e-5)
        if path in wheels:
            moved.append(np.linalg.norm(got - rest, axis=1).mean())
    # only the dragged wheel (front left, +x) moves much; each wheel deforms differently
    assert max(moved) > 5 * sorted(moved)[-2]
    assert len({round(m, 6) for m in moved}) == 4


def test_sedan_normals_stay_unit_and_fit_the_deformed_faces(sedan_rig, tmp_path):
    rig = Rig.load(sedan_rig)
    q = _targets(rig, HERE / "data" / "sedan_control_points.json", "lift_roof")
    out = tmp_path / "lift.usda"
    deform_usd(rig, SEDAN, targets=q, output=out)
    src, dst = Usd.Stage.Open(str(SEDAN)), Usd.Stage.Open(str(out))
    prim_path = "/sedanAsset/Sedan/geo"
    pv_src = UsdGeom.PrimvarsAPI(src.GetPrimAtPath(prim_path)).GetPrimvar("normals")
    pv_dst = UsdGeom.PrimvarsAPI(dst.GetPrimAtPath(prim_path)).GetPrimvar("normals")
    n0 = np.array(pv_src.ComputeFlattened(), dtype=float)
    n1 = np.array(pv_dst.ComputeFlattened(), dtype=float)
    assert n0.shape == n1.shape
    np.testing.assert_allclose(np.linalg.norm(n1, axis=1), 1.0, atol=1e-5)
    assert not np.allclose(n0, n1)
    # faceVarying corners of one point that share an authored normal still share one
    # (smooth stays smooth); corners with different ones stay apart (hard edges stay hard)
    idx = np.array(UsdGeom.Mesh(src.GetPrimAtPath(prim_path)).GetFaceVertexIndicesAttr().Get())
    _, group = np.unique(np.column_stack([idx, n0]), axis=0, return_inverse=True)
    group = group.reshape(-1)
    first = np.zeros(group.max() + 1, dtype=np.int64)
    first[group[::-1]] = np.arange(len(group))[::-1]
    np.testing.assert_allclose(n1, n1[first[group]], atol=1e-6)
    same_point = idx[:, None] == idx[None, :]
    apart = same_point & (np.einsum("ij,kj->ik", n0, n0) < np.cos(np.radians(30)))
    assert apart.any()
    assert (np.einsum("ij,kj->ik", n1, n1)[apart] < np.cos(np.radians(15))).all()
    # at rest nothing changes
    deform_usd(rig, SEDAN, targets=rig.control_points, output=tmp_path / "rest.usda")
    rest = Usd.Stage.Open(str(tmp_path / "rest.usda"))
    n_rest = UsdGeom.PrimvarsAPI(rest.GetPrimAtPath(prim_path)).GetPrimvar("normals")
    np.testing.assert_allclose(np.array(n_rest.ComputeFlattened(), dtype=float), n0, atol=1e-5)


def test_flatten_writes_a_self_contained_layer(sedan_rig, tmp_path):
    rig = Rig.load(sedan_rig)
    q = _targets(rig, HERE / "data" / "sedan_control_points.json", "lift_roof")
    over, flat = tmp_path / "over.usda", tmp_path / "flat.usda"
    deform_usd(rig, SEDAN, targets=q, output=over)
    report = deform_usd(rig, SEDAN, targets=q, output=flat, flatten=True)
    layer = Sdf.Layer.FindOrOpen(str(flat))
    assert not layer.subLayerPaths and "references" not in flat.read_text()
    for path in report.deformed:
        np.testing.assert_allclose(world_points(flat, path), world_points(over, path), atol=1e-4)


def test_teapot_payload_variants_match_the_obj_path(teapot_rig, teapot_paths, tmp_path):
    teapot = need(USD / "teapot" / "Teapot.usd")
    before = tree_hashes(teapot.parent)
    rig = Rig.load(teapot_rig)
    q = _targets(rig, teapot_paths[1], "tall_lid")
    out = tmp_path / "teapot_tall.usd"
    report = deform_usd(rig, teapot, targets=q, output=out)
    assert tree_hashes(teapot.parent) == before
    assert report.pieces == 1 and report.points == 1286
    (path,) = report.deformed
    rest = world_points(teapot, path)
    np.testing.assert_allclose(world_points(out, path), rig.deform(rest, q), atol=1e-5)
    # the OBJ export of the same teapot deforms to the same positions
    from neuralmls.runtime.formats.obj.document import parse_obj
    obj = parse_obj(teapot_paths[0]).positions
    np.testing.assert_allclose(obj, rest, atol=1e-5)  # same points, same order
    np.testing.assert_allclose(world_points(out, path), rig.deform(obj, q), atol=1e-4)
    # the OBJ was written with 6 decimals, so the exact fingerprint differs: a warning only
    assert all("same point count" in w for w in report.warnings)


def test_drawmodes_many_meshes_with_references(box_rig, box_cp, tmp_path):
    stage_path = need(USD / "teapot" / "DrawModes.usd")
    rig = Rig.load(box_rig)
    q = _targets(rig, box_cp, "twist")
    out = tmp_path / "dm.usdc"
    report = deform_usd(rig, stage_path, targets=q, output=out)
    assert report.pieces == 35 and report.points == 68940
    src = Usd.Stage.Open(str(stage_path))
    dst = Usd.Stage.Open(str(out))
    assert not dst.GetCompositionErrors()
    for path in report.deformed[:: 7]:
        rest = world_points(src, path)
        np.testing.assert_allclose(world_points(dst, path), rig.deform(rest, q), atol=1e-4)


def test_vehicle_variants(box_rig, sedan_rig, tmp_path):
    stage_path = need(USD / "mini_car_kit" / "assets" / "vehicles" / "vehicleVariants.usda")
    rig = Rig.load(sedan_rig)
    q = _targets(rig, HERE / "data" / "sedan_control_points.json", "lift_roof")
    out = tmp_path / "variants.usda"
    report = deform_usd(rig, stage_path, targets=q, output=out)
    assert report.pieces == 6
    dst = Usd.Stage.Open(str(out))
    src = Usd.Stage.Open(str(stage_path))
    for path in report.deformed:
        np.testing.assert_allclose(world_points(dst, path), rig.deform(world_points(src, path), q),
                                   atol=1e-3)


SCHEMA = sorted((USD / "schema_tests").rglob("*.usda")) if (USD / "schema_tests").exists() else []


@pytest.mark.parametrize("stage_path", SCHEMA, ids=[p.stem for p in SCHEMA])
def test_schema_edge_cases(box_rig, box_cp, tmp_path, stage_path):
    rig = Rig.load(box_rig)
    q = _targets(rig, box_cp, "twist")
    before = tree_hashes(stage_path.parent)
    out = tmp_path / "out.usda"
    report = deform_usd(rig, stage_path, targets=q, output=out)
    assert tree_hashes(stage_path.parent) == before
    dst = Usd.Stage.Open(str(out))
    src = Usd.Stage.Open(str(stage_path))
    for path in report.deformed:
        prim = dst.GetPrimAtPath(path)
        rest = world_points(src, path)
        np.testing.assert_allclose(world_points(dst, path), rig.deform(rest, q), atol=1e-4)
        ext = np.array(UsdGeom.Boundable(prim).GetExtentAttr().Get())
        local = np.array(UsdGeom.PointBased(prim).GetPointsAttr().Get())
        assert np.all(local >= ext[0] - 1e-5) and np.all(local <= ext[1] + 1e-5)
        for attr_name in ("normals", "primvars:normals"):
            attr = prim.GetAttribute(attr_name)
            value = attr.Get() if attr and attr.HasAuthoredValue() else None
            n = np.array(value, dtype=float) if value is not None else np.zeros((0,))
            if n.ndim == 2 and n.shape[1] == 3 and len(n):
                length = np.linalg.norm(n, axis=1)
                rest = np.array(src.GetPrimAtPath(path).GetAttribute(attr_name).Get(), float)
                unit = np.abs(np.linalg.norm(rest, axis=1) - 1) < 1e-4
                assert np.all(np.abs(length[unit] - 1) < 1e-4)  # unit normals stay unit
    if not report.deformed:
        assert report.skipped or report.warnings  # empty meshes / implicit prims: a note


def test_empty_mesh_is_a_note_not_an_error(box_rig, box_cp, tmp_path, capsys):
    stage_path = need(USD / "schema_tests" / "usdGeom" / "meshes" / "empty_mesh" / "empty.usda")
    rc = main(["deform", str(box_rig), str(stage_path), "-d", f"{box_cp}:twist",
               "-o", str(tmp_path / "e.usda")])
    out, err = capsys.readouterr()
    assert rc == 0 and (tmp_path / "e.usda").exists()
    assert "no points (empty)" in out + err


def _make_stage(path, build):
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    build(stage)
    stage.GetRootLayer().Save()
    return path


def _cube_points(center, size=0.4):
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return c * size / 2 + center


def test_time_sampled_points_and_animation(box_rig, box_cp, tmp_path):
    rig = Rig.load(box_rig)

    def build(stage):
        mesh = UsdGeom.Mesh.Define(stage, "/World/cube")
        mesh.CreateFaceVertexCountsAttr([4] * 6)
        mesh.CreateFaceVertexIndicesAttr([0, 1, 3, 2, 4, 6, 7, 5, 0, 4, 5, 1, 2, 3, 7, 6, 0, 2, 6, 4,
                                          1, 5, 7, 3])
        for t, c in ((1, (2, 1, 3)), (5, (4, 2, 6))):
            mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(_cube_points(c).astype(np.float32)), t)
        stage.SetStartTimeCode(1)
        stage.SetEndTimeCode(5)

    src = _make_stage(tmp_path / "anim_in.usda", build)
    q = _targets(rig, box_cp, "twist")
    out = tmp_path / "anim_out.usda"
    deform_usd(rig, src, targets=q, output=out)
    dst = Usd.Stage.Open(str(out))
    attr = dst.GetPrimAtPath("/World/cube").GetAttribute("points")
    assert attr.GetTimeSamples() == [1.0, 5.0]
    for t, c in ((1, (2, 1, 3)), (5, (4, 2, 6))):
        np.testing.assert_allclose(world_points(dst, "/World/cube", t),
                                   rig.deform(_cube_points(c), q), atol=1e-5)

    # --animate: frames keyed by time code become time samples
    names = rig.names
    frames = write_json(tmp_path / "frames.json", {"deformations": [
        {"name": "a", "time": 10, "offsets": {names[8]: [0, 0, 0]}},
        {"name": "b", "time": 20, "offsets": {names[8]: [0, 3, 0]}}]})
    static = _make_stage(tmp_path / "static.usda", lambda st: UsdGeom.Points.Define(
        st, "/P").CreatePointsAttr(Vt.Vec3fArray.FromNumpy(_cube_points((16, 2, 12), 4).astype(np.float32))))
    fr = load_frames(str(frames), rig.names, rig.control_points)
    out2 = tmp_path / "frames_out.usda"
    report = deform_usd(rig, static, frames=fr, output=out2)
    assert report.frames == 2
    layer = Sdf.Layer.FindOrOpen(str(out2))
    assert layer.startTimeCode == 10 and layer.endTimeCode == 20
    dst = Usd.Stage.Open(str(out2))
    assert dst.GetPrimAtPath("/P").GetAttribute("points").GetTimeSamples() == [10.0, 20.0]
    p10, p20 = world_points(dst, "/P", 10), world_points(dst, "/P", 20)
    np.testing.assert_allclose(p10, _cube_points((16, 2, 12), 4), atol=1e-4)  # zero offsets
    assert np.linalg.norm(p20 - p10, axis=1).max() > 0.5


def test_point_instancer_positions_and_orientations(box_rig, box_cp, tmp_path):
    rig = Rig.load(box_rig)
    pos = np.array([[2.0, 0, 2], [16, 2, 12], [30, 5, 24]])

    def build(stage):
        inst = UsdGeom.PointInstancer.Define(stage, "/World/inst")
        proto = UsdGeom.Mesh.Define(stage, "/World/inst/protos/cube")
        proto.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(_cube_points((0, 0, 0)).astype(np.float32)))
        proto.CreateFaceVertexCountsAttr([4] * 6)
        proto.CreateFaceVertexIndicesAttr([0, 1, 3, 2] * 6)
        inst.CreatePrototypesRel().SetTargets([proto.GetPath()])
        inst.CreateProtoIndicesAttr([0, 0, 0])
        inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(pos.astype(np.float32)))
        inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(1, 0, 0, 0)] * 3))

    src = _make_stage(tmp_path / "inst.usda", build)
    q = _targets(rig, box_cp, "twist")
    out = tmp_path / "inst_out.usda"
    report = deform_usd(rig, src, targets=q, output=out)
    assert report.deformed == ["/World/inst"]
    dst = Usd.Stage.Open(str(out))
    inst = UsdGeom.PointInstancer(dst.GetPrimAtPath("/World/inst"))
    moved, rot = rig.deform(pos, q, return_transforms=True)
    np.testing.assert_allclose(np.array(inst.GetPositionsAttr().Get()), moved, atol=1e-4)
    quats = inst.GetOrientationsAttr().Get()
    for quat, r in zip(quats, rot, strict=True):
        gq = Gf.Quatd(float(quat.GetReal()), Gf.Vec3d(*quat.GetImaginary()))
        m = np.array(Gf.Matrix4d().SetRotate(gq).ExtractRotationMatrix())
        np.testing.assert_allclose(m.T, r, atol=5e-3)  # Gf matrices are row-vector; quath precision
    # prototypes untouched: no opinion authored on them
    assert not Sdf.Layer.FindOrOpen(str(out)).GetPrimAtPath("/World/inst/protos/cube")


def test_native_instances_transform_or_deinstance(box_rig, box_cp, tmp_path):
    rig = Rig.load(box_rig)

    def build(stage):
        proto = UsdGeom.Mesh.Define(stage, "/Proto/geo")
        proto.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(_cube_points((0, 0, 0)).astype(np.float32)))
        proto.CreateFaceVertexCountsAttr([4] * 6)
        proto.CreateFaceVertexIndicesAttr([0, 1, 3, 2] * 6)
        stage.GetPrimAtPath("/Proto").SetSpecifier(Sdf.SpecifierClass)
        for i, c in enumerate(((3, 1, 3), (20, 4, 20))):
            x = UsdGeom.Xform.Define(stage, f"/World/i{i}")
            x.AddTranslateOp().Set(Gf.Vec3d(*c))
            x.GetPrim().GetReferences().AddInternalReference("/Proto")
            x.GetPrim().SetInstanceable(True)

    src = _make_stage(tmp_path / "native.usda", build)
    q = _targets(rig, box_cp, "twist")
    out = tmp_path / "native_out.usda"
    report = deform_usd(rig, src, targets=q, output=out)
    assert sorted(report.deformed) == ["/World/i0", "/World/i1"]
    dst = Usd.Stage.Open(str(out))
    for i, c in enumerate(((3, 1, 3), (20, 4, 20))):
        prim = dst.GetPrimAtPath(f"/World/i{i}")
        assert prim.IsInstance()
        m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(0)).reshape(4, 4)
        moved = rig.deform(np.array([c], float), q)
        np.testing.assert_allclose(m[3, :3], moved[0], atol=1e-4)

    out2 = tmp_path / "native_deinst.usda"
    report = deform_usd(rig, src, targets=q, output=out2, instancing="deinstance")
    assert sorted(report.deformed) == ["/World/i0/geo", "/World/i1/geo"]
    dst = Usd.Stage.Open(str(out2))
    for i, c in enumerate(((3, 1, 3), (20, 4, 20))):
        assert not dst.GetPrimAtPath(f"/World/i{i}").IsInstance()
        np.testing.assert_allclose(world_points(dst, f"/World/i{i}/geo"),
                                   rig.deform(_cube_points(c), q), atol=1e-4)


def test_cli_train_and_deform_usd(tmp_path, capsys):
    need(SEDAN)
    pytest.importorskip("torch")
    cp = HERE / "data" / "sedan_control_points.json"
    assert main(["train", str(SEDAN), "-c", str(cp), "-o", str(tmp_path / "s.rig"), "-q"]) == 0
    manifest = json.loads(__import__("zipfile").ZipFile(tmp_path / "s.rig").read("rig.json"))
    assert manifest["space"] == "world" and manifest["asset"]["vertex_count"] == 698
    rc = main(["deform", str(tmp_path / "s.rig"), str(SEDAN), "-d", f"{cp}:lift_roof",
               "-o", str(tmp_path / "lifted.usda"), "--prim", "/sedanAsset/Sedan*", "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    rep = json.loads(out)
    assert rep["deformed"] == ["/sedanAsset/Sedan/geo"]


def _expect(capsys, argv, code, text):
    rc = main([str(a) for a in argv])
    _, err = capsys.readouterr()
    assert rc == code, err
    assert text in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err


def test_usd_errors(box_rig, box_cp, tmp_path, capsys):
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\ndef Mesh \"m\" {\n  point3f[] points = [(0, 0, \n")
    _expect(capsys, ["deform", box_rig, bad, "-d", f"{box_cp}:twist", "-o", tmp_path / "o.usda"],
            3, "cannot open USD stage")
    assert not (tmp_path / "o.usda").exists()

    nan = _make_stage(tmp_path / "nan.usda", lambda st: UsdGeom.Points.Define(st, "/P")
                      .CreatePointsAttr([Gf.Vec3f(0, 0, 0), Gf.Vec3f(float("nan"), 0, 0)]))
    _expect(capsys, ["deform", box_rig, nan, "-d", f"{box_cp}:twist", "-o", tmp_path / "o.usda"],
            3, "NaN or infinite")
    wrong_k = write_json(tmp_path / "k.json", {"control_points": [{"name": "a", "position": [0, 0, 0]}],
                                              "deformations": [{"name": "x", "offsets": {"a": [0, 1, 0]}}]})
    _expect(capsys, ["deform", box_rig, nan, "-d", f"{wrong_k}:x", "-o", tmp_path / "o.usda"],
            4, "defines 1 control points but the rig has 9")
    _expect(capsys, ["deform", box_rig, nan, "-d", f"{box_cp}:twist", "-o", tmp_path / "o.obj"],
            2, "output must be the same format as the input (usd")
    assert not list(tmp_path.glob("o.*"))


def test_missing_sublayer_warns_and_deforms_what_composed(box_rig, box_cp, tmp_path, capsys):
    cube = Vt.Vec3fArray.FromNumpy(_cube_points((5, 1, 5), 2).astype(np.float32))
    src = _make_stage(tmp_path / "partial.usda",
                      lambda st: UsdGeom.Points.Define(st, "/P").CreatePointsAttr(cube))
    layer = Sdf.Layer.FindOrOpen(str(src))
    layer.subLayerPaths.append("./does_not_exist.usda")
    layer.Save()
    rc = main(["deform", str(box_rig), str(src), "-d", f"{box_cp}:twist", "-o", str(tmp_path / "o.usda")])
    out, err = capsys.readouterr()
    assert rc == 0
    assert "warning: composition" in err and "does_not_exist" in err
    assert (tmp_path / "o.usda").exists()


def test_copy_of_input_is_byte_identical_after_run(sedan_rig, tmp_path):
    """Deforming a copy in a scratch folder leaves every file there unchanged too."""
    kit = need(USD / "mini_car_kit")
    work = tmp_path / "kit"
    shutil.copytree(kit, work)
    before = tree_hashes(work)
    rig = Rig.load(sedan_rig)
    q = _targets(rig, HERE / "data" / "sedan_control_points.json", "lift_roof")
    deform_usd(rig, work / SEDAN.relative_to(kit), targets=q, output=tmp_path / "x.usda")
    assert tree_hashes(work) == before


def test_purpose_filter_and_invisible_prims(box_rig, box_cp, tmp_path):
    def build(stage):
        for name, center, purpose in (("render_geo", (3, 1, 3), "render"),
                                      ("guide_geo", (10, 1, 10), "guide"),
                                      ("hidden", (20, 1, 20), None)):
            pts = UsdGeom.Points.Define(stage, f"/World/{name}")
            pts.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(_cube_points(center).astype(np.float32)))
            if purpose:
                pts.CreatePurposeAttr(purpose)
        UsdGeom.Imageable(stage.GetPrimAtPath("/World/hidden")).MakeInvisible()

    src = _make_stage(tmp_path / "purposes.usda", build)
    geo = load_stage_points(src, purposes=["render"])
    assert [p.path for p in geo.prims] == ["/World/render_geo"]
    rig = Rig.load(box_rig)
    report = deform_usd(rig, src, targets=_targets(rig, box_cp, "twist"), output=tmp_path / "p.usda")
    assert sorted(report.deformed) == ["/World/guide_geo", "/World/render_geo"]
    assert ["/World/hidden", "invisible"] in report.skipped
    report = deform_usd(rig, src, targets=_targets(rig, box_cp, "twist"), output=tmp_path / "p2.usda",
                        prims=["/World/guide*"])
    assert report.deformed == ["/World/guide_geo"]
    # the prim left out has no opinion in the override layer
    assert not Sdf.Layer.FindOrOpen(str(tmp_path / "p2.usda")).GetPrimAtPath("/World/render_geo")


def test_animated_transform_with_static_points(box_rig, box_cp, tmp_path):
    """World-space deformation changes when the prim moves: a sample per transform sample."""
    rig = Rig.load(box_rig)

    def build(stage):
        xf = UsdGeom.Xform.Define(stage, "/World/mover")
        op = xf.AddTranslateOp()
        op.Set(Gf.Vec3d(2, 1, 3), 1)
        op.Set(Gf.Vec3d(25, 4, 20), 10)
        UsdGeom.Points.Define(stage, "/World/mover/pts").CreatePointsAttr(
            Vt.Vec3fArray.FromNumpy(_cube_points((0, 0, 0), 1).astype(np.float32)))

    src = _make_stage(tmp_path / "moving.usda", build)
    q = _targets(rig, box_cp, "twist")
    out = tmp_path / "moving_out.usda"
    deform_usd(rig, src, targets=q, output=out)
    dst = Usd.Stage.Open(str(out))
    assert dst.GetPrimAtPath("/World/mover/pts").GetAttribute("points").GetTimeSamples() == [1.0, 10.0]
    for t, c in ((1, (2, 1, 3)), (10, (25, 4, 20))):
        np.testing.assert_allclose(world_points(dst, "/World/mover/pts", t),
                                   rig.deform(_cube_points(c, 1), q), atol=1e-4)


_PREFETCH_DRIVER = """
import sys, threading
import neuralmls.runtime.formats.usd.format as usd
seen, start = [], threading.Thread.start
def recording_start(self):
    seen.append((self.name, all(m in sys.modules for m in
                                ("pxr.Usd", "pxr.UsdGeom", "pxr.Sdf", "pxr.UsdSkel"))))
    start(self)
threading.Thread.start = recording_start
usd.PREFETCH_MIN_BYTES = 0
from neuralmls.cli import main
code = main(sys.argv[1:])
print("SEEN", seen)
sys.exit(code)
"""


def test_large_stage_prefetches_kernels_after_pxr_is_loaded(teapot_rig, teapot_paths, tmp_path):
    """A stage of PREFETCH_MIN_BYTES or more starts loading the MLS and normals kernels
    while the rig loads, and only once pxr's modules are loaded (numba's and pxr's
    extension modules loaded in two threads at once deadlock)."""
    import ast
    import subprocess
    import sys
    teapot = need(USD / "teapot" / "Teapot.usd")
    out = tmp_path / "teapot_prefetched.usda"
    proc = subprocess.run([sys.executable, "-c", _PREFETCH_DRIVER, "deform", str(teapot_rig),
                           str(teapot), "-d", f"{teapot_paths[1]}:tall_lid", "-o", str(out),
                           "-q"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    seen = ast.literal_eval(proc.stdout.strip().splitlines()[-1][len("SEEN "):])
    assert ("neuralmls-mls-kernel", True) in seen and ("neuralmls-kernels", True) in seen
    assert all(ready for _, ready in seen), seen
    assert out.is_file()
