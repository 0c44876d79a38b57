"""NeuralMLS for Blender: pose a trained rig live and hand the pose back to the pipeline.

Bind a ``.rig`` to the active mesh (one Empty per control point, parented to the mesh),
move or animate the empties and the mesh follows (learned weights computed once at bind,
rigid / similarity / affine MLS per update). Save deformation writes the project's
control-point JSON (targets by name, in the rig's space = the mesh's own coordinates),
so ``neuralmls deform`` reproduces the pose; Load deformation poses the empties from such
a file; Apply bakes the pose as a shape key. Training stays outside Blender.
"""

import json
import time

import bpy
import numpy as np
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, PointerProperty,
                       StringProperty)
from bpy_extras.io_utils import ExportHelper, ImportHelper

from .binding import Binding

REST_ATTRIBUTE = "neuralmls_rest"  # float vector point attribute: the rest positions
CP_PROP = "neuralmls_cp"  # custom property on an empty: the control point it drives
MODES = (("rigid", "Rigid", "Rotation + translation per point (the rig's default)"),
         ("similarity", "Similarity", "Rotation, uniform scale and translation per point"),
         ("affine", "Affine", "A general linear map per point"))

_BINDINGS = {}  # object session_uid -> Binding (rebuilt from the object's settings on demand)
_STATS = {"updates": 0, "last_update_s": 0.0}
_BUSY = [False]


# ---------------------------------------------------------------------- helpers
def _positions(mesh):
    """The mesh's position attribute data and its foreach key (fast buffer copies)."""
    attr = mesh.attributes.get("position")
    return (attr.data, "vector") if attr is not None else (mesh.vertices, "co")


def _mesh_points(mesh):
    """(n, 3) float64 positions of a mesh."""
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    data, key = _positions(mesh)
    data.foreach_get(key, co)
    return co.reshape(-1, 3).astype(np.float64)


def _set_mesh_points(mesh, points):
    """Write (n, 3) positions; through the position attribute this is a buffer copy
    (measured: < 1 ms for 124k vertices, where ``vertices.foreach_set("co")`` takes ~60 ms)."""
    data, key = _positions(mesh)
    data.foreach_set(key, np.ascontiguousarray(points, dtype=np.float32).ravel())
    mesh.update()


def rest_points(obj):
    """The mesh's rest positions (n, 3) float64, kept in a point attribute at bind."""
    mesh = obj.data
    attr = mesh.attributes.get(REST_ATTRIBUTE)
    if attr is None or len(attr.data) != len(mesh.vertices):
        return None
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    attr.data.foreach_get("vector", co)
    return co.reshape(-1, 3).astype(np.float64)


def control_empties(obj):
    """{control-point name: empty} for the empties driving ``obj``."""
    return {child[CP_PROP]: child for child in obj.children
            if child.type == "EMPTY" and CP_PROP in child}


def targets_from_empties(obj, binding, depsgraph=None):
    """Targets (k, 3) in the rig's space: each empty's position relative to ``obj``.

    An empty parented to ``obj`` gives its parent-relative matrix (exact, whatever the
    object's transform); one re-parented elsewhere goes through world space and obj⁻¹.
    """
    empties = control_empties(obj)
    to_local = None
    q = binding.rig.control_points.copy()
    for i, name in enumerate(binding.rig.names):
        empty = empties.get(name)
        if empty is None:
            continue
        ev = empty.evaluated_get(depsgraph) if depsgraph else empty
        if empty.parent == obj:
            q[i] = tuple((ev.matrix_parent_inverse @ ev.matrix_basis).translation)
        else:
            if to_local is None:
                to_local = (obj.evaluated_get(depsgraph) if depsgraph else obj).matrix_world.inverted()
            q[i] = tuple(to_local @ ev.matrix_world.translation)
    return q


def bound_objects(scene):
    return [ob for ob in scene.objects
            if ob.type == "MESH" and ob.neuralmls.bound and ob.neuralmls.rig_path]


def get_binding(obj):
    """The object's Binding, rebuilt (logits recomputed) after a file reload."""
    b = _BINDINGS.get(obj.session_uid)
    if b is None:
        rest = rest_points(obj)
        if rest is None:
            return None
        b = _BINDINGS[obj.session_uid] = Binding.bind(bpy.path.abspath(obj.neuralmls.rig_path), rest)
    return b


def update_object(obj, depsgraph=None, force=False):
    """Deform ``obj`` for its empties' current positions; returns True when written."""
    s = obj.neuralmls
    b = get_binding(obj)
    if b is None:
        return False
    q = targets_from_empties(obj, b, depsgraph)
    key = b.update_key(q, s.temperature, s.mode)
    if key == b.last_key and not force:
        return False
    t0 = time.perf_counter()
    out = b.deform(q, s.temperature, s.mode)
    _set_mesh_points(obj.data, out)
    b.last_key = key
    _STATS["updates"] += 1
    _STATS["last_update_s"] = time.perf_counter() - t0
    return True


def update_all(scene, depsgraph=None):
    if _BUSY[0]:
        return
    _BUSY[0] = True
    try:
        for ob in bound_objects(scene):
            if ob.neuralmls.live:
                update_object(ob, depsgraph)
    finally:
        _BUSY[0] = False


@bpy.app.handlers.persistent
def on_depsgraph_update(scene, depsgraph=None):
    update_all(scene)


@bpy.app.handlers.persistent
def on_frame_change(scene, depsgraph=None):
    update_all(scene, depsgraph)


HANDLERS = ((bpy.app.handlers.depsgraph_update_post, on_depsgraph_update),
            (bpy.app.handlers.frame_change_post, on_frame_change))


def _settings_changed(self, context):
    obj = self.id_data
    if self.bound and self.live and obj.session_uid in _BINDINGS:
        update_object(obj)


def _active_mesh(context):
    """The active mesh, or the mesh an active control empty drives."""
    ob = context.active_object
    if ob is not None and ob.type == "EMPTY" and CP_PROP in ob and ob.parent is not None:
        ob = ob.parent
    return ob if ob is not None and ob.type == "MESH" else None


def _bound_mesh(context):
    """The active mesh object if it is bound to a rig, else None (operators' poll)."""
    ob = _active_mesh(context)
    return ob if ob is not None and ob.neuralmls.bound else None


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
           "blender": {"object": obj.name, "temperature": float(s.temperature), "mode": s.mode,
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


# ---------------------------------------------------------------------- properties
class NeuralMLSObjectSettings(bpy.types.PropertyGroup):
    rig_path: StringProperty(name="Rig", subtype="FILE_PATH",
                             description="A .rig written by 'neuralmls train'")
    bound: BoolProperty(name="Bound", default=False)
    temperature: FloatProperty(name="Temperature", default=1.0, min=1e-3, soft_max=10.0,
                               precision=3, update=_settings_changed,
                               description="Softmax temperature: low = interpolating, "
                                           "high = smooth")
    mode: EnumProperty(name="Mode", items=MODES, default="rigid", update=_settings_changed)
    live: BoolProperty(name="Live", default=True, update=_settings_changed,
                       description="Deform the mesh whenever an empty moves or the frame changes")
    engine_note: StringProperty(name="Engine", default="")


# ---------------------------------------------------------------------- operators
class NEURALMLS_OT_bind(bpy.types.Operator, ImportHelper):
    """Bind a NeuralMLS rig to the active mesh: one Empty per control point"""

    bl_idname = "neuralmls.bind"
    bl_label = "Bind Rig"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".rig"
    filter_glob: StringProperty(default="*.rig", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return _active_mesh(context) is not None

    def execute(self, context):
        from neuralmls.runtime.errors import NeuralMLSError

        obj = _active_mesh(context)
        mesh = obj.data
        t0 = time.perf_counter()
        if obj.data.shape_keys is not None:
            self.report({"ERROR"}, f"{obj.name}: has shape keys; bind a mesh without them "
                                   "(Apply bakes the pose into a shape key afterwards)")
            return {"CANCELLED"}
        rest = rest_points(obj)
        if rest is None:  # first bind: the current positions are the rest pose
            rest = _mesh_points(mesh)
            attr = mesh.attributes.new(REST_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
            attr.data.foreach_set("vector", rest.astype(np.float32).ravel())
        else:
            _set_mesh_points(mesh, rest)
        try:
            binding = Binding.bind(self.filepath, rest)
        except NeuralMLSError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        _BINDINGS[obj.session_uid] = binding
        s = obj.neuralmls
        s.rig_path = self.filepath
        s.engine_note = binding.engine_note
        for warning in binding.rig.fingerprint_warnings(rest, label=f"mesh '{obj.name}'"):
            self.report({"WARNING"}, warning)
        _make_empties(context, obj, binding)
        s["temperature"] = binding.rig.default_temperature  # no update callback: not bound yet
        s["mode"] = [m[0] for m in MODES].index(binding.rig.default_mode)
        s.bound = True
        update_object(obj, force=True)
        self.report({"INFO"}, f"bound {binding.rig.k} control points to '{obj.name}' "
                              f"({len(rest)} vertices) in {time.perf_counter() - t0:.2f} s; "
                              f"weights: {binding.engine_note}")
        return {"FINISHED"}


def _make_empties(context, obj, binding):
    """One Empty per control point, parented to ``obj``, in the collection 'NeuralMLS <obj>'."""
    for empty in control_empties(obj).values():
        bpy.data.objects.remove(empty)
    coll_name = f"NeuralMLS {obj.name}"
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
        empty.parent = obj
        empty.matrix_parent_inverse.identity()
        empty.location = tuple(position)


class NEURALMLS_OT_reset(bpy.types.Operator):
    """Move every empty back to its control point (the rest pose)"""

    bl_idname = "neuralmls.reset"
    bl_label = "Reset Pose"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _bound_mesh(context) is not None

    def execute(self, context):
        obj = _active_mesh(context)
        b = get_binding(obj)
        empties = control_empties(obj)
        for name, position in zip(b.rig.names, b.rig.control_points, strict=True):
            if name in empties:
                empties[name].matrix_parent_inverse.identity()
                empties[name].location = tuple(position)
        context.view_layer.update()
        update_object(obj, force=True)
        return {"FINISHED"}


class NEURALMLS_OT_save(bpy.types.Operator, ExportHelper):
    """Write the pose as this project's control-point JSON (targets by name, rig space)"""

    bl_idname = "neuralmls.save_deformation"
    bl_label = "Save Deformation"
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    keyed: BoolProperty(name="Keyed Frames", default=False,
                        description="One deformation per keyed frame, each with its 'time' "
                                    "(what 'neuralmls deform --animate' reads)")

    @classmethod
    def poll(cls, context):
        return _bound_mesh(context) is not None

    def execute(self, context):
        from neuralmls.runtime.atomic_io import atomic_write_text

        obj = _active_mesh(context)
        b = get_binding(obj)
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


class NEURALMLS_OT_load(bpy.types.Operator, ImportHelper):
    """Pose the empties from a deformation JSON (keys every entry that has a 'time')"""

    bl_idname = "neuralmls.load_deformation"
    bl_label = "Load Deformation"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    name: StringProperty(name="Deformation", default="",
                         description="Which deformation to load (empty: the only one, or all "
                                     "timed ones as keyframes)")

    @classmethod
    def poll(cls, context):
        return _bound_mesh(context) is not None

    def execute(self, context):
        from neuralmls.runtime.control_points import load_control_points, read_json
        from neuralmls.runtime.errors import NeuralMLSError

        obj = _active_mesh(context)
        b = get_binding(obj)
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


class NEURALMLS_OT_apply(bpy.types.Operator):
    """Bake the current result as a shape key (Basis = rest) and turn Live off"""

    bl_idname = "neuralmls.apply"
    bl_label = "Apply as Shape Key"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _bound_mesh(context) is not None

    def execute(self, context):
        obj = _active_mesh(context)
        b = get_binding(obj)
        update_object(obj)
        posed = _mesh_points(obj.data)
        obj.neuralmls.live = False
        if obj.data.shape_keys is None:
            _set_mesh_points(obj.data, b.rest)
            obj.shape_key_add(name="Basis", from_mix=False)
        key = obj.shape_key_add(name=f"NeuralMLS frame {context.scene.frame_current}",
                                from_mix=False)
        key.data.foreach_set("co", posed.astype(np.float32).ravel())
        key.value = 1.0
        obj.data.update()
        self.report({"INFO"}, f"baked the pose into shape key '{key.name}'; Live is off")
        return {"FINISHED"}


# ---------------------------------------------------------------------- panel
class NEURALMLS_PT_panel(bpy.types.Panel):
    bl_label = "NeuralMLS"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "NeuralMLS"

    def draw(self, context):
        layout = self.layout
        obj = _active_mesh(context)
        if obj is None:
            layout.label(text="Select a mesh (or one of its control empties)")
            return
        s = obj.neuralmls
        layout.operator(NEURALMLS_OT_bind.bl_idname,
                        text="Rebind Rig…" if s.bound else "Bind Rig…", icon="EMPTY_AXIS")
        if s.bound:
            layout.label(text=bpy.path.basename(s.rig_path), icon="FILE")
            layout.prop(s, "live")
            layout.prop(s, "temperature")
            layout.prop(s, "mode")
            row = layout.row(align=True)
            row.operator(NEURALMLS_OT_reset.bl_idname, icon="LOOP_BACK")
            row.operator(NEURALMLS_OT_apply.bl_idname, icon="SHAPEKEY_DATA")
            row = layout.row(align=True)
            row.operator(NEURALMLS_OT_save.bl_idname, text="Save", icon="EXPORT")
            row.operator(NEURALMLS_OT_save.bl_idname, text="Save Keyed",
                         icon="KEYFRAME").keyed = True
            row.operator(NEURALMLS_OT_load.bl_idname, text="Load", icon="IMPORT")
            if s.engine_note:
                layout.label(text=f"Weights: {s.engine_note.split(' (')[0]}")
            if _STATS["updates"]:
                layout.label(text=f"Last update: {_STATS['last_update_s'] * 1e3:.0f} ms")
        box = layout.box()
        box.label(text="Training runs outside Blender (torch):")
        box.label(text="neuralmls train model.obj \\")
        box.label(text="  --control-points cp.json -o model.rig")
        box.label(text="(export the mesh with Forward Y, Up Z)")


CLASSES = (NeuralMLSObjectSettings, NEURALMLS_OT_bind, NEURALMLS_OT_reset, NEURALMLS_OT_save,
           NEURALMLS_OT_load, NEURALMLS_OT_apply, NEURALMLS_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.neuralmls = PointerProperty(type=NeuralMLSObjectSettings)
    for handlers, fn in HANDLERS:
        if fn not in handlers:
            handlers.append(fn)


def unregister():
    for handlers, fn in HANDLERS:
        while fn in handlers:
            handlers.remove(fn)
    _BINDINGS.clear()
    del bpy.types.Object.neuralmls
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
