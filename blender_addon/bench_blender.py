"""Benchmark the add-on inside Blender on a subdivided teapot (~128k vertices).

    .venv-blender/bin/python blender_addon/bench_blender.py -- EXTENSION_ZIP RIG OBJ [CUTS]

Prints bind time (with the engine probe), the full-mesh first-weights time of each
engine, and the live update (move one empty -> mesh written) split into MLS and write-back.
Set BLENDER_USER_RESOURCES to a scratch folder so the extension installs there.
"""

import sys
import time

import bpy
import bmesh  # noqa: I001  (bmesh is importable only after bpy)
import numpy as np

args = sys.argv[sys.argv.index("--") + 1:]
ZIP, RIG, OBJ = args[:3]
CUTS = int(args[3]) if len(args) > 3 else 9

bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=ZIP, repo="user_default", enable_on_install=True)
bpy.ops.wm.obj_import(filepath=OBJ, forward_axis="Y", up_axis="Z")
obj = bpy.context.selected_objects[0]
bpy.context.view_layer.objects.active = obj
bm = bmesh.new()
bm.from_mesh(obj.data)
bmesh.ops.subdivide_edges(bm, edges=bm.edges[:], cuts=CUTS, use_grid_fill=True)
bm.to_mesh(obj.data)
bm.free()
n = len(obj.data.vertices)
print(f"vertices: {n}  numpy {np.__version__}")

t0 = time.perf_counter()
bpy.ops.neuralmls.bind(filepath=RIG)
print(f"bind (probe + first weights + empties): {time.perf_counter() - t0:.2f} s; "
      f"engine: {obj.neuralmls.engine_note}")
binding = sys.modules[type(obj.neuralmls).__module__].get_binding(obj)
print(f"  of which the full-mesh weights at bind: {binding.logits_seconds:.2f} s")

from neuralmls.runtime import Rig  # noqa: E402  (the extension's bundled wheel)

co = np.empty(n * 3, dtype=np.float32)
obj.data.vertices.foreach_get("co", co)
rest = co.reshape(-1, 3).astype(np.float64)
for engine in ("onnxruntime", "piecewise"):
    rig = Rig.load(RIG, engine=engine, cache=False)
    t0 = time.perf_counter()
    rig.logits(rest)
    print(f"first weights, {engine}: {time.perf_counter() - t0:.2f} s")

mod = sys.modules[type(obj.neuralmls).__module__]
empty = next(c for c in obj.children if c.get("neuralmls_cp") == "spout_tip")
b = mod.get_binding(obj)
live, mls_only, write = [], [], []
for _ in range(6):
    empty.location.z += 0.01
    t0 = time.perf_counter()
    bpy.context.view_layer.update()
    live.append(time.perf_counter() - t0)
    q = mod.targets_from_empties(obj, b)
    t0 = time.perf_counter()
    out = b.deform(q, obj.neuralmls.temperature, obj.neuralmls.mode)
    mls_only.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    mod._set_mesh_points(obj.data, out)
    write.append(time.perf_counter() - t0)
med = lambda xs: 1e3 * float(np.median(xs[1:]))  # noqa: E731  (the first is warm-up)
print(f"live update (move one empty -> mesh written), median of 5: {med(live):.0f} ms "
      f"(MLS {med(mls_only):.0f} ms, write-back {med(write):.0f} ms)")
t0 = time.perf_counter()
obj.neuralmls.temperature = 0.5
print(f"temperature change (softmax + MLS + write): {1e3 * (time.perf_counter() - t0):.0f} ms")
