"""Benchmark the add-on inside Blender on a subdivided teapot (124,082 vertices).

    .venv-blender/bin/python blender_addon/bench_blender.py -- EXTENSION_ZIP RIG OBJ [CUTS]

Prints the runtime's import time in a fresh Blender Python (``import bpy`` first, as in
Blender), the bind time (the first bind of the session: runtime import, rig load, engine
checks and measurement, the whole mesh's weights, the empties, the first deform), the
full-mesh first-weights time of each engine, and the live update (move one empty -> mesh
written) split into MLS and write-back. Set BLENDER_USER_RESOURCES to a scratch folder so
the extension installs there.
"""

import os
import subprocess
import sys
import time

import bpy
import bmesh  # noqa: I001  (bmesh is importable only after bpy)
import numpy as np

args = sys.argv[sys.argv.index("--") + 1:]
ZIP, RIG, OBJ = args[:3]
CUTS = int(args[3]) if len(args) > 3 else 9
IMPORT_CODE = """
import time
import bpy
t0 = time.perf_counter()
import neuralmls.runtime
t1 = time.perf_counter()
from neuralmls.runtime import Rig, mls
t2 = time.perf_counter()
import onnxruntime
t3 = time.perf_counter()
print(f"{(t1 - t0) * 1e3:.0f} {(t2 - t0) * 1e3:.0f} {(t3 - t2) * 1e3:.0f}")
"""


def import_times(repeat=5):
    """Best of ``repeat`` fresh processes: (import neuralmls.runtime, + Rig and mls,
    then onnxruntime) in ms."""
    site = os.path.dirname(os.path.dirname(sys.modules["neuralmls"].__file__))  # the wheel's
    env = dict(os.environ, PYTHONPATH=site)
    runs = []
    for _ in range(repeat):
        # "-P": the working folder is not put on sys.path (run from a checkout, its own
        # neuralmls/ folder would shadow the bundled wheel's package)
        out = subprocess.run([sys.executable, "-P", "-c", IMPORT_CODE], env=env,
                             capture_output=True, text=True, check=True).stdout.split()
        runs.append([float(v) for v in out[-3:]])
    return np.min(runs, axis=0)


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
mod = sys.modules[type(obj.neuralmls).__module__.rsplit(".", 1)[0] + ".live"]  # the live binding
print(f"runtime imported before bind: {'neuralmls.runtime' in sys.modules}")

t0 = time.perf_counter()
bpy.ops.neuralmls.bind(filepath=RIG)
print(f"bind (first in the session: imports, rig load, engine check + measurement, weights, "
      f"empties, first deform): {time.perf_counter() - t0:.2f} s; engine: {obj.neuralmls.engine_note}")
b = mod.get_binding(obj).binding
print(f"  of which the full-mesh weights: {b.logits_seconds:.2f} s")
t0 = time.perf_counter()
bpy.ops.neuralmls.bind(filepath=RIG)
print(f"bind again (runtime imported): {time.perf_counter() - t0:.2f} s")

ms = import_times()
print(f"import in a fresh Blender Python (best of 5): neuralmls.runtime {ms[0]:.0f} ms, "
      f"+ Rig and mls {ms[1]:.0f} ms; onnxruntime (at the first rig load) {ms[2]:.0f} ms")

from neuralmls.runtime import Rig  # noqa: E402  (the extension's bundled wheel)

rest = b.rest
for engine in ("onnxruntime", "piecewise"):
    rig = Rig.load(RIG, engine=engine, cache=False)
    t0 = time.perf_counter()
    rig.logits(rest)
    print(f"first weights, {engine}: {time.perf_counter() - t0:.2f} s")

empty = next(c for c in obj.children if c.get("neuralmls_cp") == "spout_tip")
bound = mod.get_binding(obj)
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
    mod.set_mesh_points(obj.data, out, bound.pieces[0][3])
    write.append(time.perf_counter() - t0)
med = lambda xs: 1e3 * float(np.median(xs[1:]))  # noqa: E731  (the first is warm-up)
print(f"live update (move one empty -> mesh written), median of 5: {med(live):.0f} ms "
      f"(MLS {med(mls_only):.0f} ms, write-back {med(write):.0f} ms)")
t0 = time.perf_counter()
obj.neuralmls.temperature = 0.5
print(f"temperature change (softmax + MLS prepared + write): "
      f"{1e3 * (time.perf_counter() - t0):.0f} ms")
