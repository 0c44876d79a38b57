"""Bench section: deformations through files, as users and batch jobs run them.

For each format (OBJ mesh, PLY and XYZ point clouds, a USD stage) the large asset is
written once, then ``neuralmls deform`` runs in a fresh process twice: cold (a new weight
cache: the network runs) and warm (the cache holds the weights; new targets). Each run
reports its wall time, the deform report's stages (read, weights, mls, write) and the
process's peak resident memory (VmHWM). The anchor, measured in the same run: Blender's
own import + export of the same file (C++ importers; ``bpy`` from Blender's Python, found
through ``NEURALMLS_BLENDER_PYTHON`` or ``.venv-blender``), else - for formats Blender has
no importer for, or without Blender - reading and writing the file's bytes. Ratios are
deform / anchor: below 1 is faster than the anchor.
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# A fresh process per deform: its VmHWM is that deform's peak, whatever ran before.
_DRIVER = """
import json, sys, time
start = time.perf_counter()
from neuralmls.cli import main
import io, contextlib
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    code = main(sys.argv[1:])
report = json.loads(buf.getvalue()) if code == 0 else None
peak = [ln.split()[1] for ln in open("/proc/self/status") if ln.startswith("VmHWM:")][0]
print(json.dumps({"code": code, "report": report, "peak_rss_mb": int(peak) / 1024,
                  "wall_s": time.perf_counter() - start}))
"""

# Blender's import + export of one file, timed around the two operators only.
_BLENDER = """
import sys, time
import bpy
path, out, kind = sys.argv[-3:]
bpy.ops.wm.read_factory_settings(use_empty=True)
ops = {"obj": (bpy.ops.wm.obj_import, bpy.ops.wm.obj_export),
       "ply": (bpy.ops.wm.ply_import, bpy.ops.wm.ply_export),
       "usd": (bpy.ops.wm.usd_import, bpy.ops.wm.usd_export)}[kind]
t0 = time.perf_counter()
ops[0](filepath=path)
t1 = time.perf_counter()
ops[1](filepath=out)
t2 = time.perf_counter()
print("NEURALMLS_BENCH", t1 - t0, t2 - t1)
"""

BLENDER_FORMATS = ("obj", "ply", "usd")


def blender_python():
    """Blender's Python (bpy importable), or None."""
    candidates = [os.environ.get("NEURALMLS_BLENDER_PYTHON"),
                  str(Path(__file__).resolve().parents[1] / ".venv-blender" / "bin" / "python"),
                  str(Path.cwd() / ".venv-blender" / "bin" / "python")]
    for c in candidates:
        if c and Path(c).is_file() and os.access(c, os.X_OK):
            return c
    return None


def write_assets(points, faces, folder, formats):
    """The large asset in each format: {name: path}. OBJ: v + f lines; PLY: a binary point
    cloud; XYZ: x y z lines; USD: a crate stage, one Mesh with faces and vertex normals."""
    folder = Path(folder)
    out = {}
    if "obj" in formats:
        from neuralmls.runtime.formats.obj import write_mesh
        out["obj"] = folder / "large.obj"
        write_mesh(out["obj"], points, faces, digits=7)
    if "ply" in formats:
        import trimesh
        out["ply"] = folder / "large.ply"
        trimesh.PointCloud(points).export(str(out["ply"]), encoding="binary")
    if "xyz" in formats:
        out["xyz"] = folder / "large.xyz"
        with open(out["xyz"], "w") as fh:
            np.savetxt(fh, points, fmt="%.7g")
    if "usd" in formats:
        out["usd"] = folder / "large.usdc"
        _write_stage(out["usd"], points, faces)
    return out


def _write_stage(path, points, faces):
    from pxr import Usd, UsdGeom, Vt
    import trimesh
    stage = Usd.Stage.CreateNew(str(path))
    mesh = UsdGeom.Mesh.Define(stage, "/World/large")
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(
        np.asarray(faces, np.int32).ravel()))
    normals = trimesh.Trimesh(points, faces, process=False).vertex_normals
    mesh.GetNormalsAttr().Set(Vt.Vec3fArray.FromNumpy(normals.astype(np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    stage.GetRootLayer().Save()


def run_deform(rig_path, asset, deformation, output, cache_dir):
    """One ``neuralmls deform`` in a fresh process: {wall_s, peak_rss_mb, stages, ...}."""
    argv = ["deform", str(rig_path), str(asset), "-d", str(deformation), "-o", str(output),
            "--cache-dir", str(cache_dir), "--json"]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _DRIVER, *argv], capture_output=True,
                          text=True, check=False)
    wall = time.perf_counter() - t0
    try:
        res = json.loads(proc.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1][:300]}
    if res["code"] != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1][:300]}
    rep = res["report"]
    return {"wall_s": wall, "peak_rss_mb": res["peak_rss_mb"],
            "stages": rep.get("stages"), "points": rep["points"]}


def blender_anchor(python, kind, asset, folder):
    """(import s, export s) of the file in Blender, or None when that fails."""
    out = Path(folder) / f"blender_out{Path(asset).suffix if kind != 'usd' else '.usdc'}"
    proc = subprocess.run([python, "-c", _BLENDER, "--", str(asset), str(out), kind],
                          capture_output=True, text=True, check=False, timeout=1800)
    for line in proc.stdout.splitlines():
        if line.startswith("NEURALMLS_BENCH"):
            _, imp, exp = line.split()
            return float(imp), float(exp)
    return None


def bytes_anchor(asset, folder):
    """Seconds to read the file's bytes and write them to a new file."""
    t0 = time.perf_counter()
    data = Path(asset).read_bytes()
    target = Path(folder) / ("bytes_copy" + Path(asset).suffix)
    with open(target, "wb") as fh:
        fh.write(data)
        fh.flush()
    return time.perf_counter() - t0


def bench_files(rig_path, points, faces, folder, console=None, log=None,
                formats=("obj", "ply", "xyz", "usd"), anchor="auto"):
    """Run the section; returns {format: figures} (see the module docstring).

    anchor : "auto" (Blender where it reads the format, else bytes), "bytes", "blender"
    """
    from neuralmls.runtime import Rig
    rig = Rig.load(rig_path, cache=False)
    rng = np.random.default_rng(7)
    scale = float(np.linalg.norm(np.ptp(rig.control_points, axis=0))) or 1.0
    folder = Path(folder)
    deformations = []
    for name in ("cold", "warm"):  # different targets: a warm run reuses weights only
        q = rig.control_points + rng.normal(scale=0.02 * scale, size=rig.control_points.shape)
        path = folder / f"targets_{name}.json"
        path.write_text(json.dumps({"deformations": [{"name": name, "targets": q.tolist()}]}))
        deformations.append(path)
    assets = write_assets(points, faces, folder, formats)
    python = blender_python() if anchor in ("auto", "blender") else None
    results = {}
    for kind, asset in assets.items():
        cache = folder / f"cache_{kind}"
        out_suffix = ".usdc" if kind == "usd" else Path(asset).suffix
        cold = run_deform(rig_path, asset, deformations[0], folder / f"cold{out_suffix}", cache)
        warm = run_deform(rig_path, asset, deformations[1], folder / f"warm{out_suffix}", cache)
        entry = {"file": asset.name, "bytes": asset.stat().st_size, "cold": cold, "warm": warm}
        timed = python is not None and kind in BLENDER_FORMATS and blender_anchor(
            python, kind, asset, folder)
        if timed:
            entry["anchor"] = {"kind": "blender import + export", "import_s": timed[0],
                               "export_s": timed[1], "s": timed[0] + timed[1]}
        else:
            entry["anchor"] = {"kind": "read + write of the bytes",
                               "s": bytes_anchor(asset, folder)}
        base = entry["anchor"]["s"]
        for run in ("cold", "warm"):
            if "wall_s" in entry[run] and base > 0:
                entry[f"{run}_ratio"] = entry[run]["wall_s"] / base
        results[kind] = entry
        if log is not None:
            log(console, _line(kind, entry))
    return results


def _line(kind, e):
    def run(r):
        if "error" in r:
            return f"failed ({r['error']})"
        st = r.get("stages") or {}
        parts = ", ".join(f"{k} {v:.2f}" for k, v in st.items())
        return f"{r['wall_s']:.2f} s ({parts}; peak {r['peak_rss_mb']:.0f} MB)"
    a = e["anchor"]
    ratios = ", ".join(f"{k} {e[f'{k}_ratio']:.2f}x" for k in ("cold", "warm") if f"{k}_ratio" in e)
    return (f"   {kind} {e['file']} ({e['bytes'] / 2**20:.0f} MiB): cold {run(e['cold'])}; warm "
            f"{run(e['warm'])}; {a['kind']} {a['s']:.2f} s -> {ratios}")
