"""Training from Blender: the configured ``neuralmls train`` in a subprocess
(:mod:`.train_job`), polled by a timer, its rig bound when it is done."""

import shutil
import tempfile
from pathlib import Path

import bpy
import numpy as np

from .binding import write_obj
from .live import active_mesh, mesh_points, rest_points
from .operators import bind_rig
from .properties import preferences
from .state import STATE, TRAIN_POLL_S
from .train_job import TrainJob


def _scratch_asset(ob):
    """Export the mesh at rest (its local coordinates: the rig's space) to a scratch OBJ."""
    mesh = ob.data
    rest = rest_points(ob)
    rest = mesh_points(mesh) if rest is None else rest
    sizes = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("loop_total", sizes)
    corners = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", corners)
    folder = Path(tempfile.mkdtemp(prefix="neuralmls_train_"))
    path = folder / (bpy.path.clean_name(ob.name) + ".obj")
    write_obj(path, rest, sizes, corners)
    return folder, path


def _train_output(ob):
    s = ob.neuralmls
    if s.train_output:
        return Path(bpy.path.abspath(s.train_output))
    name = bpy.path.clean_name(ob.name) + ".rig"
    if bpy.data.filepath:
        return Path(bpy.path.abspath("//")) / name
    return Path(tempfile.gettempdir()) / name


def _redraw():
    wm = bpy.context.window_manager
    for window in getattr(wm, "windows", ()):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def _status(text):
    workspace = getattr(bpy.context, "workspace", None)
    if workspace is not None:
        workspace.status_text_set(text)


def train_tick():
    """Timer: poll the training run, show its progress; bind its rig when it is done.

    returns : seconds to the next poll, or None when the run has ended
    """
    job = STATE.train_job
    if job is None:
        return None
    state = job.poll()
    STATE.train_last = job.message
    _redraw()
    if state == "running":
        _status(f"NeuralMLS: {job.message} (cancel in the NeuralMLS panel)")
        return TRAIN_POLL_S
    _status(None)
    STATE.train_job = None
    if STATE.train_scratch is not None:
        shutil.rmtree(STATE.train_scratch, ignore_errors=True)
        STATE.train_scratch = None
    if state == "done":
        names = STATE.train_objects
        active = bpy.data.objects.get(names[0]) if names else None
        if active is None:
            STATE.train_last = f"{job.message}; the mesh is gone, bind {job.output} by hand"
            return None
        notes = []
        holder = bind_rig(bpy.context, job.output, active,
                          [bpy.data.objects[n] for n in names if n in bpy.data.objects],
                          lambda level, text: notes.append((level, text)))
        errors = [t for lvl, t in notes if lvl == "ERROR"]
        STATE.train_last = (f"trained and bound {job.output}" if holder is not None
                            else f"trained {job.output}, but binding failed: {errors[0]}")
        print(f"NeuralMLS: {STATE.train_last}")
    else:
        print(f"NeuralMLS: {job.message}")
    return None


class NEURALMLS_OT_train(bpy.types.Operator):
    """Train a rig for the active mesh with the configured 'neuralmls train' (in the
    background), then bind it"""

    bl_idname = "neuralmls.train"
    bl_label = "Train Rig"

    @classmethod
    def poll(cls, context):
        return active_mesh(context) is not None and STATE.train_job is None

    def execute(self, context):
        prefs = preferences(context)
        exe = bpy.path.abspath(prefs.executable) if prefs is not None and prefs.executable else ""
        if not exe:
            self.report({"ERROR"}, "no neuralmls executable set: Edit > Preferences > Add-ons > "
                                   "NeuralMLS (or train outside Blender, see the panel)")
            return {"CANCELLED"}
        ob = active_mesh(context)
        s = ob.neuralmls
        cps = bpy.path.abspath(s.train_control_points) if s.train_control_points else ""
        if not cps:
            self.report({"ERROR"}, f"{ob.name}: set the control-point JSON to train with")
            return {"CANCELLED"}
        scratch = None
        if s.train_asset:
            asset = bpy.path.abspath(s.train_asset)
        else:
            scratch, asset = _scratch_asset(ob)
        output = _train_output(ob)
        job = TrainJob(exe, asset, cps, output, s.train_steps)
        if job.poll() == "failed":
            if scratch is not None:
                shutil.rmtree(scratch, ignore_errors=True)
            self.report({"ERROR"}, job.message)
            return {"CANCELLED"}
        selected = [o.name for o in context.selected_objects if o.type == "MESH" and o != ob]
        STATE.train_job, STATE.train_objects = job, (ob.name, *selected)
        STATE.train_scratch, STATE.train_last = scratch, job.message
        if not bpy.app.timers.is_registered(train_tick):
            bpy.app.timers.register(train_tick, first_interval=TRAIN_POLL_S)
        self.report({"INFO"}, f"training {output.name} in the background")
        return {"FINISHED"}


class NEURALMLS_OT_train_cancel(bpy.types.Operator):
    """Stop the running training (nothing is written)"""

    bl_idname = "neuralmls.train_cancel"
    bl_label = "Cancel Training"

    @classmethod
    def poll(cls, context):
        return STATE.train_job is not None

    def execute(self, context):
        STATE.train_job.cancel()
        train_tick()
        self.report({"INFO"}, "training cancelled")
        return {"FINISHED"}


def draw_training(layout, context, ob):
    box = layout.box()
    prefs = preferences(context)
    job = STATE.train_job
    if prefs is None or not prefs.executable:
        box.label(text="Training runs outside Blender (torch):")
        box.label(text="neuralmls train model.obj \\")
        box.label(text="  --control-points cp.json -o model.rig")
        box.label(text="(export the mesh with Forward Y, Up Z), or set the")
        box.label(text="neuralmls executable in the add-on preferences")
        return
    if job is not None:
        box.label(text=job.message, icon="TIME")
        if job.fraction is not None:
            box.progress(factor=job.fraction, text=f"{job.step}/{job.total} steps")
        box.operator(NEURALMLS_OT_train_cancel.bl_idname, icon="CANCEL")
        return
    if ob is not None:
        s = ob.neuralmls
        box.prop(s, "train_control_points")
        box.prop(s, "train_asset")
        box.prop(s, "train_output")
        box.prop(s, "train_steps")
        box.operator(NEURALMLS_OT_train.bl_idname, icon="PLAY")
    if STATE.train_last:
        box.label(text=STATE.train_last)
