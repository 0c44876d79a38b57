"""The live binding: mesh positions in and out, the holders of bindings and their
meshes, the deformation on every update (depsgraph and frame-change handlers), and which
binding the active object belongs to."""

import time

import bpy
import numpy as np

from .binding import Binding, apply_matrix
from .state import CP_PROP, MATRIX_PROP, REST_ATTRIBUTE, STATE


def _positions(mesh):
    """The mesh's position attribute data and its foreach key (fast buffer copies)."""
    attr = mesh.attributes.get("position")
    return (attr.data, "vector") if attr is not None else (mesh.vertices, "co")


def mesh_points(mesh):
    """(n, 3) float64 positions of a mesh."""
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    data, key = _positions(mesh)
    data.foreach_get(key, co)
    return co.reshape(-1, 3).astype(np.float64)


def set_mesh_points(mesh, points, buffer=None):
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


class Bound:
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
    """The holder's Bound, rebuilt (logits recomputed) after a file reload or when its
    meshes changed; None when it cannot be rebuilt."""
    meshes = members(holder)
    b = STATE.bindings.get(holder.session_uid)
    if b is not None and b.names == tuple(ob.name for ob in meshes):
        return b
    rest = holder_rest(meshes)
    if rest is None:
        return None
    b = STATE.bindings[holder.session_uid] = Bound(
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
        set_mesh_points(ob.data, pts, buffer)
    b.last_key = key
    STATE.updates += 1
    STATE.last_update_s = time.perf_counter() - t0
    return True


def update_all(scene, depsgraph=None):
    if STATE.busy:
        return
    STATE.busy = True
    try:
        for ob in bound_objects(scene):
            if ob.neuralmls.live:
                update_object(ob, depsgraph)
    finally:
        STATE.busy = False


@bpy.app.handlers.persistent
def on_depsgraph_update(scene, depsgraph=None):
    update_all(scene)


@bpy.app.handlers.persistent
def on_frame_change(scene, depsgraph=None):
    update_all(scene, depsgraph)


HANDLERS = ((bpy.app.handlers.depsgraph_update_post, on_depsgraph_update),
            (bpy.app.handlers.frame_change_post, on_frame_change))


def settings_changed(self, context):
    """A property's update callback: redeform a live binding with the new setting."""
    obj = self.id_data
    if is_holder(obj) and self.live and obj.session_uid in STATE.bindings:
        update_object(obj)


def active_mesh(context):
    """The active mesh, or the mesh an active control empty drives."""
    ob = context.active_object
    if ob is not None and ob.type == "EMPTY" and CP_PROP in ob and ob.parent is not None:
        ob = ob.parent
    return ob if ob is not None and ob.type == "MESH" else None


def active_holder(context):
    """The binding the active object belongs to: a bound mesh, a stage rig's Empty, one of
    the stage's meshes, or a control empty of either; None otherwise."""
    ob = context.active_object
    if ob is not None and ob.type == "EMPTY" and CP_PROP in ob and ob.parent is not None:
        ob = ob.parent
    if ob is not None and ob.type == "MESH" and not is_holder(ob) and ob.neuralmls.holder:
        ob = ob.neuralmls.holder
    return ob if is_holder(ob) else None


def bound_mesh(context):
    """The active binding's holder, or None (the operators' poll)."""
    return active_holder(context)
