"""UsdSkel characters: skinned meshes deform where they are displayed (the rest pose)."""

import json

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt  # noqa: E402

from neuralmls.cli import main  # noqa: E402
from neuralmls.runtime import Rig  # noqa: E402
from neuralmls.runtime import deform_usd  # noqa: E402
from neuralmls.runtime.formats.usd import load_stage_points  # noqa: E402
from neuralmls.runtime.transforms import to_world  # noqa: E402

from conftest import tree_hashes, write_json  # noqa: E402

BODY = "/World/Char/Body"
SKEL = "/World/Char/Skel"
JOINTS = ["hip", "hip/knee", "hip/knee/ankle"]


def _m(translate, rz=0.0):
    m = Gf.Matrix4d(1).SetRotate(Gf.Rotation(Gf.Vec3d(0, 0, 1), rz))
    m.SetTranslateOnly(Gf.Vec3d(*translate))
    return m


def make_character(path, method=None):
    """SkelRoot (translated) / Skeleton (rotated, 3 joints, rest pose != bind pose, an
    animation bound) / Body: a quad column whose points blend two joints each, with a
    non-identity geomBindTransform and its own (ignored by skinning) translate."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    root = UsdSkel.Root.Define(stage, "/World/Char")
    root.AddTranslateOp().Set(Gf.Vec3d(2, 0, 1))
    skel = UsdSkel.Skeleton.Define(stage, SKEL)
    skel.AddRotateYOp().Set(30.0)
    skel.GetJointsAttr().Set(JOINTS)
    bl = [_m((0, 3, 0)), _m((0, -1.5, 0)), _m((0, -1.5, 0))]
    skel.GetBindTransformsAttr().Set(Vt.Matrix4dArray([bl[0], bl[1] * bl[0], bl[2] * bl[1] * bl[0]]))
    skel.GetRestTransformsAttr().Set(Vt.Matrix4dArray(
        [_m((0.2, 3, 0), 10), _m((0, -1.5, 0), 35), _m((0, -1.5, 0), -20)]))
    ys = np.linspace(0.0, 3.0, 13)
    ring = np.array([[-.3, 0, -.3], [.3, 0, -.3], [.3, 0, .3], [-.3, 0, .3]])
    pts = np.concatenate([ring + [0, y, 0] for y in ys])
    faces = [[4 * i + a, 4 * i + (a + 1) % 4, 4 * (i + 1) + (a + 1) % 4, 4 * (i + 1) + a]
             for i in range(len(ys) - 1) for a in range(4)]
    geom_bind = Gf.Matrix4d(1).SetRotate(Gf.Rotation(Gf.Vec3d(1, 0, 0), 15)) * \
        Gf.Matrix4d(1).SetTranslate(Gf.Vec3d(0.1, -0.2, 0.05))
    g = np.array(geom_bind).reshape(4, 4)
    local = (np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(g))[:, :3]
    mesh = UsdGeom.Mesh.Define(stage, BODY)
    mesh.AddTranslateOp().Set(Gf.Vec3d(5, 5, 5))
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(local.astype(np.float32)))
    mesh.GetFaceVertexCountsAttr().Set([4] * len(faces))
    mesh.GetFaceVertexIndicesAttr().Set(np.array(faces).ravel().tolist())
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    y = pts[:, 1]
    upper = y >= 1.5
    idx = np.where(upper[:, None], [0, 1], [1, 2]).astype(np.int32)
    w0 = np.where(upper, (y - 1.5) / 1.5, y / 1.5)
    w = np.stack([w0, 1 - w0], axis=1).astype(np.float32)
    binding.CreateJointIndicesPrimvar(False, 2).Set(Vt.IntArray.FromNumpy(idx.ravel()))
    binding.CreateJointWeightsPrimvar(False, 2).Set(Vt.FloatArray.FromNumpy(w.ravel()))
    binding.CreateGeomBindTransformAttr().Set(geom_bind)
    if method:
        binding.CreateSkinningMethodAttr().Set(method)
    anim = UsdSkel.Animation.Define(stage, SKEL + "/Anim")
    anim.GetJointsAttr().Set(JOINTS)
    for t, angle in ((1.0, 10.0), (10.0, 60.0)):
        anim.GetTranslationsAttr().Set(Vt.Vec3fArray(
            [Gf.Vec3f(0.2, 3, 0), Gf.Vec3f(0, -1.5, 0), Gf.Vec3f(0, -1.5, 0)]), t)
        r = Gf.Quatf(Gf.Rotation(Gf.Vec3d(0, 0, 1), angle).GetQuat())
        anim.GetRotationsAttr().Set(Vt.QuatfArray([r, r, Gf.Quatf(1)]), t)
        anim.GetScalesAttr().Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * 3), t)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    stage.GetRootLayer().Save()
    return path


def pxr_skinned_world(stage_path, time=None, rest=True):
    """World points of BODY as pxr skins them: at the rest pose, or animated at ``time``."""
    stage = Usd.Stage.Open(str(stage_path))
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath("/World/Char"))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    binding, = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    skel_query = cache.GetSkelQuery(binding.GetSkeleton())
    query, = binding.GetSkinningTargets()
    t = Usd.TimeCode.EarliestTime() if time is None else Usd.TimeCode(time)
    if rest:
        xf = skel_query.ComputeJointSkelTransforms(t, True)
        bind = skel_query.GetJointWorldBindTransforms()
        skin = Vt.Matrix4dArray([bind[i].GetInverse() * xf[i] for i in range(len(xf))])
    else:
        skin = skel_query.ComputeSkinningTransforms(t)
    points = Vt.Vec3fArray(UsdGeom.Mesh(stage.GetPrimAtPath(BODY)).GetPointsAttr().Get(t))
    assert query.ComputeSkinnedPoints(skin, points, t)
    k = np.array(UsdGeom.Xformable(stage.GetPrimAtPath(SKEL)).ComputeLocalToWorldTransform(t)).reshape(4, 4)
    return to_world(np.array(points, dtype=np.float64), k)


def joint_world_positions(stage_path):
    stage = Usd.Stage.Open(str(stage_path))
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(SKEL))
    cache = UsdSkel.Cache()
    skel_query = cache.GetSkelQuery(skel)
    t = Usd.TimeCode.EarliestTime()
    rest = np.array(skel_query.ComputeJointSkelTransforms(t, True)).reshape(-1, 4, 4)
    k = np.array(skel.ComputeLocalToWorldTransform(t)).reshape(4, 4)
    return to_world(rest[:, 3, :3], k)


@pytest.fixture(scope="module")
def character(tmp_path_factory):
    """(stage path, control-point JSON, rig path) - the rig trained on the stage itself,
    its control points on the displayed (skinned) character."""
    pytest.importorskip("torch")
    folder = tmp_path_factory.mktemp("skel")
    stage = make_character(folder / "char.usda")
    shown = pxr_skinned_world(stage)
    picks = {"top": shown[-2], "knee": shown[26], "foot": shown[1], "side": shown[40]}
    cps = write_json(folder / "cp.json", {
        "control_points": [{"name": n, "position": p.tolist()} for n, p in picks.items()],
        "deformations": [{"name": "bend", "offsets": {"top": [0.6, 0.3, 0.0],
                                                      "foot": [-0.4, -0.2, 0.3]}}]})
    from neuralmls.service import train_rig
    train_rig(stage, cps, folder / "char.rig")
    return stage, cps, folder / "char.rig"


def test_skinned_prim_is_read_where_pxr_displays_it(tmp_path):
    stage = make_character(tmp_path / "c.usda")
    geo = load_stage_points(stage)
    shown = pxr_skinned_world(stage)
    # the prim's own transform places the unskinned points far from what is displayed
    opened = Usd.Stage.Open(str(stage))
    unskinned = opened.GetPrimAtPath(BODY)
    m = np.array(UsdGeom.Xformable(unskinned).ComputeLocalToWorldTransform(0)).reshape(4, 4)
    local = np.array(UsdGeom.Mesh(unskinned).GetPointsAttr().Get(), dtype=np.float64)
    assert np.abs(to_world(local, m) - shown).max() > 1.0
    np.testing.assert_allclose(geo.points, shown, atol=1e-5)
    assert [(p.path, p.kind) for p in geo.prims] == [(BODY, "skinned")]


def test_training_fingerprints_the_displayed_rest_pose(character):
    stage, _, rig_path = character
    rig = Rig.load(rig_path)
    shown = pxr_skinned_world(stage)
    lo, hi = rig.manifest["asset"]["bounds"]
    np.testing.assert_allclose(lo, shown.min(0), atol=1e-5)
    np.testing.assert_allclose(hi, shown.max(0), atol=1e-5)
    assert not rig.fingerprint_warnings(load_stage_points(stage).points)


@pytest.mark.parametrize("flatten", [False, True])
def test_deformed_character_skinned_at_rest_is_mls_of_the_displayed_pose(character, tmp_path,
                                                                        flatten):
    stage, cps, rig_path = character
    rig = Rig.load(rig_path)
    data = json.loads(open(cps).read())
    targets = {c["name"]: c["position"] for c in data["control_points"]}
    for name, off in data["deformations"][0]["offsets"].items():
        targets[name] = (np.array(targets[name]) + off).tolist()
    before = tree_hashes(stage.parent)
    out = tmp_path / "bent.usda"
    report = deform_usd(rig, stage, targets=targets, output=out, flatten=flatten)
    assert tree_hashes(stage.parent) == before
    shown = pxr_skinned_world(stage)
    expected = rig.deform(shown, rig.targets(targets))
    got = pxr_skinned_world(out)
    diag = float(np.linalg.norm(shown.max(0) - shown.min(0)))
    assert np.abs(expected - shown).max() > 0.05 * diag  # a real deformation
    assert np.abs(got - expected).max() <= 1e-4 * diag
    assert report.details["skinned"] == [BODY] and BODY in report.deformed
    assert report.details["skeletons"] == [SKEL]
    assert "1 skinned" in report.summary()
    # the skeleton follows: each joint sits where MLS moves its rest position
    joints = joint_world_positions(stage)
    np.testing.assert_allclose(joint_world_positions(out),
                               rig.deform(joints, rig.targets(targets)), atol=1e-4 * diag)
    # the animation still plays: same joints, finite points, two frames that differ
    s = Usd.Stage.Open(str(out))
    skel = UsdSkel.Skeleton(s.GetPrimAtPath(SKEL))
    assert list(skel.GetJointsAttr().Get()) == JOINTS
    assert len(skel.GetRestTransformsAttr().Get()) == len(skel.GetBindTransformsAttr().Get()) == 3
    f1, f10 = pxr_skinned_world(out, 1, rest=False), pxr_skinned_world(out, 10, rest=False)
    assert np.isfinite(f1).all() and np.isfinite(f10).all()
    assert np.abs(f10 - f1).max() > 0.1 * diag
    if flatten:
        assert not s.GetRootLayer().subLayerPaths


def test_skinned_prim_listed_by_the_cli(character, tmp_path, capsys):
    stage, cps, rig_path = character
    code = main(["deform", str(rig_path), str(stage), "--deformation", f"{cps}:bend",
                 "-o", str(tmp_path / "o.usda"), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    rep = json.loads(out)
    assert rep["skinned"] == [BODY] and rep["skeletons"] == [SKEL]
    code = main(["deform", str(rig_path), str(stage), "--deformation", f"{cps}:bend",
                 "-o", str(tmp_path / "o2.usda")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert f"skinned {BODY}" in out and "1 skinned" in out


def test_dual_quaternion_skinning_is_refused_with_a_reason(tmp_path, character):
    from neuralmls.runtime.errors import AssetError
    stage = make_character(tmp_path / "dq.usda", method="dualQuaternion")
    with pytest.raises(AssetError, match="dual-quaternion skinning is not supported"):
        load_stage_points(stage)
    report = deform_usd(Rig.load(character[2]), stage, targets={}, output=tmp_path / "o.usda")
    assert report.details["skinned"] == [] and any("dual-quaternion" in why for _, why in report.skipped)


def test_animate_time_samples_skinned_points_and_keeps_the_skeleton(character, tmp_path):
    stage, cps, rig_path = character
    rig = Rig.load(rig_path)
    shown = pxr_skinned_world(stage)
    a = rig.control_points.copy()
    b = a + np.array([0.0, 0.4, 0.2])
    b[0] += [0.5, 0.0, 0.0]
    out = tmp_path / "anim.usda"
    report = deform_usd(rig, stage, frames=[(1.0, a), (5.0, b)], output=out)
    assert report.details["skinned"] == [BODY] and report.details["skeletons"] == []
    assert any("kept at their rest pose" in w for w in report.warnings)
    diag = float(np.linalg.norm(shown.max(0) - shown.min(0)))
    for time, targets in ((1.0, a), (5.0, b)):
        got = pxr_skinned_world(out, time)
        assert np.abs(got - rig.deform(shown, targets)).max() <= 1e-4 * diag
    np.testing.assert_allclose(joint_world_positions(out), joint_world_positions(stage))


def test_maps_to_bind_of_some_rows_equals_those_rows_of_all():
    """The lazy normal fallback takes the maps of a few points to bind space: rows=
    gives those points' rows of the full conversion (a singular row stays identity)."""
    from neuralmls.runtime.formats.usd.skel import SkinBinding
    rng = np.random.default_rng(5)
    lin = rng.normal(size=(40, 3, 3))
    lin[7] = 0.0  # singular skinning matrix
    skin = SkinBinding(path="/p", skeleton="/s", lin=lin, offset=np.zeros((40, 3)))
    maps = rng.normal(size=(40, 3, 3))
    rows = np.array([39, 7, 0, 7, 12])
    np.testing.assert_allclose(skin.maps_to_bind(maps[rows], rows=rows),
                               skin.maps_to_bind(maps)[rows], rtol=0, atol=1e-12)
    assert np.array_equal(skin.maps_to_bind(maps[rows], rows=rows)[1], np.eye(3))


def _train_cli(capsys, stage, cps, rig):
    code = main(["train", str(stage), "-c", str(cps), "-o", str(rig), "--steps", "5"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return out, err, Rig.load(rig).manifest["training"]


def test_train_says_the_pose_and_warns_about_control_points_off_it(tmp_path, capsys):
    """A skinned stage trains at its skeleton's rest pose: the summary and the rig's
    training record say so; control points placed on an animated frame (far from the rest
    surface) are a warning, in train's output and in the record."""
    pytest.importorskip("torch")
    stage = make_character(tmp_path / "char.usda")
    at_rest, animated = pxr_skinned_world(stage), pxr_skinned_world(stage, time=10.0, rest=False)
    picks = [-2, 26, 1, 40]
    for name, shown in (("rest", at_rest), ("animated", animated)):
        write_json(tmp_path / f"{name}.json", {"control_points": [
            {"name": f"c{i}", "position": shown[j].tolist()} for i, j in enumerate(picks)]})
    out, err, record = _train_cli(capsys, stage, tmp_path / "rest.json", tmp_path / "rest.rig")
    assert "at the rest pose: 1 skinned prim(s) at their skeleton's restTransforms" in out
    assert record["pose"].startswith("rest pose") and record["warnings"] == []
    assert "warning" not in err

    out, err, record = _train_cli(capsys, stage, tmp_path / "animated.json",
                                  tmp_path / "animated.rig")
    warning, = [ln for ln in err.splitlines() if ln.startswith("neuralmls: warning:")]
    assert "2 control point(s) lie far from the asset's surface (more than 10% of its " \
           "bounding-box diagonal: 'c1', 'c2'" in warning and "another pose" in warning
    assert record["warnings"] and record["warnings"][0] in warning
    assert "at the rest pose" in out
    assert main(["inspect", str(tmp_path / "animated.rig")]) == 0
    shown = capsys.readouterr().out
    assert "  pose           rest pose: 1 skinned prim(s)" in shown
    assert "  warning        2 control point(s) lie far from the asset's surface" in shown
