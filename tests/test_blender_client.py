"""A real client: Blender 5.0 (``bpy`` as a module, headless) opens our outputs.

Blender lives in its own virtualenv (``.venv-blender``: Python 3.11, ``bpy==5.0.1``,
numpy < 2), which ``make test`` creates; each check runs ``tests/blender_client.py``
with that python in a subprocess and compares what Blender reports with our files:
world-space vertices, our written normals against the normals Blender computes itself
for the deformed faces, split normals, and textures found from another folder.
``NEURALMLS_BLENDER_PYTHON`` points at another Blender-capable python.
"""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import lift_targets
from test_normals import CUBE, CUBE_FACES, _usd_mesh_stage, degrees, newell

from neuralmls.runtime import deform_obj
from neuralmls.runtime.formats.obj.document import parse_obj

ROOT = Path(__file__).resolve().parents[1]
CLIENT = Path(__file__).with_name("blender_client.py")


def _blender_python():
    env = os.environ.get("NEURALMLS_BLENDER_PYTHON")
    if env:
        return Path(env)
    if shutil.which("python3.11") is None:
        pytest.skip("python3.11 not found: Blender's bpy 5.0.1 module needs Python 3.11")
    python = ROOT / ".venv-blender" / "bin" / "python"
    if not python.exists():
        pytest.skip(f"{python} missing: `make test` (or `make blender`) creates it; "
                    "see .venv-blender.log if that failed")
    return python


@pytest.fixture(scope="module")
def blender():
    """Callable: path of an OBJ/USD file -> Blender's report (dict)."""
    python = _blender_python()

    def run(path):
        report = Path(path).with_suffix(".blender.json")
        proc = subprocess.run([str(python), str(CLIENT), str(path), str(report)],
                              capture_output=True, text=True, timeout=300,
                              cwd=Path(path).anchor)  # a working folder unrelated to the file
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
        data = json.loads(report.read_text())
        data["log"] = proc.stdout + proc.stderr
        return data

    return run


def _png(path, size):
    from PIL import Image
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, (180, 90, 60)).save(path)


def _textured_ball(ball, folder):
    """The smooth ball OBJ in ``folder`` with its m.mtl and texture."""
    _, rig, obj, *_ = ball
    folder.mkdir(parents=True)
    shutil.copy(obj, folder / "ball.obj")
    _png(folder / "maps" / "skin.png", (16, 8))
    (folder / "m.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd maps/skin.png\n")
    return folder / "ball.obj"


def _check_normals(mesh):
    got, own = np.array(mesh["imported_normals"]), np.array(mesh["recomputed_normals"])
    assert mesh["has_custom_normals"]
    err = degrees(got, own)
    assert err.mean() <= 0.5 and np.percentile(err, 99) <= 2.0, (err.mean(), err.max())


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_blenders_ply_of_quads_and_triangles_deforms_and_opens_in_blender(ball, blender,
                                                                          tmp_path, encoding):
    """Blender writes PLY with mixed polygon sizes (which trimesh cannot read), binary or
    ASCII: it is read from its bytes, deformed, written in its own layout, and Blender
    opens it."""
    from neuralmls.runtime import deform_file
    from neuralmls.runtime.formats.ply.document import read_ply
    _, rig, obj, *_ = ball
    src, out = tmp_path / "ball.ply", tmp_path / "out.ply"
    flag = "--to-ply" if encoding == "binary" else "--to-ply-ascii"
    proc = subprocess.run([str(_blender_python()), str(CLIENT), flag, str(obj), str(src)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    doc = read_ply(src)
    assert doc.encoding == encoding and doc.normals is not None
    deform_file(rig, src, lift_targets(rig), out)
    moved = read_ply(out)
    if encoding == "binary":
        assert len(out.read_bytes()) == len(src.read_bytes())
    else:  # the lines after the vertices (the faces) come back byte for byte
        n = len(doc.positions)
        tail = src.read_bytes().split(b"end_header\n")[1].split(b"\n")[n:]
        assert out.read_bytes().split(b"end_header\n")[1].split(b"\n")[n:] == tail
    np.testing.assert_allclose(moved.positions, rig.deform(doc.positions, lift_targets(rig)),
                               atol=1e-6)
    data = blender(out)
    (mesh,) = data["meshes"]
    diag = np.linalg.norm(np.ptp(moved.positions, axis=0))
    assert np.abs(np.array(mesh["world_vertices"]) - moved.positions).max() <= 1e-6 * diag
    sizes = np.bincount(mesh["corner_faces"])
    assert {3, 4} <= set(sizes.tolist())  # quads and triangles, as exported
    assert len(doc.triangles) == int((sizes - 2).sum())
    _check_normals(mesh)


def test_blender_opens_the_deformed_obj_from_another_folder(ball, blender, tmp_path):
    _, rig, *_ = ball
    src = _textured_ball(ball, tmp_path / "src")
    out = tmp_path / "out" / "lifted" / "ball.obj"
    out.parent.mkdir(parents=True)
    deform_obj(rig, src, lift_targets(rig), out)
    data = blender(out)
    (mesh,) = data["meshes"]
    ours = parse_obj(out).positions
    diag = np.linalg.norm(np.ptp(ours, axis=0))
    assert np.abs(np.array(mesh["world_vertices"]) - ours).max() <= 1e-7 * diag
    _check_normals(mesh)
    assert "cannot read from mtl" not in data["log"].lower(), data["log"]
    (image,) = mesh["images"]
    assert Path(image["filepath"]).resolve() == (src.parent / "maps" / "skin.png").resolve()
    assert image["size"] == [16, 8]


def test_blender_keeps_the_cubes_split_normals(ball, blender, tmp_path):
    _, rig, *_ = ball
    src = tmp_path / "cube.obj"
    src.write_text(CUBE)
    out = tmp_path / "cube_out.obj"
    deform_obj(rig, src, lift_targets(rig), out)
    (mesh,) = blender(out)["meshes"]
    got, faces = np.array(mesh["imported_normals"]), np.array(mesh["polygon_normals"])
    # every corner carries its own face's normal: the edges stay sharp in Blender
    assert degrees(got, faces[mesh["corner_faces"]]).max() < 0.01
    ours = newell(parse_obj(out).positions, CUBE_FACES)
    assert degrees(faces, ours).max() < 0.01


@pytest.mark.parametrize("flatten", [True, False], ids=["flatten", "override"])
def test_blender_opens_the_deformed_usd(ball, blender, tmp_path, flatten):
    pytest.importorskip("pxr")
    from pxr import Sdf, Usd, UsdGeom, UsdShade

    from neuralmls.runtime import deform_usd
    _, rig, obj, v, f, vn = ball
    src_dir = tmp_path / "src"
    src_dir.mkdir()
    _png(src_dir / "tex" / "skin.png", (16, 8))
    src = _usd_mesh_stage(src_dir / "ball.usda", v, np.full(len(f), 3), f.ravel(),
                          vn[f.ravel()], "faceVarying", True)
    stage = Usd.Stage.Open(str(src))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    mat = UsdShade.Material.Define(stage, "/World/Looks/Skin")
    surf = UsdShade.Shader.Define(stage, "/World/Looks/Skin/Surface")
    surf.CreateIdAttr("UsdPreviewSurface")
    tex = UsdShade.Shader.Define(stage, "/World/Looks/Skin/Tex")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set("./tex/skin.png")
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        tex.ConnectableAPI(), "rgb")
    mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    prim = stage.GetPrimAtPath("/World/Obj/Shape")
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)
    stage.GetRootLayer().Save()

    out = tmp_path / "out" / "shot" / "ball.usda"
    out.parent.mkdir(parents=True)
    deform_usd(rig, src, targets=lift_targets(rig), output=out, flatten=flatten)
    composed = Usd.Stage.Open(str(out))
    shape = composed.GetPrimAtPath("/World/Obj/Shape")
    m = np.array(UsdGeom.Xformable(shape).ComputeLocalToWorldTransform(0)).reshape(4, 4)
    local = np.array(UsdGeom.Mesh(shape).GetPointsAttr().Get(), dtype=np.float64)
    world = local @ m[:3, :3] + m[3, :3]

    data = blender(out)
    (mesh,) = data["meshes"]
    diag = np.linalg.norm(np.ptp(world, axis=0))
    assert np.abs(np.array(mesh["world_vertices"]) - world).max() <= 1e-6 * diag
    _check_normals(mesh)
    (image,) = mesh["images"]
    assert Path(image["filepath"]).resolve() == (src_dir / "tex" / "skin.png").resolve()
    assert image["size"] == [16, 8]
