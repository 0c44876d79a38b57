"""NeuralMLS for Blender: pose a trained rig live and hand the pose back to the pipeline.

Bind a ``.rig`` to the active mesh (one Empty per control point, parented to the mesh),
or a rig trained on a USD stage to the stage's imported meshes (the empties under one
rig Empty; each mesh deformed in world space through its own transform). Move or animate
the empties and the meshes follow (learned weights computed once at bind, rigid /
similarity / affine MLS per update). Save deformation writes the project's control-point
JSON (targets by name, in the rig's space), so ``neuralmls deform`` reproduces the pose;
Load deformation poses the empties from such a file; Apply bakes the pose as a shape key.
Train runs the configured ``neuralmls train`` in a subprocess and binds its result.
"""

import json
import shutil
import tempfile
import time
from pathlib import Path

import bpy
import numpy as np
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty,
                       StringProperty)
from bpy_extras.io_utils import ExportHelper, ImportHelper
from mathutils import Matrix

from .binding import (Binding, apply_matrix, stage_conversion, stage_warnings,
                      write_obj)
from .train_job import TrainJob

REST_ATTRIBUTE = "neuralmls_rest"  # float vector point attribute: the rest positions
CP_PROP = "neuralmls_cp"  # custom property on an empty: the control point it drives
MATRIX_PROP = "neuralmls_rig_from_local"  # on a stage's mesh: 16 floats, local -> rig space
MODES = (("rigid", "Rigid", "Rotation + translation per point (the rig's default)"),
         ("similarity", "Similarity", "Rotation, uniform scale and translation per point"),
         ("affine", "Affine", "A general linear map per point"))

_BINDINGS = {}  # holder session_uid -> _Bound (rebuilt from the objects' settings on demand)
_STATS = {"updates": 0, "last_update_s": 0.0}
_BUSY = [False]
_TRAIN = {"job": None, "objects": (), "scratch": None, "last": ""}  # the one training run
TRAIN_POLL_S = 0.25  # timer interval while a training runs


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


def _set_mesh_points(mesh, points, buffer=None):
    """Write (n, 3) positions; through the position attribute this is a buffer copy
    (measured: < 1 ms for 124k vertices, where ``vertices.foreach_set("co")`` takes ~60 ms).

    buffer : optional preallocated (n, 3) float32 array the positions are converted into
    """
    if buffer is None:
        buffer = np.empty((len(mesh.vertices), 3), dtype=np.float32)
    np.copyto(buffer, points, casting="same_kind")
    data, key = _positions(mesh)
    data.foreach_set(key, buffer.ravel())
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


def is_holder(ob):
    """True for an object that holds a binding: a bound mesh, or a stage rig's Empty."""
    return (ob is not None and ob.type in ("MESH", "EMPTY") and ob.neuralmls.bound
            and bool(ob.neuralmls.rig_path))


def bound_objects(scene):
    """The holders of the scene's bindings."""
    return [ob for ob in scene.objects if is_holder(ob)]


def members(holder):
    """The meshes a holder deforms, in binding order: the mesh itself, or a stage rig's
    meshes (sorted by name)."""
    if holder.type == "MESH":
        return [holder]
    return sorted((ob for ob in bpy.data.objects
                   if ob.type == "MESH" and ob.neuralmls.holder == holder), key=lambda o: o.name)


def rig_from_local(ob):
    """The 4×4 map from a stage mesh's local coordinates to the rig's space (None: identity)."""
    m = ob.get(MATRIX_PROP)
    return None if m is None else np.asarray(m, dtype=np.float64).reshape(4, 4)


class _Bound:
    """A Binding plus the meshes it writes: names, slices of the rest points, the maps back
    from the rig's space, and one float32 write buffer per mesh."""

    def __init__(self, binding, meshes):
        self.binding = binding
        self.names = tuple(ob.name for ob in meshes)
        self.pieces = []
        lo = 0
        for ob in meshes:
            n = len(ob.data.vertices)
            m = rig_from_local(ob)
            back = None if m is None else np.linalg.inv(m)
            self.pieces.append((ob.name, slice(lo, lo + n), back,
                                np.empty((n, 3), dtype=np.float32)))
            lo += n


def holder_rest(meshes):
    """Rest points (n, 3) of the meshes, in the rig's space, concatenated; None if a mesh
    lost its rest attribute or changed its vertex count."""
    parts = []
    for ob in meshes:
        rest = rest_points(ob)
        if rest is None:
            return None
        m = rig_from_local(ob)
        parts.append(rest if m is None else apply_matrix(m, rest))
    return np.concatenate(parts) if parts else None


def get_binding(holder):
    """The holder's _Bound, rebuilt (logits recomputed) after a file reload or when its
    meshes changed; None when it cannot be rebuilt."""
    meshes = members(holder)
    b = _BINDINGS.get(holder.session_uid)
    if b is not None and b.names == tuple(ob.name for ob in meshes):
        return b
    rest = holder_rest(meshes)
    if rest is None:
        return None
    b = _BINDINGS[holder.session_uid] = _Bound(
        Binding.bind(bpy.path.abspath(holder.neuralmls.rig_path), rest), meshes)
    return b


def update_object(holder, depsgraph=None, force=False):
    """Deform the holder's meshes for its empties' current positions; True when written."""
    s = holder.neuralmls
    bound = get_binding(holder)
    if bound is None:
        return False
    b = bound.binding
    q = targets_from_empties(holder, b, depsgraph)
    key = b.update_key(q, s.temperature, s.mode)
    if key == b.last_key and not force:
        return False
    t0 = time.perf_counter()
    out = b.deform(q, s.temperature, s.mode)
    for name, rows, back, buffer in bound.pieces:
        ob = bpy.data.objects.get(name)
        if ob is None:
            continue
        pts = out[rows] if back is None else apply_matrix(back, out[rows])
        _set_mesh_points(ob.data, pts, buffer)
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
    if is_holder(obj) and self.live and obj.session_uid in _BINDINGS:
        update_object(obj)


def _active_mesh(context):
    """The active mesh, or the mesh an active control empty drives."""
    ob = context.active_object
    if ob is not None and ob.type == "EMPTY" and CP_PROP in ob and ob.parent is not None:
        ob = ob.parent
    return ob if ob is not None and ob.type == "MESH" else None


def _active_holder(context):
    """The binding the active object belongs to: a bound mesh, a stage rig's Empty, one of
    the stage's meshes, or a control empty of either; None otherwise."""
    ob = context.active_object
    if ob is not None and ob.type == "EMPTY" and CP_PROP in ob and ob.parent is not None:
        ob = ob.parent
    if ob is not None and ob.type == "MESH" and not is_holder(ob) and ob.neuralmls.holder:
        ob = ob.neuralmls.holder
    return ob if is_holder(ob) else None


def _bound_mesh(context):
    """The active binding's holder, or None (the operators' poll)."""
    return _active_holder(context)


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


# ---------------------------------------------------------------------- properties
class NeuralMLSObjectSettings(bpy.types.PropertyGroup):
    rig_path: StringProperty(name="Rig", subtype="FILE_PATH",
                             description="A .rig written by 'neuralmls train'")
    bound: BoolProperty(name="Bound", default=False)
    holder: PointerProperty(name="Rig object", type=bpy.types.Object,
                            description="The rig Empty of the stage this mesh is bound with")
    temperature: FloatProperty(name="Temperature", default=1.0, min=1e-3, soft_max=10.0,
                               precision=3, update=_settings_changed,
                               description="Softmax temperature: low = interpolating, "
                                           "high = smooth")
    mode: EnumProperty(name="Mode", items=MODES, default="rigid", update=_settings_changed)
    live: BoolProperty(name="Live", default=True, update=_settings_changed,
                       description="Deform the mesh whenever an empty moves or the frame changes")
    engine_note: StringProperty(name="Engine", default="")
    train_control_points: StringProperty(
        name="Control Points", subtype="FILE_PATH",
        description="The control-point JSON to train with (positions in the mesh's coordinates)")
    train_asset: StringProperty(
        name="Asset", subtype="FILE_PATH",
        description="The file to train on (OBJ/PLY/USD); empty: this mesh, exported as it is "
                    "at rest")
    train_output: StringProperty(name="Rig Output", subtype="FILE_PATH",
                                 description="Where the trained rig goes (empty: next to the "
                                             ".blend, or in the temporary folder)")
    train_steps: IntProperty(name="Steps", default=0, min=0,
                             description="Training steps (0: the trainer's default)")


class NeuralMLSPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    executable: StringProperty(
        name="neuralmls executable", subtype="FILE_PATH",
        description="The 'neuralmls' command of an environment with the training extra "
                    "(torch), e.g. /path/to/.venv/bin/neuralmls")

    def draw(self, context):
        self.layout.prop(self, "executable")


def _preferences(context=None):
    addon = (context or bpy.context).preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None


# ---------------------------------------------------------------------- operators
def _keep_rest(ob):
    """The mesh's local rest points (n, 3), stored in the rest attribute at its first bind;
    a rebind puts the mesh back at rest first. Mesh data shared with other objects is
    made single-user (each object deforms on its own)."""
    if ob.data.users > 1:
        ob.data = ob.data.copy()
    mesh = ob.data
    rest = rest_points(ob)
    if rest is None:
        rest = _mesh_points(mesh)
        attr = mesh.attributes.get(REST_ATTRIBUTE) or mesh.attributes.new(
            REST_ATTRIBUTE, "FLOAT_VECTOR", "POINT")
        attr.data.foreach_set("vector", rest.astype(np.float32).ravel())
    else:
        _set_mesh_points(mesh, rest)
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
    _BINDINGS[holder.session_uid] = _Bound(binding, members(holder) if stage else [holder])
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
        return _active_mesh(context) is not None

    def execute(self, context):
        holder = bind_rig(context, self.filepath, _active_mesh(context),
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


class NEURALMLS_OT_reset(bpy.types.Operator):
    """Move every empty back to its control point (the rest pose)"""

    bl_idname = "neuralmls.reset"
    bl_label = "Reset Pose"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _bound_mesh(context) is not None

    def execute(self, context):
        obj = _active_holder(context)
        b = get_binding(obj).binding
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

        obj = _active_holder(context)
        b = get_binding(obj).binding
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

        obj = _active_holder(context)
        b = get_binding(obj).binding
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
        obj = _active_holder(context)
        bound = get_binding(obj)
        update_object(obj)
        obj.neuralmls.live = False
        name = f"NeuralMLS frame {context.scene.frame_current}"
        for mesh_name, rows, back, _ in bound.pieces:
            ob = bpy.data.objects[mesh_name]
            posed = _mesh_points(ob.data)
            if ob.data.shape_keys is None:
                rest = bound.binding.rest[rows]
                _set_mesh_points(ob.data, rest if back is None else apply_matrix(back, rest))
                ob.shape_key_add(name="Basis", from_mix=False)
            key = ob.shape_key_add(name=name, from_mix=False)
            key.data.foreach_set("co", posed.astype(np.float32).ravel())
            key.value = 1.0
            ob.data.update()
        self.report({"INFO"}, f"baked the pose into shape key '{name}' of "
                              f"{len(bound.pieces)} mesh(es); Live is off")
        return {"FINISHED"}


# ---------------------------------------------------------------------- training
def _scratch_asset(ob):
    """Export the mesh at rest (its local coordinates: the rig's space) to a scratch OBJ."""
    mesh = ob.data
    rest = rest_points(ob)
    rest = _mesh_points(mesh) if rest is None else rest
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
    job = _TRAIN["job"]
    if job is None:
        return None
    state = job.poll()
    _TRAIN["last"] = job.message
    _redraw()
    if state == "running":
        _status(f"NeuralMLS: {job.message} (cancel in the NeuralMLS panel)")
        return TRAIN_POLL_S
    _status(None)
    _TRAIN["job"] = None
    if _TRAIN["scratch"] is not None:
        shutil.rmtree(_TRAIN["scratch"], ignore_errors=True)
        _TRAIN["scratch"] = None
    if state == "done":
        names = _TRAIN["objects"]
        active = bpy.data.objects.get(names[0]) if names else None
        if active is None:
            _TRAIN["last"] = f"{job.message}; the mesh is gone, bind {job.output} by hand"
            return None
        notes = []
        holder = bind_rig(bpy.context, job.output, active,
                          [bpy.data.objects[n] for n in names if n in bpy.data.objects],
                          lambda level, text: notes.append((level, text)))
        errors = [t for lvl, t in notes if lvl == "ERROR"]
        _TRAIN["last"] = (f"trained and bound {job.output}" if holder is not None
                          else f"trained {job.output}, but binding failed: {errors[0]}")
        print(f"NeuralMLS: {_TRAIN['last']}")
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
        return _active_mesh(context) is not None and _TRAIN["job"] is None

    def execute(self, context):
        prefs = _preferences(context)
        exe = bpy.path.abspath(prefs.executable) if prefs is not None and prefs.executable else ""
        if not exe:
            self.report({"ERROR"}, "no neuralmls executable set: Edit > Preferences > Add-ons > "
                                   "NeuralMLS (or train outside Blender, see the panel)")
            return {"CANCELLED"}
        ob = _active_mesh(context)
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
        _TRAIN.update(job=job, objects=(ob.name, *selected), scratch=scratch, last=job.message)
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
        return _TRAIN["job"] is not None

    def execute(self, context):
        _TRAIN["job"].cancel()
        train_tick()
        self.report({"INFO"}, "training cancelled")
        return {"FINISHED"}


def _draw_training(layout, context, ob):
    box = layout.box()
    prefs = _preferences(context)
    job = _TRAIN["job"]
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
    if _TRAIN["last"]:
        box.label(text=_TRAIN["last"])


# ---------------------------------------------------------------------- panel
class NEURALMLS_PT_panel(bpy.types.Panel):
    bl_label = "NeuralMLS"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "NeuralMLS"

    def draw(self, context):
        layout = self.layout
        mesh = _active_mesh(context)
        holder = _active_holder(context)
        if mesh is None and holder is None:
            layout.label(text="Select a mesh (or one of its control empties)")
            return
        if mesh is not None:
            layout.operator(NEURALMLS_OT_bind.bl_idname,
                            text="Rebind Rig…" if holder is not None else "Bind Rig…",
                            icon="EMPTY_AXIS")
        if holder is not None:
            s = holder.neuralmls
            layout.label(text=bpy.path.basename(s.rig_path), icon="FILE")
            if holder.type == "EMPTY":
                layout.label(text=f"stage rig: {len(members(holder))} mesh(es)")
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
        _draw_training(layout, context, mesh)


CLASSES = (NeuralMLSObjectSettings, NeuralMLSPreferences, NEURALMLS_OT_bind, NEURALMLS_OT_reset,
           NEURALMLS_OT_save, NEURALMLS_OT_load, NEURALMLS_OT_apply, NEURALMLS_OT_train,
           NEURALMLS_OT_train_cancel, NEURALMLS_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.neuralmls = PointerProperty(type=NeuralMLSObjectSettings)
    for handlers, fn in HANDLERS:
        if fn not in handlers:
            handlers.append(fn)


def unregister():
    if _TRAIN["job"] is not None:
        _TRAIN["job"].cancel()
        train_tick()
    if bpy.app.timers.is_registered(train_tick):
        bpy.app.timers.unregister(train_tick)
    for handlers, fn in HANDLERS:
        while fn in handlers:
            handlers.remove(fn)
    _BINDINGS.clear()
    del bpy.types.Object.neuralmls
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
