"""Every reference in an output resolves from the output's own folder: OBJ material
libraries and their images, asset paths of flattened USD, override layers' sublayers."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from neuralmls.runtime import Rig, deform_obj

SPOUT = {"spout_tip": (0.0, 0.22, -0.32)}


def _png(path, size, color):
    from PIL import Image
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, color).save(path)


def textured_obj(folder):
    """src/model.obj + model.mtl + images/ (a grid inside the teapot's box)."""
    folder.mkdir(parents=True, exist_ok=True)
    _png(folder / "images" / "wood grain.png", (8, 4), (200, 120, 40))
    _png(folder / "images" / "bump.png", (4, 4), (128, 128, 128))
    (folder / "model.mtl").write_text(
        "# materials\nnewmtl wood\nKd 0.8 0.5 0.2\nmap_Kd images/wood grain.png\n"
        "bump -bm 0.5 images/bump.png\nmap_Ks missing.png\n")
    xs = np.linspace(-0.15, 0.15, 6)
    grid = np.array([(x, 0.1, z) for z in np.linspace(-0.26, 0.22, 6) for x in xs])
    quads = [(r * 6 + c + 1, r * 6 + c + 2, (r + 1) * 6 + c + 2, (r + 1) * 6 + c + 1)
             for r in range(5) for c in range(5)]
    text = ("# textured grid\nmtllib model.mtl\no grid\n"
            + "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in grid)
            + "".join(f"vt {x:.4f} {z:.4f}\n" for x, _, z in grid)
            + "vn 0 1 0\nusemtl wood\ns off\n"
            + "".join("f " + " ".join(f"{i}/{i}/1" for i in q) + "\n" for q in quads))
    (folder / "model.obj").write_text(text)
    return folder / "model.obj"


def test_obj_written_elsewhere_keeps_its_textures(teapot_rig, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    src = textured_obj(tmp_path / "src")
    before = {p: p.read_bytes() for p in src.parent.rglob("*") if p.is_file()}
    out_dir = tmp_path / "renders" / "shot1"
    out_dir.mkdir(parents=True)
    out = out_dir / "deformed.obj"
    rig = Rig.load(teapot_rig)
    report = deform_obj(rig, src, SPOUT, out)
    copied = [n for n in report.notes if "copied to" in n]  # the report says so
    assert len(copied) == 1 and str(out.with_suffix(".mtl")) in copied[0]
    # only the mtllib line differs; it names a copy beside the output
    a, b = src.read_text().splitlines(), out.read_text().splitlines()
    changed = [(x, y) for x, y in zip(a, b, strict=True)
               if x != y and not x.startswith(("v ", "vn "))]
    assert changed == [("mtllib model.mtl", "mtllib deformed.mtl")]
    mtl = (out_dir / "deformed.mtl").read_text().splitlines()
    assert "map_Kd ../../src/images/wood grain.png" in mtl
    assert "bump -bm 0.5 ../../src/images/bump.png" in mtl
    assert "map_Ks missing.png" in mtl and "Kd 0.8 0.5 0.2" in mtl  # the rest verbatim
    assert {p: p.read_bytes() for p in src.parent.rglob("*") if p.is_file()} == before
    # a reader opening the output from another folder finds the material and its image
    # (trimesh >= 5 follows paths outside the OBJ's folder only when allowed to)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        resolver = trimesh.resolvers.FilePathResolver(str(out), allow_anywhere=True)
        scene = trimesh.load(str(out), process=False, resolver=resolver, force="mesh")
    finally:
        os.chdir(cwd)
    image = scene.visual.material.image
    assert image is not None and image.size == (8, 4)


def test_obj_in_the_input_folder_is_unchanged_but_positions(teapot_rig, tmp_path):
    src = textured_obj(tmp_path / "src")
    out = src.parent / "deformed.obj"
    notes = deform_obj(Rig.load(teapot_rig), src, SPOUT, out).notes
    assert not any("copied to" in n for n in notes)  # nothing copied
    a, b = src.read_text().splitlines(), out.read_text().splitlines()
    assert ([x for x in a if not x.startswith(("v ", "vn "))]
            == [y for y in b if not y.startswith(("v ", "vn "))])
    assert not (src.parent / "deformed.mtl").exists()


def _textured_stage(folder):
    """src/scene.usda referencing geo/part.usda; textures authored relative to each."""
    from pxr import Sdf, Usd, UsdGeom, UsdShade
    _png(folder / "tex" / "a.png", (2, 2), (255, 0, 0))
    _png(folder / "geo" / "tex" / "b.png", (2, 2), (0, 255, 0))
    _png(folder / "tex" / "c.png", (2, 2), (0, 0, 255))
    part = Usd.Stage.CreateNew(str(folder / "geo" / "part.usda"))
    mesh = UsdGeom.Mesh.Define(part, "/Part")
    mesh.CreatePointsAttr([(-0.1, 0.05, -0.2), (0.1, 0.05, -0.2), (0.0, 0.2, 0.1)])
    mesh.CreateFaceVertexCountsAttr([3])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2])
    shader = UsdShade.Shader.Define(part, "/Part/Looks/Tex")
    shader.CreateInput("file", Sdf.ValueTypeNames.Asset).Set("./tex/b.png")
    part.SetDefaultPrim(part.GetPrimAtPath("/Part"))
    part.GetRootLayer().Save()
    stage = Usd.Stage.CreateNew(str(folder / "scene.usda"))
    UsdGeom.Xform.Define(stage, "/World")
    stage.DefinePrim("/World/Part").GetReferences().AddReference("./geo/part.usda")
    shader = UsdShade.Shader.Define(stage, "/World/Looks/Tex")
    shader.CreateInput("file", Sdf.ValueTypeNames.Asset).Set("tex/a.png")
    shader.CreateInput("abs", Sdf.ValueTypeNames.Asset).Set(str(folder / "tex" / "c.png"))
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    stage.GetRootLayer().Save()
    return folder / "scene.usda"


def test_flattened_usd_asset_paths_resolve_from_the_output(teapot_rig, tmp_path):
    pytest.importorskip("pxr")
    from pxr import Usd

    from neuralmls.runtime import deform_usd
    src = _textured_stage(tmp_path / "src")
    out_dir = tmp_path / "out" / "flat"
    out_dir.mkdir(parents=True)
    deform_usd(Rig.load(teapot_rig), src, targets=SPOUT, output=out_dir / "scene.usda",
               flatten=True)
    stage = Usd.Stage.Open(str(out_dir / "scene.usda"))
    for prim, name, expected in [("/World/Looks/Tex", "inputs:file", src.parent / "tex" / "a.png"),
                                 ("/World/Part/Looks/Tex", "inputs:file",
                                  src.parent / "geo" / "tex" / "b.png")]:
        value = stage.GetPrimAtPath(prim).GetAttribute(name).Get()
        assert not os.path.isabs(value.path), value.path  # relative, from the output's folder
        assert Path(value.resolvedPath) == expected.resolve()
    absolute = stage.GetPrimAtPath("/World/Looks/Tex").GetAttribute("inputs:abs").Get()
    assert absolute.path == str(src.parent / "tex" / "c.png")  # authored absolute: kept


def test_override_layer_composes_from_any_working_folder(teapot_rig, tmp_path):
    """``neuralmls deform`` run from a folder unrelated to the output: no sublayer
    warning, and the written layer composes to the deformed points."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom
    src = _textured_stage(tmp_path / "assets" / "src")
    (tmp_path / "assets" / "out").mkdir()
    cwd = tmp_path / "somewhere" / "else"
    cwd.mkdir(parents=True)
    deformation = tmp_path / "spout.json"
    deformation.write_text('{"targets": {"spout_tip": [0.0, 0.22, -0.32]}}')
    out = tmp_path / "assets" / "out" / "scene_deformed.usda"
    proc = subprocess.run(
        [sys.executable, "-m", "neuralmls.cli", "deform", str(teapot_rig),
         os.path.relpath(src, cwd), "--deformation", os.path.relpath(deformation, cwd),
         "-o", os.path.relpath(out, cwd), "--json"],
        cwd=cwd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "Could not load sublayer" not in proc.stderr, proc.stderr
    assert "sublayer" not in proc.stderr.lower(), proc.stderr
    stage = Usd.Stage.Open(str(out))
    got = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Part")).GetPointsAttr().Get())
    rest = np.array([(-0.1, 0.05, -0.2), (0.1, 0.05, -0.2), (0.0, 0.2, 0.1)])
    expected = Rig.load(teapot_rig).deform(rest, SPOUT)
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_obj_mtllib_naming_other_files_is_not_copied(teapot_rig, tmp_path):
    """The OBJ is untrusted: only readable .mtl files are copied beside the output."""
    (tmp_path / "src").mkdir()
    (tmp_path / "secret.txt").write_text("not a material library\n")
    src = tmp_path / "src" / "m.obj"
    src.write_text("mtllib ../secret.txt\nmtllib absent.mtl\nv 0 0.1 0\nv 0.1 0.1 0\n"
                   "v 0 0.1 0.1\nf 1 2 3\n")
    (tmp_path / "out").mkdir()
    deform_obj(Rig.load(teapot_rig), src, SPOUT, tmp_path / "out" / "m.obj")
    text = (tmp_path / "out" / "m.obj").read_text()
    assert text.startswith("mtllib ../secret.txt\nmtllib absent.mtl\n")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["m.obj"]
