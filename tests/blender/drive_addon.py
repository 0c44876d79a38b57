"""Run inside Blender's Python (bpy): install the built extension and drive the add-on.

    python drive_addon.py -- EXTENSION_ZIP RIG OBJ OUT_DIR CONTROL_POINTS NEURALMLS STAGE STAGE_RIG

Writes OUT_DIR/result.json and OUT_DIR/arrays.npz for tests/test_blender_addon.py to check
against the runtime and the CLI in the project's own environment.
"""

import json
import sys
import time
from pathlib import Path

import bpy
import numpy as np

ZIP, RIG, OBJ, OUT, CPS, NEURALMLS, STAGE, STAGE_RIG = sys.argv[sys.argv.index("--") + 1:]
OUT = Path(OUT)
ADDON = "bl_ext.user_default.neuralmls_blender"
result, arrays = {}, {}


def points(obj):
    co = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def world_points(obj):
    m = np.array(obj.matrix_world, dtype=np.float64)
    return points(obj) @ m[:3, :3].T + m[:3, 3]


def our_handlers():
    return [f"{name}:{fn.__module__}" for name in ("depsgraph_update_post", "frame_change_post")
            for fn in getattr(bpy.app.handlers, name) if "neuralmls" in fn.__module__]


bpy.ops.wm.read_factory_settings(use_empty=True)
result["install"] = sorted(bpy.ops.extensions.package_install_files(
    filepath=ZIP, repo="user_default", enable_on_install=True))
result["addon_enabled"] = "bl_ext.user_default.neuralmls_blender" in bpy.context.preferences.addons
result["handlers_registered"] = our_handlers()

bpy.ops.wm.obj_import(filepath=OBJ, forward_axis="Y", up_axis="Z")
teapot = bpy.context.selected_objects[0]
bpy.context.view_layer.objects.active = teapot
arrays["imported"] = points(teapot)

t0 = time.perf_counter()
result["bind"] = sorted(bpy.ops.neuralmls.bind(filepath=RIG))
result["bind_seconds"] = time.perf_counter() - t0
result["engine_note"] = teapot.neuralmls.engine_note
result["heavy_modules"] = sorted(m for m in ("pxr", "numba", "torch", "trimesh", "onnx")
                                 if m in sys.modules)
import neuralmls.runtime  # noqa: E402  (the bundled wheel, installed by Blender)
result["runtime_file"] = neuralmls.runtime.__file__
result["temperature"] = teapot.neuralmls.temperature
empties = {c["neuralmls_cp"]: c for c in teapot.children if "neuralmls_cp" in c}
result["empties"] = sorted(empties)
result["empty_collections"] = sorted({c.name for e in empties.values() for c in e.users_collection})
arrays["empty_rest"] = np.array([tuple(empties[n].matrix_world.translation)
                                 for n in result["empties"]])
arrays["bound"] = points(teapot)

# move one empty in the viewport's way: a property change, then a depsgraph update
move = {"spout_tip": (0.0, 0.08, 0.05), "lid_knob": (0.03, 0.0, 0.06)}
for name, delta in move.items():
    empties[name].location = tuple(np.add(empties[name].location, delta))
t0 = time.perf_counter()
bpy.context.view_layer.update()
result["live_update_seconds"] = time.perf_counter() - t0
arrays["moved"] = points(teapot)
result["targets_moved"] = {n: list(empties[n].location) for n in result["empties"]}
bpy.ops.neuralmls.save_deformation(filepath=str(OUT / "pose.json"))

teapot.neuralmls.temperature = 0.5  # softmax only
arrays["moved_t05"] = points(teapot)
teapot.neuralmls.mode = "similarity"
arrays["moved_t05_similarity"] = points(teapot)
teapot.neuralmls.mode = "rigid"
teapot.neuralmls.temperature = result["temperature"]
arrays["moved_again"] = points(teapot)

# moving the object moves the rig: mesh data (rig space) unchanged, empties follow
teapot.location = (1.0, 2.0, 3.0)
bpy.context.view_layer.update()
arrays["after_object_move"] = points(teapot)
arrays["empty_world_after_object_move"] = np.array(
    [tuple(empties[n].matrix_world.translation) for n in result["empties"]])

# two keyed frames: the moved pose at 1, a second pose at 12
scene = bpy.context.scene
for e in empties.values():
    e.keyframe_insert("location", frame=1)
empties["handle_top"].location = tuple(np.add(empties["handle_top"].location, (0.0, 0.05, 0.06)))
empties["spout_tip"].location = tuple(np.add(empties["spout_tip"].location, (0.0, -0.1, 0.0)))
for e in empties.values():
    e.keyframe_insert("location", frame=12)
scene.frame_set(12)
arrays["frame12"] = points(teapot)
scene.frame_set(1)
arrays["frame1"] = points(teapot)
scene.frame_set(12)
arrays["frame12_again"] = points(teapot)
bpy.ops.neuralmls.save_deformation(filepath=str(OUT / "anim.json"), keyed=True)

# load: pose the empties from the single-pose file (keys stay, so clear them first)
for e in empties.values():
    e.animation_data_clear()
bpy.ops.neuralmls.reset()
arrays["reset"] = points(teapot)
bpy.ops.neuralmls.load_deformation(filepath=str(OUT / "pose.json"))
arrays["loaded"] = points(teapot)

# apply as a shape key
bpy.ops.neuralmls.apply()
keys = teapot.data.shape_keys.key_blocks
result["shape_keys"] = [k.name for k in keys]
for k in keys:
    co = np.empty(len(k.data) * 3, dtype=np.float32)
    k.data.foreach_get("co", co)
    arrays["key_" + k.name.replace(" ", "_")] = co.reshape(-1, 3).astype(np.float64)
result["live_after_apply"] = teapot.neuralmls.live

# a mesh that is not the rig's asset: bound anyway, with a warning
bpy.ops.mesh.primitive_uv_sphere_add(radius=0.2)
sphere = bpy.context.active_object
result["sphere_bind"] = sorted(bpy.ops.neuralmls.bind(filepath=RIG))

# a rig trained on a USD stage: bound to the stage's imported meshes, in world space
stage_names_before = {o.name for o in bpy.data.objects}
bpy.ops.wm.usd_import(filepath=STAGE)
stage_meshes = sorted((o for o in bpy.data.objects
                       if o.name not in stage_names_before and o.type == "MESH"), key=lambda o: o.name)
bpy.ops.object.select_all(action="DESELECT")
for o in stage_meshes:
    o.select_set(True)
bpy.context.view_layer.objects.active = stage_meshes[0]
arrays["stage_rest_world"] = np.concatenate([world_points(o) for o in stage_meshes])
result["stage_bind"] = sorted(bpy.ops.neuralmls.bind(filepath=STAGE_RIG))
holder = stage_meshes[0].neuralmls.holder
result["stage_holder"] = holder.name if holder else None
result["stage_members"] = sorted(o.name for o in stage_meshes if o.neuralmls.holder == holder)
result["stage_meshes"] = [o.name for o in stage_meshes]
arrays["stage_conversion"] = np.array(holder.matrix_world)
stage_empties = {c["neuralmls_cp"]: c for c in holder.children if "neuralmls_cp" in c}
result["stage_empties"] = sorted(stage_empties)
arrays["stage_bound_world"] = np.concatenate([world_points(o) for o in stage_meshes])
stage_empties["roof"].location = tuple(np.add(stage_empties["roof"].location, (0.0, 40.0, 0.0)))
stage_empties["wheel_fl"].location = tuple(np.add(stage_empties["wheel_fl"].location, (25.0, 0, 0)))
bpy.context.view_layer.update()
arrays["stage_moved_world"] = np.concatenate([world_points(o) for o in stage_meshes])
bpy.context.view_layer.objects.active = holder
bpy.ops.neuralmls.save_deformation(filepath=str(OUT / "stage_pose.json"))
bpy.context.view_layer.objects.active = stage_empties["roof"]  # a control empty selects its rig
bpy.ops.neuralmls.apply()
result["stage_shape_keys"] = sorted({k.name for o in stage_meshes for k in o.data.shape_keys.key_blocks})

# Train: the configured neuralmls executable in a subprocess, polled by a timer; then bound
import importlib  # noqa: E402
addon = importlib.import_module(ADDON)
bpy.ops.wm.obj_import(filepath=OBJ, forward_axis="Y", up_axis="Z")
fresh = bpy.context.selected_objects[0]
bpy.context.view_layer.objects.active = fresh
fresh.neuralmls.train_control_points = CPS
fresh.neuralmls.train_output = str(OUT / "trained.rig")
fresh.neuralmls.train_steps = 25
try:  # an operator's ERROR report is an exception in background mode
    bpy.ops.neuralmls.train()
    result["train_without_executable"] = "ran"
except RuntimeError as exc:
    result["train_without_executable"] = str(exc)
bpy.context.preferences.addons[ADDON].preferences.executable = NEURALMLS
result["train"] = sorted(bpy.ops.neuralmls.train())
result["train_state_after_operator"] = addon.STATE.train_job.state  # the UI is not blocked
result["train_timer_registered"] = bpy.app.timers.is_registered(addon.train_tick)
progress, job = [], addon.STATE.train_job
while True:  # bpy as a module runs no event loop: call the timer as Blender would
    if job.step is not None:
        progress.append([job.step, job.total])
    if addon.train_tick() is None:
        break
    time.sleep(0.1)
result["train_progress"] = progress + [[job.step, job.total]]
result["train_final_state"] = job.state
result["train_message"] = addon.STATE.train_last
result["train_bound"] = [fresh.neuralmls.bound, bpy.path.abspath(fresh.neuralmls.rig_path)]
result["train_empties"] = sorted(c["neuralmls_cp"] for c in fresh.children if "neuralmls_cp" in c)
fresh.neuralmls.train_output = str(OUT / "cancelled.rig")
fresh.neuralmls.train_steps = 100000
bpy.ops.neuralmls.train()
while addon.STATE.train_job is not None and addon.STATE.train_job.step is None:
    addon.STATE.train_job.poll()
    time.sleep(0.05)
result["train_cancel"] = sorted(bpy.ops.neuralmls.train_cancel())
result["train_cancel_message"] = addon.STATE.train_last
result["train_cancelled_output_exists"] = (OUT / "cancelled.rig").exists()
fresh.neuralmls.train_control_points = str(OUT / "missing.json")
fresh.neuralmls.train_steps = 5
bpy.ops.neuralmls.train()
while addon.train_tick() is not None:
    time.sleep(0.1)
result["train_error_message"] = addon.STATE.train_last

bpy.ops.preferences.addon_disable(module=ADDON)
result["handlers_after_disable"] = our_handlers()
result["timer_after_disable"] = bpy.app.timers.is_registered(addon.train_tick)
result["object_property_after_disable"] = hasattr(bpy.types.Object, "neuralmls")
np.savez(OUT / "arrays.npz", **arrays)
(OUT / "result.json").write_text(json.dumps(result, indent=1))
print("drive_addon: done")
