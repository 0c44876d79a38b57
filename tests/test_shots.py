"""Shots through pxr: controls written and read back, deform --controls at every frame,
value clips bit-equal to the unclipped output, the refusals, DCC-style conversions, usdz."""

import numpy as np
import pytest

pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdUtils  # noqa: E402

from neuralmls.cli import main  # noqa: E402
from neuralmls.runtime import Rig  # noqa: E402
from neuralmls.runtime.formats.usd.controls import NAME_ATTR  # noqa: E402

FRAMES = (1, 7)
BODY = "/Teapot/Body"
MOVED = "/Teapot/Offset/Copy"


def _normals(points, counts, indices):
    """Area-weighted vertex normals of a polygon mesh (fan triangles)."""
    out = np.zeros_like(points)
    start = 0
    for c in counts:
        face = indices[start:start + c]
        for i in range(1, c - 1):
            a, b, d = points[face[0]], points[face[i]], points[face[i + 1]]
            n = np.cross(b - a, d - a)
            out[[face[0], face[i], face[i + 1]]] += n
        start += c
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


@pytest.fixture(scope="module")
def shot_stage(tmp_path_factory, teapot_paths):
    """The bundled teapot stage with vertex normals, plus a copy under a moved, turned
    Xform (prim transforms on the way to the rig's space)."""
    from neuralmls.service import demo_stage
    folder = tmp_path_factory.mktemp("shot")
    stage = Usd.Stage.Open(str(demo_stage()))
    flat = stage.Flatten()
    path = folder / "shot.usda"
    flat.Export(str(path))
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(BODY))
    pts = np.array(mesh.GetPointsAttr().Get(), dtype=np.float64)
    normals = _normals(pts, list(mesh.GetFaceVertexCountsAttr().Get()),
                       list(mesh.GetFaceVertexIndicesAttr().Get()))
    mesh.CreateNormalsAttr().Set([Gf.Vec3f(*map(float, n)) for n in normals])
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    xf = UsdGeom.Xform.Define(stage, "/Teapot/Offset")
    xf.AddTranslateOp().Set(Gf.Vec3d(0.02, 0.01, 0.0))
    xf.AddRotateYOp().Set(20.0)
    Sdf.CopySpec(stage.GetRootLayer(), Sdf.Path(BODY), stage.GetRootLayer(), Sdf.Path(MOVED))
    stage.GetRootLayer().Save()
    return path


def _key(controls, out, moves, frames=FRAMES):
    """Key the control prims of ``controls`` (pxr, as an animator would): each named
    control moves linearly from rest at the first frame by ``moves[name]`` at the last."""
    stage = Usd.Stage.Open(str(controls))
    stage.SetStartTimeCode(frames[0])
    stage.SetEndTimeCode(frames[1])
    for prim in stage.Traverse():
        if prim.GetName() in moves:
            op = UsdGeom.Xformable(prim).GetOrderedXformOps()[0]
            rest = op.Get()
            op.Set(rest, frames[0])
            op.Set(rest + Gf.Vec3d(*moves[prim.GetName()]), frames[1])
    stage.GetRootLayer().Export(str(out))
    return out


def _expected_targets(rig, moves, tc, frames=FRAMES):
    q = rig.control_points.copy()
    s = (tc - frames[0]) / (frames[1] - frames[0])
    for name, d in moves.items():
        q[rig.names.index(name)] += s * np.asarray(d)
    return q


MOVES = {"spout_tip": (0.0, 0.08, -0.05), "lid_knob": (0.0, 0.03, 0.0)}


@pytest.fixture(scope="module")
def animated(tmp_path_factory, teapot_rig):
    folder = tmp_path_factory.mktemp("anim")
    controls = folder / "controls.usda"
    assert main(["controls", str(teapot_rig), "-o", str(controls), "-q"]) == 0
    return _key(controls, folder / "anim.usda", MOVES)


def _values(path, prim, name, tc):
    stage = Usd.Stage.Open(Usd.Stage.Open(str(path)).Flatten())
    return np.array(stage.GetPrimAtPath(prim).GetAttribute(name).Get(tc))


def test_controls_layer(tmp_path, teapot_rig):
    out = tmp_path / "c.usda"
    assert main(["controls", str(teapot_rig), "-o", str(out), "-q"]) == 0
    rig = Rig.load(teapot_rig, cache=False)
    stage = Usd.Stage.Open(str(out))
    info = stage.GetRootLayer().customLayerData["neuralmls"]
    assert info["rig_sha256"] == rig.sha256 and info["controls"] == rig.k
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    scope = stage.GetPrimAtPath("/NeuralMLS/teapot")
    kids = scope.GetChildren()
    assert [c.GetName() for c in kids] == rig.names  # the teapot's names are USD-safe
    cache = UsdGeom.XformCache()
    for c, p in zip(kids, rig.control_points, strict=True):
        assert c.IsA(UsdGeom.Xform) and c.GetAttribute(NAME_ATTR).Get() == c.GetName()
        assert np.allclose(cache.GetLocalToWorldTransform(c).ExtractTranslation(), p, atol=1e-12)


def test_unsafe_names_are_made_valid_and_clashes_refused(tmp_path):
    from neuralmls.runtime.errors import ControlPointError
    from neuralmls.runtime.formats.usd.controls import safe_names, write_controls
    assert safe_names(["spout tip", "1st", "ok"]) == ["spout_tip", "_st", "ok"]
    with pytest.raises(ControlPointError, match="name clash"):
        safe_names(["a b", "a-b"])
    out = tmp_path / "c.usda"
    write_controls(out, ["spout tip"], [[0, 1, 2]], "0" * 64, "r.rig")
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/NeuralMLS/r/spout_tip")
    assert prim.GetAttribute(NAME_ATTR).Get() == "spout tip"


def test_every_frame_is_the_rig_at_that_frames_targets(tmp_path, teapot_rig, shot_stage, animated):
    out = tmp_path / "out.usda"
    assert main(["deform", str(teapot_rig), str(shot_stage), "--controls", str(animated),
                 "-o", str(out), "-q"]) == 0
    rig = Rig.load(teapot_rig, cache=False)
    src = Usd.Stage.Open(str(shot_stage))
    rest = np.array(UsdGeom.Mesh(src.GetPrimAtPath(BODY)).GetPointsAttr().Get(), dtype=np.float64)
    diag = float(np.linalg.norm(np.ptp(rest, axis=0)))
    stage = Usd.Stage.Open(str(out))
    attr = stage.GetPrimAtPath(BODY).GetAttribute("points")
    assert attr.GetTimeSamples() == [float(t) for t in range(FRAMES[0], FRAMES[1] + 1)]
    for tc in attr.GetTimeSamples():
        want = rig.deform(rest, _expected_targets(rig, MOVES, tc))
        got = np.array(attr.Get(tc), dtype=np.float64)
        assert np.abs(got - want).max() <= 1e-6 * diag
    assert stage.GetPrimAtPath(BODY).GetAttribute("normals").GetTimeSamples()
    assert stage.GetPrimAtPath(BODY).GetAttribute("extent").GetTimeSamples()


def test_clipped_and_unclipped_outputs_are_bit_equal(tmp_path, teapot_rig, shot_stage, animated):
    plain, clipped = tmp_path / "plain.usda", tmp_path / "clipped.usda"
    base = ["deform", str(teapot_rig), str(shot_stage), "--controls", str(animated), "-q"]
    assert main(base + ["-o", str(plain)]) == 0
    assert main(base + ["-o", str(clipped), "--clips", "3"]) == 0
    clips = sorted((tmp_path / "clipped.clips").iterdir())
    assert [p.name for p in clips] == ["frames_1_3.usdc", "frames_4_6.usdc", "frames_7_7.usdc"]
    assert (tmp_path / "clipped.manifest.usda").is_file()
    assert (tmp_path / "clipped.topology.usda").is_file()
    assert clipped.stat().st_size < 2000  # the root layer stays small
    root = Usd.Stage.Open(str(clipped))
    assert Usd.ClipsAPI(root.GetPrimAtPath("/Teapot")).GetClipAssetPaths()
    a = Usd.Stage.Open(Usd.Stage.Open(str(plain)).Flatten())
    b = Usd.Stage.Open(Usd.Stage.Open(str(clipped)).Flatten())
    for prim in (BODY, MOVED):
        for name in ("points", "normals", "extent"):
            attr_a = a.GetPrimAtPath(prim).GetAttribute(name)
            assert attr_a.GetTimeSamples() == [float(t) for t in range(1, 8)]
            for tc in range(FRAMES[0], FRAMES[1] + 1):
                x = np.array(attr_a.Get(tc))
                y = np.array(b.GetPrimAtPath(prim).GetAttribute(name).Get(tc))
                assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), (prim, name, tc)


def test_frames_range_and_held_values(tmp_path, teapot_rig, shot_stage, animated):
    out = tmp_path / "out.usda"
    assert main(["deform", str(teapot_rig), str(shot_stage), "--controls", str(animated),
                 "--frames", "5:9", "-o", str(out), "-q"]) == 0
    stage = Usd.Stage.Open(str(out))
    attr = stage.GetPrimAtPath(BODY).GetAttribute("points")
    assert attr.GetTimeSamples() == [5.0, 6.0, 7.0, 8.0, 9.0]
    # past the last key USD holds the last value: frames 7, 8 and 9 are the same pose
    assert np.array_equal(np.array(attr.Get(7)), np.array(attr.Get(9)))
    assert not np.array_equal(np.array(attr.Get(5)), np.array(attr.Get(7)))


def _dcc_roundtrip(src, out):
    """What a Z-up, metre DCC does on import + export: wrap the roots under /root, drop
    custom attributes and layer data, write Z-up in another unit."""
    stage = Usd.Stage.Open(str(src))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    new = Usd.Stage.CreateNew(str(out))
    UsdGeom.SetStageUpAxis(new, "Z")
    UsdGeom.SetStageMetersPerUnit(new, 1.0)
    new.SetStartTimeCode(stage.GetStartTimeCode())
    new.SetEndTimeCode(stage.GetEndTimeCode())
    UsdGeom.Xform.Define(new, "/root")
    scale = mpu / 1.0
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Xform):
            continue
        path = "/root" + str(prim.GetPath())
        for p in Sdf.Path(path).GetPrefixes()[1:-1]:
            if not new.GetPrimAtPath(p):
                UsdGeom.Xform.Define(new, p)
        xf = UsdGeom.Xform.Define(new, path)
        op = xf.AddTranslateOp()
        src_op = UsdGeom.Xformable(prim).GetOrderedXformOps()
        if not src_op:
            continue
        for tc in src_op[0].GetTimeSamples() or [Usd.TimeCode.Default()]:
            x, y, z = src_op[0].Get(tc)
            op.Set(Gf.Vec3d(x * scale, -z * scale, y * scale), tc)
    new.GetRootLayer().Save()
    return out


def test_a_dcc_roundtrip_of_the_controls_gives_the_same_shot(tmp_path, teapot_rig, shot_stage,
                                                              animated):
    zup = _dcc_roundtrip(animated, tmp_path / "from_dcc.usda")
    assert "neuralmls" not in Usd.Stage.Open(str(zup)).GetRootLayer().customLayerData
    a, b = tmp_path / "a.usda", tmp_path / "b.usda"
    base = ["deform", str(teapot_rig), str(shot_stage), "-q", "--controls"]
    assert main(base + [str(animated), "-o", str(a)]) == 0
    assert main(base + [str(zup), "-o", str(b)]) == 0
    for tc in range(FRAMES[0], FRAMES[1] + 1):
        x, y = _values(a, BODY, "points", tc), _values(b, BODY, "points", tc)
        assert np.abs(x - y).max() < 1e-6


def test_controls_from_the_shots_own_stage(tmp_path, teapot_rig, shot_stage, animated):
    shot = tmp_path / "shot_with_controls.usda"
    layer = Sdf.Layer.CreateNew(str(shot))
    layer.subLayerPaths.append(str(animated))
    layer.subLayerPaths.append(str(shot_stage))
    layer.Save()
    a, b = tmp_path / "a.usda", tmp_path / "b.usda"
    assert main(["deform", str(teapot_rig), str(shot), "--controls", "-o", str(a), "-q"]) == 0
    assert main(["deform", str(teapot_rig), str(shot_stage), "--controls", str(animated),
                 "-o", str(b), "-q"]) == 0
    for tc in (1, 4, 7):
        assert np.array_equal(_values(a, BODY, "points", tc), _values(b, BODY, "points", tc))


def _edit(src, out, fn):
    stage = Usd.Stage.Open(str(src))
    fn(stage)
    stage.GetRootLayer().Export(str(out))
    return out


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.RemovePrim("/NeuralMLS/teapot/spout_tip"), "control prim(s) missing under "
                                                            "/NeuralMLS/teapot: spout_tip"),
    (lambda s: UsdGeom.Xform.Define(s, "/NeuralMLS/teapot/tail"), "extra control prim(s) under "
                                                                  "/NeuralMLS/teapot"),
    (lambda s: s.GetPrimAtPath("/NeuralMLS/teapot/lid_knob").GetAttribute(NAME_ATTR).Set(
        "lid top"), "name clash"),
    (lambda s: s.GetPrimAtPath("/NeuralMLS/teapot").GetAttribute(
        "neuralmls:rigSha256").Set("ab" * 32), "rig mismatch"),
    (lambda s: s.RemovePrim("/NeuralMLS"), "no control prims of this rig"),
])
def test_refusals_in_one_line_nothing_written(tmp_path, capsys, teapot_rig, shot_stage,
                                              animated, edit, message):
    bad = _edit(animated, tmp_path / "bad.usda", edit)
    out = tmp_path / "out.usda"
    code = main(["deform", str(teapot_rig), str(shot_stage), "--controls", str(bad),
                 "-o", str(out), "--clips", "2"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1 and message in err, err
    assert err.startswith("neuralmls: error: ")
    assert not out.exists() and not (tmp_path / "out.clips").exists()


def test_deform_needs_one_of_deformation_or_controls(capsys, teapot_rig, shot_stage, animated):
    assert main(["deform", str(teapot_rig), str(shot_stage), "-o", "x.usda"]) == 2
    assert "--deformation JSON[:NAME] or --controls" in capsys.readouterr().err
    assert main(["deform", str(teapot_rig), str(shot_stage), "-o", "x.usda", "-d", "a.json",
                 "--clips", "3"]) == 2


def _textured_package(folder):
    """A usdz of the bundled teapot with a UsdPreviewSurface material and its PNG texture,
    packed by UsdUtils (a package as a DCC exports it)."""
    from PIL import Image

    from neuralmls.service import demo_stage
    from pxr import UsdShade
    Image.new("RGB", (16, 16), (200, 80, 40)).save(folder / "albedo.png")
    stage_path = folder / "textured.usda"
    Usd.Stage.Open(str(demo_stage())).Flatten().Export(str(stage_path))
    stage = Usd.Stage.Open(str(stage_path))
    mat = UsdShade.Material.Define(stage, "/Teapot/Looks/Clay")
    surface = UsdShade.Shader.Define(stage, "/Teapot/Looks/Clay/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    tex = UsdShade.Shader.Define(stage, "/Teapot/Looks/Clay/Albedo")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set("albedo.png")
    rgb = tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    mat.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    body = stage.GetPrimAtPath(BODY)
    UsdShade.MaterialBindingAPI.Apply(body).Bind(mat)
    stage.GetRootLayer().Save()
    package = folder / "textured.usdz"
    assert UsdUtils.CreateNewARKitUsdzPackage(str(stage_path), str(package))
    return package


def test_usdz_in_usdz_out(tmp_path, teapot_rig, teapot_paths, capsys):
    from neuralmls.runtime.formats.usd.package import compliance_errors
    src = _textured_package(tmp_path)
    assert any(n.endswith("albedo.png") for n in _zip_names(src))
    out = tmp_path / "out" / "deformed.usdz"
    out.parent.mkdir()
    assert main(["deform", str(teapot_rig), str(src), "-d", f"{teapot_paths[1]}:long_spout",
                 "-o", str(out)]) == 0
    assert "; usdz package, flattened" in capsys.readouterr().out  # the summary line
    new = set(compliance_errors(out)) - set(compliance_errors(src))
    assert not new, new
    assert "albedo.png" in " ".join(_zip_names(out))  # the texture travels inside
    stage = Usd.Stage.Open(str(out))
    assert not stage.GetRootLayer().subLayerPaths  # flattened
    src_stage = Usd.Stage.Open(str(src))
    before = np.array(UsdGeom.Mesh(src_stage.GetPrimAtPath(BODY)).GetPointsAttr().Get())
    after = np.array(UsdGeom.Mesh(stage.GetPrimAtPath(BODY)).GetPointsAttr().Get())
    assert before.shape == after.shape and not np.array_equal(before, after)
    tex = stage.GetPrimAtPath("/Teapot/Looks/Clay/Albedo").GetAttribute("inputs:file").Get()
    assert tex.resolvedPath and "deformed.usdz[" in tex.resolvedPath


def _zip_names(path):
    import zipfile
    with zipfile.ZipFile(path) as z:
        return z.namelist()


def test_the_package_check_finds_a_broken_package(tmp_path):
    """The checker the usdz test relies on does report: a package whose layer points at a
    texture outside it breaks the package's encapsulation."""
    from neuralmls.runtime.formats.usd.package import compliance_errors
    package = _textured_package(tmp_path)
    layer_name = next(n for n in _zip_names(package) if n.endswith(".usdc"))
    import zipfile
    with zipfile.ZipFile(package) as z:
        (tmp_path / "inner.usdc").write_bytes(z.read(layer_name))
    inner = Sdf.Layer.FindOrOpen(str(tmp_path / "inner.usdc"))
    from pxr import UsdUtils as U
    U.ModifyAssetPaths(inner, lambda p: str(tmp_path / "albedo.png") if p.endswith(".png") else p)
    inner.Save()
    broken = tmp_path / "broken.usdz"
    with zipfile.ZipFile(broken, "w", zipfile.ZIP_STORED) as z:
        z.write(tmp_path / "inner.usdc", "inner.usdc")
    assert compliance_errors(broken)
