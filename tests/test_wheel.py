"""The wheel holds the whole package, and installed without torch it deforms every format.

The package list in pyproject.toml ([tool.setuptools] packages) is written by hand, so a
new subpackage could be left out of the wheel while every other test, run on the
editable install, still passes. This test builds the wheel from a copy of the sources
(pip, the project's setuptools, nothing downloaded), checks that every package folder
and file of the source tree is in it, installs it into a fresh venv, and deforms one
file of each format (OBJ, PLY, .xyz, USD, glTF, glb, STL and OFF) with the installed ``neuralmls``
command and a rig trained in this session.

The fresh venv gets no dependencies from an index: it sees exactly the runtime
requirements of the project (``[project] dependencies`` and what they require, resolved
in this environment) through a folder of links to their installed files. So torch,
onnx, numba and the other extras are absent there, and so is the editable install of
the sources.
"""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 300


def _pyproject():
    tomllib = pytest.importorskip("tomllib", reason="reading pyproject.toml needs Python 3.11+")
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _run(argv, **kw):
    proc = subprocess.run([str(a) for a in argv], capture_output=True, text=True,
                          timeout=TIMEOUT, **kw)
    assert proc.returncode == 0, f"{argv[:4]}: {proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """Path of the wheel built from a copy of the sources (no build isolation: the
    project's own setuptools; skip only where pip or setuptools is missing)."""
    import importlib.util
    for tool in ("pip", "setuptools"):  # looked up, not imported (setuptools patches distutils)
        if importlib.util.find_spec(tool) is None:
            pytest.skip(f"building the wheel needs {tool}, which is not installed")
    project = _pyproject()
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for folder in set(project["tool"]["setuptools"]["package-dir"].values()):
        shutil.copytree(ROOT / folder, src / folder, ignore=ignore)
    for name in ("pyproject.toml", project["project"]["readme"]):
        shutil.copy(ROOT / name, src / name)
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
          "--disable-pip-version-check", "-q", "-w", tmp / "dist", src])
    wheels = list((tmp / "dist").glob("neuralmls-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def _source_files():
    """{installed path (neuralmls/runtime/formats/obj.py, ...): source file} of every
    file under the package folders of pyproject.toml's package-dir (no caches)."""
    mapping = _pyproject()["tool"]["setuptools"]["package-dir"]
    out = {}
    for package, folder in mapping.items():
        base = ROOT / folder
        for path in base.rglob("*"):
            rel = path.relative_to(base)
            if path.is_file() and "__pycache__" not in rel.parts and path.suffix != ".pyc":
                out[str(Path(*package.split("."), rel))] = path
    return out


def test_wheel_holds_every_subpackage_and_file_of_the_source_tree(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    sources = _source_files()
    source_packages = {str(Path(p).parent) for p in sources if p.endswith(".py")}
    wheel_packages = {str(Path(n).parent) for n in names if n.endswith(".py")}
    assert not source_packages - wheel_packages, (
        f"subpackages missing from the wheel (add them to [tool.setuptools] packages in "
        f"pyproject.toml): {sorted(source_packages - wheel_packages)}")
    missing = sorted(p for p in sources if p not in names)
    assert not missing, f"source files missing from the wheel (package data?): {missing}"
    assert "neuralmls/data/teapot/model.obj" in names  # the demo's asset comes along


def _requirements_closure():
    """The installed distributions the runtime needs: [project] dependencies and what
    they require (markers evaluated here, no extras)."""
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    todo = [Requirement(r) for r in _pyproject()["project"]["dependencies"]]
    seen = {}
    while todo:
        req = todo.pop()
        if req.marker is not None and not req.marker.evaluate({"extra": ""}):
            continue
        name = canonicalize_name(req.name)
        if name in seen:
            continue
        seen[name] = dist = metadata.distribution(req.name)
        todo.extend(Requirement(r) for r in dist.requires or [])
    return seen


def _link_dependencies(folder):
    """A folder of links to the top-level files of the runtime's dependencies, as this
    environment installed them (nothing else: no torch, no editable neuralmls)."""
    pytest.importorskip("packaging", reason="resolving the dependencies needs packaging")
    folder.mkdir()
    dists = _requirements_closure()
    for dist in dists.values():  # packages, modules, bundled libraries and metadata
        for f in dist.files or []:
            top = f.parts[0]
            if top in ("..", "__pycache__") or top.endswith(".pth"):  # scripts, start-up hooks
                continue
            target = Path(dist.locate_file(top))
            if not (folder / top).exists() and target.exists():
                (folder / top).symlink_to(target)
    return sorted(dists)


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory):
    """(venv bin folder, env) of a fresh venv with the wheel installed and only the
    runtime's dependencies importable."""
    tmp = tmp_path_factory.mktemp("venv")
    venv = tmp / "v"
    _run([sys.executable, "-m", "venv", "--without-pip", venv])
    py = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index",
          "--disable-pip-version-check", "-q", wheel])
    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"])
                .stdout.strip())
    deps = _link_dependencies(tmp / "deps")
    (site / "neuralmls_test_deps.pth").write_text(str(tmp / "deps") + "\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "NEURALMLS_NO_NUMBA")}
    env["HOME"] = str(tmp)  # its own weight cache
    probe = _run([py, "-c", """if True:
        import importlib.util, json, neuralmls, neuralmls.runtime
        print(json.dumps({"file": neuralmls.__file__,
                          "absent": [m for m in ("torch", "onnx", "numba", "pyvista", "yaml")
                                     if importlib.util.find_spec(m) is None]}))"""],
                 env=env, cwd=tmp)
    found = json.loads(probe.stdout.strip().splitlines()[-1])
    assert found["file"].startswith(str(site)), found  # the wheel's copy, not the sources
    assert found["absent"] == ["torch", "onnx", "numba", "pyvista", "yaml"], found
    assert "numpy" in deps and "onnxruntime" in deps and "usd-core" in deps
    return venv / "bin", env


def _assets(folder, teapot_paths):
    """The teapot as OBJ, binary PLY, .xyz, USD (usda), glTF (+ .bin), glb, binary STL and
    OFF."""
    trimesh = pytest.importorskip("trimesh")
    pxr = pytest.importorskip("pxr")
    pygltflib = pytest.importorskip("pygltflib")
    from neuralmls.runtime.formats import open_asset
    folder.mkdir()
    obj = folder / "teapot.obj"
    shutil.copy(teapot_paths[0], obj)
    teapot = open_asset(obj)
    v, faces = teapot.points, teapot.triangles()
    mesh = trimesh.Trimesh(v, faces, process=False)
    (folder / "teapot.ply").write_bytes(mesh.export(file_type="ply", encoding="binary"))
    (folder / "teapot.xyz").write_text("".join(f"{a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v))
    from pxr import Usd, UsdGeom, Vt
    stage = Usd.Stage.CreateNew(str(folder / "teapot.usda"))
    UsdGeom.Xform.Define(stage, "/World")
    usd_mesh = UsdGeom.Mesh.Define(stage, "/World/Teapot")
    usd_mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
    usd_mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    usd_mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.astype(np.int32).ravel()))
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    stage.Save()
    del pxr
    glb = folder / "teapot.glb"
    glb.write_bytes(mesh.export(file_type="glb"))
    gltf = pygltflib.GLTF2().load(str(glb))  # the same scene, its buffer in teapot.bin
    (folder / "teapot.bin").write_bytes(gltf.binary_blob())
    gltf.buffers[0].uri = "teapot.bin"
    (folder / "teapot.gltf").write_text(gltf.to_json())
    (folder / "teapot.stl").write_bytes(trimesh.exchange.stl.export_stl(mesh))  # binary
    (folder / "teapot.off").write_text(trimesh.exchange.off.export_off(mesh))
    return [folder / f"teapot.{ext}" for ext in ("obj", "ply", "xyz", "usda", "gltf", "glb",
                                                 "stl", "off")]


def test_installed_wheel_deforms_every_format_without_torch(installed, teapot_rig, teapot_paths,
                                                            tmp_path):
    from neuralmls.runtime.formats import open_asset
    bin_dir, env = installed
    work = tmp_path / "work"
    assets = _assets(work, teapot_paths)
    shutil.copy(teapot_paths[1], work / "cp.json")
    version = _run([bin_dir / "neuralmls", "--version", "--verbose"], env=env, cwd=work).stdout
    assert "torch not installed" in version and "numba not installed" in version, version
    for asset in assets:
        out = work / f"out_{asset.stem}{asset.suffix}"
        proc = _run([bin_dir / "neuralmls", "deform", teapot_rig, asset.name, "-d",
                     "cp.json:long_spout", "-o", out.name, "--json"], env=env, cwd=work)
        report = json.loads(proc.stdout)
        assert report["deformation"] == "long_spout" and out.exists(), proc.stdout
        before, after = open_asset(asset).points, open_asset(out).points
        # an STL holds each triangle's corners (no shared vertices)
        n = 3 * len(open_asset(assets[0]).triangles()) if asset.suffix == ".stl" else 1286
        assert before.shape == after.shape == (n, 3), (asset.name, after.shape)
        assert np.abs(after - before).max() > 1e-2, asset.name  # the spout moved
    rc = subprocess.run([bin_dir / "neuralmls", "train", "teapot.obj", "-c", "cp.json", "-o",
                         "x.rig"], capture_output=True, text=True, env=env, cwd=work,
                        timeout=TIMEOUT)
    assert rc.returncode == 8 and "'train' extra" in rc.stderr  # torch absent: said so
