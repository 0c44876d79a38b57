"""The operators: bind a rig, reset the pose, save and load deformations, apply the pose
as a shape key."""

import json
import time
from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper
from mathutils import Matrix

from .binding import Binding, apply_matrix, stage_conversion, stage_warnings
from .live import (Bound, active_holder, active_mesh, bound_mesh, control_empties, get_binding,
                   holder_rest, members, mesh_points, rest_points, set_mesh_points,
                   targets_from_empties, update_object)
from .state import CP_PROP, MATRIX_PROP, MODES, REST_ATTRIBUTE, STATE


def keyed_frames(obj):
    """Sorted frames (ints) at which any of ``obj``'s control empties has a keyframe."""
    frames = set()
    for empty in control_empties(obj).values():
        action = empty.animation_data.action if empty.animation_data else None
        if action is None:
            continue
        for fcurve in _fcurves(action, empty.animation_data):
            frames.update(int(round(k.co[0])) for k in fcurve.keyframe_points)
    return sorted(frames)


def _fcurves(action, anim_data):
    """F-curves of an action (layered actions of Blender 4.4+, or the legacy list)."""
    legacy = getattr(action, "fcurves", None)
    if legacy is not None and len(legacy):
        return list(legacy)
    out = []
    slot = getattr(anim_data, "action_slot", None)
    for layer in getattr(action, "layers", ()):
        for strip in layer.strips:
            for bag in getattr(strip, "channelbags", ()):
                if slot is None or bag.slot == slot:
                    out.extend(bag.fcurves)
    return out


def deformation_document(obj, binding, frames=None, scene=None):
    """The control-point JSON (dict) of the current pose, or one entry per keyed frame."""
    rig = binding.rig
    s = obj.neuralmls

    def entry(name, q, time_code=None):
        e = {"name": name}
        if time_code is not None:
            e["time"] = time_code
        e["targets"] = {n: [float(v) for v in q[i]] for i, n in enumerate(rig.names)}
        return e

    doc = {"control_points": [{"name": n, "position": [float(v) for v in p]}
                              for n, p in zip(rig.names, rig.control_points, strict=True)],
           "blender": {"object": obj.name, "objects": [ob.name for ob in members(obj)],
                       "temperature": float(s.temperature), "mode": s.mode,
                       "rig": bpy.path.abspath(s.rig_path)}}
    if not frames:
        doc["deformations"] = [entry("blender", targets_from_empties(obj, binding))]
        return doc
    current = scene.frame_current
    entries = []
    try:
        for f in frames:
            scene.frame_set(f)
            entries.append(entry(f"frame_{f:04d}", targets_from_empties(obj, binding), f))
    finally:
        scene.frame_set(current)
    doc["deformations"] = entries
    return doc


def _keep_rest(ob):
    """The mesh's local rest points (n, 3), stored in the rest attribute at its first bind;
    a rebind puts the mesh back at rest first. Mesh data shared with other objects is
    made single-user (each object deforms on its own)."""
    if ob.data.users > 1:
        ob.data = ob.data.copy()
    mesh = ob.data
    rest = rest_points(ob)
    if rest is None:
        rest = mesh_points(mesh)
        attr = mesh.attributes.get(REST_ATTRIBUTE) or mesh.attributes.new(
            REST_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
        attr.data.foreach_set("vector", rest.astype(np.float32).ravel())
    else:
        set_mesh_points(mesh, rest)
    return rest


def _stage_holder(context, rig_path, meshes):
    """The rig Empty of a stage binding: the one these meshes were bound with, or a new one."""
    for ob in meshes:
        holder = ob.neuralmls.holder
        if holder is not None and holder.type == "EMPTY":
            return holder
    holder = bpy.data.objects.new(f"NeuralMLS {Path(rig_path).stem}", None)
    holder.empty_display_type = "PLAIN_AXES"
    context.scene.collection.objects.link(holder)
    return holder


def bind_rig(context, rig_path, active, selected, report):
    """Bind the rig at ``rig_path``: to ``active`` (a mesh) for a rig of space "asset", or
    to the selected meshes (``active`` when none) for a rig trained on a stage.

    report : callable(level, text), level "INFO", "WARNING" or "ERROR"
    returns : the holder object, or None (the error was reported)
    """
    from neuralmls.runtime import Rig, tune_allocator
    from neuralmls.runtime.errors import NeuralMLSError

    t0 = time.perf_counter()
    # numpy's per-block temporaries stay in the malloc heap instead of fresh mmap pages
    # (measured in Blender: first weights of a 124k-vertex mesh 1.6 -> 1.1 s, as the CLI does)
    tune_allocator()
    try:
        rig = Rig.load(rig_path, cache=False)
    except NeuralMLSError as exc:
        report("ERROR", str(exc))
        return None
    stage = rig.space == "world"
    meshes = [ob for ob in selected if ob.type == "MESH"] if stage else []
    meshes = sorted(set(meshes) | {active}, key=lambda o: o.name) if stage else [active]
    for ob in meshes:
        if ob.data.shape_keys is not None:
            report("ERROR", f"{ob.name}: has shape keys; bind a mesh without them "
                            "(Apply bakes the pose into a shape key afterwards)")
            return None
    rests = [_keep_rest(ob) for ob in meshes]
    if stage:
        holder = _stage_holder(context, rig_path, meshes)
        world = np.concatenate([apply_matrix(np.array(ob.matrix_world), r)
                                for ob, r in zip(meshes, rests, strict=True)])
        bounds = (rig.manifest.get("asset") or {}).get("bounds") or [world.min(0), world.max(0)]
        conversion, _ = stage_conversion(world, bounds)
        holder.matrix_world = Matrix(conversion.tolist())  # rows (a plain list would be columns)
        to_rig = np.linalg.inv(conversion)
        for ob in meshes:
            ob[MATRIX_PROP] = (to_rig @ np.array(ob.matrix_world)).ravel().tolist()
            ob.neuralmls.holder = holder
            ob.neuralmls.bound = False
        for ob in bpy.data.objects:  # meshes bound with this rig before but not now
            if ob.type == "MESH" and ob.neuralmls.holder == holder and ob not in meshes:
                ob.neuralmls.holder = None
        rest = holder_rest(meshes)
        label = f"{len(meshes)} mesh(es) of the stage"
    else:
        holder = active
        if MATRIX_PROP in holder:
            del holder[MATRIX_PROP]
        holder.neuralmls.holder = None
        rest = rests[0]
        label = f"mesh '{active.name}'"
    try:
        binding = Binding(rig, rest)
    except NeuralMLSError as exc:
        report("ERROR", str(exc))
        return None
    STATE.bindings[holder.session_uid] = Bound(binding, members(holder) if stage else [holder])
    s = holder.neuralmls
    s.rig_path = rig_path
    s.engine_note = binding.engine_note
    warnings = stage_warnings(rig, rest, label) if stage else rig.fingerprint_warnings(rest, label)
    for warning in warnings:
        report("WARNING", warning)
    _make_empties(context, holder, binding)
    s["temperature"] = rig.default_temperature  # no update callback: not bound yet
    s["mode"] = [m[0] for m in MODES].index(rig.default_mode)
    s.bound = True
    update_object(holder, force=True)
    report("INFO", f"bound {rig.k} control points to {label} ({len(rest)} vertices) in "
                   f"{time.perf_counter() - t0:.2f} s; weights: {binding.engine_note}")
    return holder


class NEURALMLS_OT_bind(bpy.types.Operator, ImportHelper):
    """Bind a NeuralMLS rig to the active mesh (a stage's rig: to the selected meshes of the
    stage): one Empty per control point"""

    bl_idname = "neuralmls.bind"
    bl_label = "Bind Rig"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".rig"
    filter_glob: StringProperty(default="*.rig", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return active_mesh(context) is not None

    def execute(self, context):
        holder = bind_rig(context, self.filepath, active_mesh(context),
                          list(context.selected_objects), lambda lvl, text: self.report({lvl}, text))
        return {"FINISHED"} if holder is not None else {"CANCELLED"}


def _make_empties(context, holder, binding):
    """One Empty per control point, parented to ``holder``, in the collection
    'NeuralMLS <holder>'."""
    for empty in control_empties(holder).values():
        bpy.data.objects.remove(empty)
    coll_name = f"NeuralMLS {holder.name}"
    coll = bpy.data.collections.get(coll_name)
    if coll is None:
        coll = bpy.data.collections.new(coll_name)
    if coll.name not in context.scene.collection.children:
        context.scene.collection.children.link(coll)
    rest = binding.rest
    size = 0.03 * float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0))) if len(rest) else 0.1
    for name, position in zip(binding.rig.names, binding.rig.control_points, strict=True):
        empty = bpy.data.objects.new(name, None)
        empty.empty_display_type = "SPHERE"
        empty.empty_display_size = size or 0.1
        empty[CP_PROP] = name
        coll.objects.link(empty)
        empty.parent = holder
        empty.matrix_parent_inverse.identity()
        empty.location = tuple(position)


class BoundOperator:
    """What the operators on the active binding share: they run when the active object
    belongs to a binding (a bound mesh, a stage's mesh or rig Empty, a control empty)."""

    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return bound_mesh(context) is not None

    @staticmethod
    def bound(context):
        """(the active binding's holder, its live.Bound)."""
        holder = active_holder(context)
        return holder, get_binding(holder)


class NEURALMLS_OT_reset(BoundOperator, bpy.types.Operator):
    """Move every empty back to its control point (the rest pose)"""

    bl_idname = "neuralmls.reset"
    bl_label = "Reset Pose"

    def execute(self, context):
        obj, bound = self.bound(context)
        rig = bound.binding.rig
        empties = control_empties(obj)
        for name, position in zip(rig.names, rig.control_points, strict=True):
            if name in empties:
                empties[name].matrix_parent_inverse.identity()
                empties[name].location = tuple(position)
        context.view_layer.update()
        update_object(obj, force=True)
        return {"FINISHED"}


class NEURALMLS_OT_save(BoundOperator, bpy.types.Operator, ExportHelper):
    """Write the pose as this project's control-point JSON (targets by name, rig space)"""

    bl_idname = "neuralmls.save_deformation"
    bl_label = "Save Deformation"
    bl_options = {"REGISTER"}  # Blender's default: writing a file is not undone
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    keyed: BoolProperty(name="Keyed Frames", default=False,
                        description="One deformation per keyed frame, each with its 'time' "
                                    "(what 'neuralmls deform --animate' reads)")

    def execute(self, context):
        from neuralmls.runtime.atomic_io import atomic_write_text

        obj, bound = self.bound(context)
        b = bound.binding
        frames = keyed_frames(obj) if self.keyed else None
        if self.keyed and not frames:
            self.report({"ERROR"}, f"{obj.name}: no keyframes on its control empties")
            return {"CANCELLED"}
        doc = deformation_document(obj, b, frames, context.scene)
        atomic_write_text(self.filepath, json.dumps(doc, indent=2) + "\n")
        s = obj.neuralmls
        self.report({"INFO"}, f"wrote {len(doc['deformations'])} deformation(s) to {self.filepath}; "
                              f"reproduce with: neuralmls deform RIG ASSET -d {self.filepath}"
                              f" -t {s.temperature:g} --mode {s.mode} -o OUT")
        return {"FINISHED"}


class NEURALMLS_OT_load(BoundOperator, bpy.types.Operator, ImportHelper):
    """Pose the empties from a deformation JSON (keys every entry that has a 'time')"""

    bl_idname = "neuralmls.load_deformation"
    bl_label = "Load Deformation"
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    name: StringProperty(name="Deformation", default="",
                         description="Which deformation to load (empty: the only one, or all "
                                     "timed ones as keyframes)")

    def execute(self, context):
        from neuralmls.runtime.control_points import load_control_points, read_json
        from neuralmls.runtime.errors import NeuralMLSError

        obj, bound = self.bound(context)
        b = bound.binding
        try:
            cpf = load_control_points(self.filepath, require_points=False)
            raw = read_json(self.filepath, "deformation file").get("deformations", [])
            times = [d.get("time") if isinstance(d, dict) else None for d in raw] \
                if isinstance(raw, list) else []
            if self.name or len(cpf.deformations) == 1 or not all(
                    isinstance(t, (int, float)) for t in times) or not times:
                d = cpf.deformation(self.name or None)
                poses = [(None, d.resolve(b.rig.names, b.rig.control_points, self.filepath))]
            else:
                poses = [(t, d.resolve(b.rig.names, b.rig.control_points, self.filepath))
                         for t, d in zip(times, cpf.deformations, strict=True)]
        except NeuralMLSError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        empties = control_empties(obj)
        for frame, q in poses:
            for i, name in enumerate(b.rig.names):
                empty = empties.get(name)
                if empty is None:
                    continue
                empty.matrix_parent_inverse.identity()
                empty.location = tuple(q[i])
                if frame is not None:
                    empty.keyframe_insert("location", frame=frame)
        if poses[0][0] is not None:
            context.scene.frame_set(context.scene.frame_current)
        context.view_layer.update()
        update_object(obj)
        self.report({"INFO"}, f"loaded {len(poses)} pose(s) from {self.filepath}")
        return {"FINISHED"}


class NEURALMLS_OT_apply(BoundOperator, bpy.types.Operator):
    """Bake the current result as a shape key (Basis = rest) and turn Live off"""

    bl_idname = "neuralmls.apply"
    bl_label = "Apply as Shape Key"

    def execute(self, context):
        obj, bound = self.bound(context)
        update_object(obj)
        obj.neuralmls.live = False
        name = f"NeuralMLS frame {context.scene.frame_current}"
        for mesh_name, rows, back, _ in bound.pieces:
            ob = bpy.data.objects[mesh_name]
            posed = mesh_points(ob.data)
            if ob.data.shape_keys is None:
                rest = bound.binding.rest[rows]
                set_mesh_points(ob.data, rest if back is None else apply_matrix(back, rest))
                ob.shape_key_add(name="Basis", from_mix=False)
            key = ob.shape_key_add(name=name, from_mix=False)
            key.data.foreach_set("co", posed.astype(np.float32).ravel())
            key.value = 1.0
            ob.data.update()
        self.report({"INFO"}, f"baked the pose into shape key '{name}' of "
                              f"{len(bound.pieces)} mesh(es); Live is off")
        return {"FINISHED"}
