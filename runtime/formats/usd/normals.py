"""USD stages, normals: ``normals`` or ``primvars:normals`` of any interpolation fitted to
the deformed surface (:mod:`neuralmls.runtime.normals`), in each prim's local space.

On meshes from the faces each normal element belongs to (vertex: the point's faces;
faceVarying: the faces sharing that point and authored value or index, so split normals
stay split; uniform: the face); on Points and curves the per-point maps (the deformation's
Jacobian). Indexed normal primvars are written flattened (their indices blocked). Where
the element count does not fit the authored interpolation it is inferred from the count
and a note says so.
"""

import numpy as np

from ...mls import transform_normals
from ...normals import fitted_mesh_normals, value_groups
from .stage import _rest_time, _usd_time, _vec3_array

def _as_vt(template, array):
    """A Vt array of the same type as ``template`` holding ``array``."""
    dtype = np.asarray(template).dtype if len(template) else np.float32  # a view: no copy
    return type(template).FromNumpy(np.ascontiguousarray(array, dtype=dtype))


def _normals_target(prim, UsdGeom):
    """(getter attr, primvar or None, interpolation) for the prim's authored normals."""
    pv_api = UsdGeom.PrimvarsAPI(prim)
    primvar = pv_api.GetPrimvar("normals")
    if primvar and primvar.HasAuthoredValue():
        return primvar.GetAttr(), primvar, primvar.GetInterpolation()
    if prim.IsA(UsdGeom.PointBased):
        pb = UsdGeom.PointBased(prim)
        attr = pb.GetNormalsAttr()
        if attr and attr.HasAuthoredValue():
            return attr, None, pb.GetNormalsInterpolation()
    return None, None, None


def _element_points(prim, count, interpolation, n_points, UsdGeom):
    """(point index (count,) for each normal element or None, note, interpolation used,
    mesh faces (counts, indices) or None)."""
    counts = indices = None
    if prim.IsA(UsdGeom.Mesh):
        mesh = UsdGeom.Mesh(prim)
        counts = np.array(mesh.GetFaceVertexCountsAttr().Get() or [], dtype=np.int64)
        indices = np.array(mesh.GetFaceVertexIndicesAttr().Get() or [], dtype=np.int64)
    faces = (counts, indices) if indices is not None and len(indices) == counts.sum() else None
    layouts = {"vertex": n_points, "varying": n_points, "constant": 1}
    if indices is not None:
        layouts["faceVarying"] = len(indices)
        layouts["uniform"] = len(counts)
    note = None
    if layouts.get(interpolation) != count:
        guess = [k for k, v in layouts.items() if v == count]
        if not guess:
            return None, f"normals: {count} elements fit no interpolation; left unchanged", None, None
        note = (f"normals: {count} elements do not fit '{interpolation}' interpolation; "
                f"treated as '{guess[0]}'")
        interpolation = guess[0]
    if interpolation in ("vertex", "varying"):
        return np.arange(count), note, interpolation, faces
    if interpolation == "faceVarying":
        return indices, note, interpolation, faces
    if interpolation == "uniform":
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        return indices[np.minimum(starts, len(indices) - 1)], note, interpolation, faces
    return np.array([-1]), note, interpolation, faces  # constant: the mean map


def _normal_groups(interpolation, faces, normals, index_of_element):
    """Which faces each normal element is refitted from (see runtime.normals).

    Returns (element group (e,), corner group (c,)): vertex normals group by point,
    uniform by face, constant as one, faceVarying by (point, authored index or value).
    """
    counts, indices = faces
    if interpolation in ("vertex", "varying"):
        return np.arange(len(normals)), indices
    if interpolation == "uniform":
        return np.arange(len(counts)), np.repeat(np.arange(len(counts)), counts)
    if interpolation == "constant":
        return np.zeros(1, dtype=np.int64), np.zeros(len(indices), dtype=np.int64)
    key = index_of_element if index_of_element is not None else normals
    groups = value_groups(np.column_stack([indices, key]))
    return groups, groups


def _write_normals(prim, dst_prim, t, maps, points_local, UsdGeom, notes):
    """Read the rest normals of ``prim`` (source stage) at time ``t``, write them fitted to
    the deformed points on ``dst_prim`` (at ``t``).

    maps : callable index (m,) -> (m, 3, 3), the per-point linear maps in the prim's local
    space (for Points and curves, Jacobian maps); points_local : (rest, deformed) local
    points (n, 3). Mesh normals are refitted from the faces, the maps giving only the
    elements whose faces leave the refit undefined; other prims' normals follow the maps.
    """
    attr, primvar, interp = _normals_target(prim, UsdGeom)
    if attr is None:
        return
    dst_attr = dst_prim.GetAttribute(attr.GetName())
    indexed = primvar is not None and primvar.IsIndexed()
    ut = _usd_time(t)
    if indexed:
        value = primvar.ComputeFlattened(_rest_time(t))
    else:
        value = attr.Get(_rest_time(t))
    normals = _vec3_array(value)
    if normals is None or not len(normals):
        return
    n_points = len(points_local[0])
    owner, note, used, faces = _element_points(prim, len(normals), interp, n_points, UsdGeom)
    if note and note not in notes:
        notes.append(note)
    if owner is None:
        return

    def linear(elements):
        """The per-point linear maps' normals for the given elements (m,) -> (m, 3)."""
        if owner[0] < 0:  # constant: the mean map
            per = np.broadcast_to(maps(np.arange(n_points)).mean(axis=0), (1, 3, 3))
        else:
            per = maps(owner[elements])
        return transform_normals(normals[elements], per)

    if faces is not None:
        element_index = (np.array(primvar.GetIndices(_rest_time(t)), dtype=np.int64)
                         if indexed and used == "faceVarying" else None)
        if element_index is not None and len(element_index) != len(normals):
            element_index = None
        groups, corner_groups = _normal_groups(used, faces, normals, element_index)
        rest, moved = points_local
        out = fitted_mesh_normals(normals, groups, corner_groups, faces[0], faces[1],
                                  rest, moved, linear)
    else:
        out = linear(np.arange(len(normals)))
    dst_attr.Set(_as_vt(value, out), ut)
    if indexed:
        dst_prim.GetAttribute(attr.GetName() + ":indices").Block()
