"""USD stages: read the composed geometry in world space, write the deformation as a layer.

Geometry
    Every ``UsdGeom.PointBased`` prim of the composed stage (Mesh, Points, BasisCurves,
    NurbsPatch, ...) that is active, loaded and visible, optionally narrowed by ``--prim``
    path patterns (fnmatch; a pattern matching an ancestor selects the subtree) and by
    purpose. Points go to rig space through each prim's local-to-world transform (the
    rig's space *is* the stage's world space; a rig trained on an OBJ takes the OBJ's
    coordinates as world coordinates) and come back through its inverse.
Output
    By default a new layer that sublayers the input's root layer (relative path) and holds
    only ``over`` opinions for what changed - ``points``, ``extent``, normals, instancer
    ``positions``/``orientations``, instance-root transforms - authored on the *composed*
    prim paths. Geometry shared through references (one wheel layer referenced four
    times) is therefore deformed per composed prim, each in its own place, and the shared
    layer is never touched. ``flatten=True`` writes one self-contained flattened layer;
    asset paths authored as relative (textures, ...) are re-anchored to the output's folder.
    Layer metadata (upAxis, metersPerUnit, time codes, defaultPrim) is copied.
Normals
    ``normals`` or ``primvars:normals`` of any interpolation are fitted to the deformed
    surface (:mod:`neuralmls.runtime.normals`): on meshes from the faces each normal
    element belongs to (vertex: the point's faces; faceVarying: the faces sharing that
    point and authored value or index, so split normals stay split; uniform: the face),
    on Points and curves from the deformation's Jacobian, in each prim's local space.
    Indexed normal primvars are written flattened (their indices blocked). Where the
    element count does not fit the authored interpolation it is inferred from the count
    (vertex, faceVarying, uniform, constant) and a note says so.
Time
    Time-sampled points, and points under animated transforms, are deformed at every
    sample of either (weights are cached, so only changed rest poses re-run the
    network). With ``frames`` (``--animate``) each frame's targets are written as a time
    sample at its time code.
Skinned prims (UsdSkel)
    A prim bound to a Skeleton under a SkelRoot is read where UsdSkel displays it at
    the skeleton's rest pose (linear blend skinning); its deformed points go back to its
    bind space through each point's blended skinning matrix, and the skeleton's rest and
    bind transforms follow the MLS transform at each joint (see ``usd_skel``).
Instancing
    ``UsdGeom.PointInstancer``: instance ``positions`` are moved and ``orientations``
    rotated by the MLS transform at each instance position; prototypes are untouched.
    Native instances (``instanceable = true``): by default each instance root is moved
    rigidly by the MLS transform at its origin (``instancing="transform"``); with
    ``instancing="deinstance"`` the override layer sets ``instanceable = false`` and the
    instance's geometry deforms point by point like any other prim.
Skipped with a note (not an error)
    empty meshes, prims without points or with a non-vector points type, invisible
    prims, prims under a non-invertible transform.
"""

import fnmatch
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .atomic_io import atomic_path, check_not_input, check_outputs
from .bounded_read import check_regular_file
from .errors import AssetError, ControlPointError, OutputError, UsageError

from .assets import check_asset_points
from .mls import best_rotation, transform_normals
from .normals import difference_step, fitted_mesh_normals, jacobian_maps, value_groups
from .obj import fan_triangulate
from .rig import check_temperature
from .usd_skel import joint_frames, moved_skeleton, resolve_rest, rigid_motion, skin_bindings

USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
WRITABLE_SUFFIXES = (".usd", ".usda", ".usdc")
LAYER_METADATA = ("upAxis", "metersPerUnit", "startTimeCode", "endTimeCode",
                  "timeCodesPerSecond", "framesPerSecond", "defaultPrim", "kilogramsPerUnit")
PURPOSES = ("default", "render", "proxy", "guide")
INSTANCING = ("transform", "deinstance")


def _pxr():
    from pxr import Gf, Sdf, Tf, Usd, UsdGeom, Vt
    return Gf, Sdf, Tf, Usd, UsdGeom, Vt


# ----------------------------------------------------------------------------- transforms
def _np_matrix(gf_matrix):
    return np.array(gf_matrix, dtype=np.float64).reshape(4, 4)


def is_affine(m):
    return np.allclose(m[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-12)


def to_world(local, m):
    """Row-vector points (n, 3) through a USD 4×4 matrix (homogeneous divide if projective)."""
    h = local @ m[:3, :3] + m[3, :3]
    if is_affine(m):
        return h
    w = local @ m[:3, 3] + m[3, 3]
    return h / w[:, None]


def to_local(world, m):
    return to_world(world, np.linalg.inv(m))


def invertible(m):
    """Points can be taken back to local space: det of the 3×3 part (affine) or of the
    whole matrix (projective) is far from zero."""
    if not np.isfinite(m).all():
        return False
    part = m[:3, :3] if is_affine(m) else m
    scale = max(float(np.abs(part).max()), 1e-300)
    return abs(np.linalg.det(part)) > 1e-12 * scale ** len(part)


def maps_to_local(maps, m):
    """World-space column-vector linear maps (n, 3, 3) -> the prim's local space, or None
    when the transform's linear part is singular (possible for projective matrices)."""
    a = m[:3, :3].T  # column convention: x_w = A x_l + t
    scale = max(float(np.abs(a).max()), 1e-300)
    if abs(np.linalg.det(a)) <= 1e-12 * scale ** 3:
        return None
    return np.linalg.inv(a) @ maps @ a


# ----------------------------------------------------------------------------- geometry
@dataclass
class PrimGeometry:
    """One deformable thing on the stage."""

    path: str
    kind: str  # "points" | "instancer" | "instance" | "skinned"
    times: list  # time codes to deform (floats) or [None] for the default value
    n: int
    skin: object = None  # usd_skel.SkinBinding for kind "skinned"


@dataclass
class StageGeometry:
    path: str
    stage: object
    prims: list  # of PrimGeometry
    skipped: list = field(default_factory=list)  # (prim path, reason)
    warnings: list = field(default_factory=list)
    points: np.ndarray = None  # (n, 3) world-space rest points of all prims, concatenated


def open_stage(path):
    """Open a composed stage; AssetError for a missing or malformed root layer."""
    _, _, Tf, Usd, _, _ = _pxr()
    p = Path(path)
    check_regular_file(p, AssetError, "USD stage")  # pxr would block on a FIFO
    try:
        stage = Usd.Stage.Open(str(p), Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        raise AssetError(f"{p}: cannot open USD stage ({_first_line(exc)})") from None
    if stage is None:
        raise AssetError(f"{p}: cannot open USD stage")
    return stage


def _first_line(exc):
    for line in str(exc).splitlines():
        line = line.strip()
        if line and not line.startswith(("Error in", "Failed", "--")):
            return line[:200]
    return str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__


def composition_warnings(stage):
    errors = stage.GetCompositionErrors() if hasattr(stage, "GetCompositionErrors") else []
    return [f"composition: {str(e).strip().splitlines()[0][:200]}" for e in errors]


def _selected(path, patterns):
    if not patterns:
        return True
    parts = path.split("/")
    prefixes = ["/".join(parts[:i]) for i in range(2, len(parts) + 1)]
    return any(fnmatch.fnmatchcase(pre, pat) for pat in patterns for pre in prefixes)


def _vec3_array(value):
    """numpy (n, 3) from a Vt array of 3-vectors, or None for any other type."""
    if value is None:
        return None
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.ndim != 2 or arr.shape[1] != 3:
        return None
    return arr


def _time_codes(attr):
    samples = attr.GetTimeSamples()
    return list(samples) if samples else [None]


def _deform_times(prim, attr):
    """Time codes at which a prim's world-space points can change: the samples of its
    points and of every transform above it ([None] when nothing is animated)."""
    _, _, _, _, UsdGeom, _ = _pxr()
    times = set(attr.GetTimeSamples())
    node = prim
    while node and not node.IsPseudoRoot():
        if node.IsA(UsdGeom.Xformable):
            times.update(UsdGeom.Xformable(node).GetTimeSamples())
        node = node.GetParent()
    return sorted(times) if times else [None]


def _usd_time(t):
    _, _, _, Usd, _, _ = _pxr()
    return Usd.TimeCode.Default() if t is None else Usd.TimeCode(t)


def _rest_time(t):
    """The time whose value is the rest pose: a sample, or earliest (default/first sample)."""
    _, _, _, Usd, _, _ = _pxr()
    return Usd.TimeCode.EarliestTime() if t is None else Usd.TimeCode(t)


def _prototype_paths(stage):
    """Paths of PointInstancer prototypes (their geometry is never deformed)."""
    _, _, _, _, UsdGeom, _ = _pxr()
    protos = set()
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.PointInstancer):
            for target in UsdGeom.PointInstancer(prim).GetPrototypesRel().GetTargets():
                protos.add(str(target))
    return protos


def collect_geometry(stage, path="<stage>", prims=None, purposes=None, instancing="transform"):
    """Find what to deform on a composed stage -> StageGeometry (world rest points)."""
    _, _, _, Usd, UsdGeom, _ = _pxr()
    if instancing not in INSTANCING:
        raise UsageError(f"instancing must be one of {', '.join(INSTANCING)}")
    if purposes:
        bad = sorted(set(purposes) - set(PURPOSES))
        if bad:
            raise UsageError(f"unknown purpose(s) {', '.join(bad)} (one of {', '.join(PURPOSES)})")
    geo = StageGeometry(path=str(path), stage=stage, prims=[],
                        warnings=composition_warnings(stage))
    protos = _prototype_paths(stage)
    cache = UsdGeom.XformCache(Usd.TimeCode.EarliestTime())
    chunks = []
    predicate = (Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
                 if instancing == "deinstance" else Usd.PrimDefaultPredicate)
    skins = skin_bindings(stage, predicate)
    it = iter(Usd.PrimRange.Stage(stage, predicate))
    for prim in it:
        p = str(prim.GetPath())
        if any(p == pr or p.startswith(pr + "/") for pr in protos):
            continue
        is_instance = instancing == "transform" and prim.IsInstance()
        is_instancer = prim.IsA(UsdGeom.PointInstancer)
        if not (is_instance or is_instancer or prim.IsA(UsdGeom.PointBased)):
            if prim.IsA(UsdGeom.Gprim) and _selected(p, prims):
                geo.skipped.append((p, f"implicit {prim.GetTypeName()} has no points"))
            continue
        if not _selected(p, prims):
            continue
        img = UsdGeom.Imageable(prim)
        if purposes and img.ComputePurpose() not in purposes:
            continue
        if img.ComputeVisibility(Usd.TimeCode.EarliestTime()) == UsdGeom.Tokens.invisible:
            geo.skipped.append((p, "invisible"))
            continue
        if p in skins and not is_instance:
            world = _skinned_rest(prim, skins[p], cache, geo, path)
            if world is not None:
                chunks.append(world)
            continue
        m = _np_matrix(cache.GetLocalToWorldTransform(prim))
        if not invertible(m):
            geo.skipped.append((p, "non-invertible local-to-world transform"))
            continue
        if is_instance:
            origin = to_world(np.zeros((1, 3)), m)
            geo.prims.append(PrimGeometry(p, "instance", [None], 1))
            chunks.append(origin)
            continue
        attr = (UsdGeom.PointInstancer(prim).GetPositionsAttr() if is_instancer
                else UsdGeom.PointBased(prim).GetPointsAttr())
        value = attr.Get(Usd.TimeCode.EarliestTime())
        local = _vec3_array(value)
        if value is not None and local is None:
            geo.skipped.append((p, f"{attr.GetName()} holds a {type(value).__name__}, "
                                   "not an array of 3-vectors"))
            continue
        if local is None or len(local) == 0:
            geo.skipped.append((p, "no points (empty)"))
            continue
        if not np.isfinite(local).all():
            raise AssetError(f"{path}: prim {p} has NaN or infinite points")
        check_asset_points(local, f"{path}: prim {p}")
        if prim.IsA(UsdGeom.Mesh):
            check_mesh_topology(UsdGeom.Mesh(prim), len(local), f"{path}: prim {p}")
        if not is_affine(m):
            geo.warnings.append(f"{p}: projective local-to-world transform; normals use its "
                                "affine part")
        geo.prims.append(PrimGeometry(p, "instancer" if is_instancer else "points",
                                      _deform_times(prim, attr), len(local)))
        chunks.append(to_world(local, m))
    geo.points = np.vstack(chunks) if chunks else np.zeros((0, 3))
    if not np.isfinite(geo.points).all():
        raise AssetError(f"{path}: transforms map points to NaN or infinity")
    if len(geo.points):
        check_asset_points(geo.points, f"{path}: world-space points")
    return geo


def _skinned_rest(prim, skin, cache, geo, path):
    """World rest points (n, 3) of a skinned prim as UsdSkel displays them, recording it
    in ``geo`` (or why it is skipped); None when skipped."""
    _, _, _, Usd, UsdGeom, _ = _pxr()
    p = skin.path
    if skin.skip:
        geo.skipped.append((p, skin.skip))
        return None
    attr = UsdGeom.PointBased(prim).GetPointsAttr()
    value = attr.Get(Usd.TimeCode.EarliestTime())
    local = _vec3_array(value)
    if value is not None and local is None:
        geo.skipped.append((p, f"points holds a {type(value).__name__}, not an array of "
                               "3-vectors"))
        return None
    if local is None or len(local) == 0:
        geo.skipped.append((p, "no points (empty)"))
        return None
    if not np.isfinite(local).all():
        raise AssetError(f"{path}: prim {p} has NaN or infinite points")
    check_asset_points(local, f"{path}: prim {p}")
    if prim.IsA(UsdGeom.Mesh):
        check_mesh_topology(UsdGeom.Mesh(prim), len(local), f"{path}: prim {p}")
    skel_prim = prim.GetStage().GetPrimAtPath(skin.skeleton)
    k = _np_matrix(cache.GetLocalToWorldTransform(skel_prim))
    why = resolve_rest(skin, len(local), Usd.TimeCode.EarliestTime(), k)
    if why:
        geo.skipped.append((p, f"skinned by {skin.skeleton}: {why}"))
        return None
    geo.prims.append(PrimGeometry(p, "skinned", _time_codes(attr), len(local), skin=skin))
    return skin.to_world(local)


def check_mesh_topology(mesh, n_points, where):
    """AssetError unless the mesh's faceVertexCounts/faceVertexIndices are consistent
    (counts >= 0 summing to the number of indices) and every index names one of the
    ``n_points`` points; checked at every authored time, before anything indexes with them."""
    _, _, _, Usd, _, _ = _pxr()
    counts_attr, indices_attr = mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr()
    times = [Usd.TimeCode.Default()] + [Usd.TimeCode(t) for t in
                                        sorted(set(counts_attr.GetTimeSamples())
                                               | set(indices_attr.GetTimeSamples()))]
    for tc in times:
        counts = np.asarray(counts_attr.Get(tc) or [], dtype=np.int64)
        indices = np.asarray(indices_attr.Get(tc) or [], dtype=np.int64)
        when = "" if tc.IsDefault() else f" at time {tc.GetValue():g}"
        if len(counts) and counts.min() < 0:
            raise AssetError(f"{where}: faceVertexCounts holds a negative count{when}")
        if int(counts.sum()) != len(indices):
            raise AssetError(f"{where}: faceVertexCounts sum to {int(counts.sum())} but "
                             f"faceVertexIndices has {len(indices)} entries{when}")
        if len(indices) and (indices.min() < 0 or indices.max() >= n_points):
            bad = int(indices.min()) if indices.min() < 0 else int(indices.max())
            raise AssetError(f"{where}: faceVertexIndices refers to point {bad} but the mesh "
                             f"has {n_points} points{when}")


def _nothing_to_deform(path, geo, filtered):
    why = "; ".join(f"{p}: {r}" for p, r in geo.skipped[:3])
    more = f" and {len(geo.skipped) - 3} more" if len(geo.skipped) > 3 else ""
    return (f"{path}: no deformable geometry (no PointBased prims with points"
            + (" matching the filters" if filtered else "") + ")"
            + (f"; skipped {why}{more}" if why else ""))


def load_stage_points(path, prims=None, purposes=None, instancing="transform"):
    """Open a stage and collect its geometry (training and fingerprints use ``.points``)."""
    stage = open_stage(path)
    geo = collect_geometry(stage, path, prims=prims, purposes=purposes, instancing=instancing)
    if not len(geo.points):
        raise AssetError(_nothing_to_deform(path, geo, prims or purposes))
    return geo


def stage_triangles(geo):
    """Triangles of every Mesh prim in ``geo``, fan-triangulated at the rest time, as
    indices into ``geo.points`` (t, 3) int. Non-mesh prims and meshes whose topology does
    not fit their points add none (the surface objective then sees their points only)."""
    _, _, _, Usd, UsdGeom, _ = _pxr()
    out, offset = [], 0
    for pg in geo.prims:
        prim = geo.stage.GetPrimAtPath(pg.path)
        if pg.kind in ("points", "skinned") and prim.IsA(UsdGeom.Mesh):
            mesh = UsdGeom.Mesh(prim)
            t = Usd.TimeCode.EarliestTime()
            counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(t) or [], dtype=np.int64)
            corners = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(t) or [], dtype=np.int64)
            if (len(counts) and (counts >= 0).all() and int(counts.sum()) == len(corners)
                    and len(corners) and corners.min() >= 0 and corners.max() < pg.n):
                out.append(fan_triangulate(counts, corners) + offset)
        offset += pg.n
    return np.vstack(out) if out else np.zeros((0, 3), dtype=np.int64)


# ----------------------------------------------------------------------------- writing
@dataclass
class UsdDeformReport:
    input: str
    output: str
    prims: int
    points: int
    mode: str
    temperature: float
    frames: int
    flatten: bool
    instancing: str
    max_displacement: float
    seconds: float
    deformed: list = field(default_factory=list)  # prim paths
    skinned: list = field(default_factory=list)  # skinned prim paths (read at the rest pose)
    skeletons: list = field(default_factory=list)  # skeletons whose joints were moved
    skipped: list = field(default_factory=list)  # [path, reason]
    warnings: list = field(default_factory=list)

    def as_dict(self):
        return asdict(self)

    def summary(self):
        extra = f", {self.frames} frames" if self.frames > 1 else ""
        if self.skinned:
            extra += f", {len(self.skinned)} skinned"
        return (f"{self.input} -> {self.output}: {self.prims} prims, {self.points} points, "
                f"{self.mode} MLS at T={self.temperature:g}{extra}; max displacement "
                f"{self.max_displacement:.4g}; {len(self.skipped)} skipped; "
                f"{'flattened' if self.flatten else 'override layer'}; {self.seconds:.2f} s")


def _as_vt(template, array):
    """A Vt array of the same type as ``template`` holding ``array``."""
    dtype = np.array(template).dtype if len(template) else np.float32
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


def _write_normals(prim, dst_prim, maps_local, times_written, UsdGeom, notes, points_local):
    """Read rest normals from ``prim`` (source stage), write them to ``dst_prim``.

    points_local : {time: (rest, deformed) local points}: mesh normals are refitted from
    the faces; other prims use the per-point maps (for point clouds, Jacobian maps).
    """
    attr, primvar, interp = _normals_target(prim, UsdGeom)
    if attr is None:
        return
    dst_attr = dst_prim.GetAttribute(attr.GetName())
    indexed = primvar is not None and primvar.IsIndexed()
    for t in times_written:
        ut = _usd_time(t)
        if indexed:
            value = primvar.ComputeFlattened(_rest_time(t))
        else:
            value = attr.Get(_rest_time(t))
        normals = _vec3_array(value)
        if normals is None or not len(normals):
            return
        owner, note, used, faces = _element_points(prim, len(normals), interp,
                                                   len(maps_local[t]), UsdGeom)
        if note and note not in notes:
            notes.append(note)
        if owner is None:
            return
        maps = maps_local[t]
        per = maps[owner] if owner[0] >= 0 else np.broadcast_to(maps.mean(axis=0), (1, 3, 3))
        out = transform_normals(normals, per)
        if faces is not None and t in points_local:
            element_index = (np.array(primvar.GetIndices(_rest_time(t)), dtype=np.int64)
                             if indexed and used == "faceVarying" else None)
            if element_index is not None and len(element_index) != len(normals):
                element_index = None
            groups, corner_groups = _normal_groups(used, faces, normals, element_index)
            rest, moved = points_local[t]
            out = fitted_mesh_normals(normals, groups, corner_groups, faces[0], faces[1],
                                      rest, moved, out)
        dst_attr.Set(_as_vt(value, out), ut)
        if indexed:
            dst_prim.GetAttribute(attr.GetName() + ":indices").Block()


def _quat_multiply(a, b):
    """Hamilton products of (n, 4) quaternions stored (w, x, y, z)."""
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=1)


def matrix_to_quaternion(r):
    """Rotation matrices (n, 3, 3) -> unit quaternions (n, 4) as (w, x, y, z)."""
    from .mls import _horn_matrix, _quaternion_eigh
    # The rotation maximising tr(Rᵀ M) for M = R is R itself: reuse Horn's matrix with
    # S = Rᵀ, whose top eigenvector is exactly R's quaternion.
    return _quaternion_eigh(_horn_matrix(np.swapaxes(r, 1, 2)))


def _nearest_rotation(m):
    """Closest proper rotation to each (n, 3, 3) matrix."""
    return best_rotation(np.swapaxes(m, 1, 2))


class _StageWriter:
    """Authors the deformation into an override layer over the input stage."""

    def __init__(self, path, prims, purposes, instancing):
        Gf, Sdf, Tf, Usd, UsdGeom, Vt = _pxr()
        self.input = Path(path).resolve()
        # Keep the source stage alive: layer handles expire with the last stage using them.
        self.source = open_stage(path)
        self.root = self.source.GetRootLayer()
        self.layer = Sdf.Layer.CreateAnonymous("neuralmls_override.usda")
        self.root_identifier = self.root.identifier
        self.layer.subLayerPaths.append(self.root_identifier)
        for key in LAYER_METADATA:
            if self.root.pseudoRoot.HasInfo(key):
                self.layer.pseudoRoot.SetInfo(key, self.root.pseudoRoot.GetInfo(key))
        self.stage = Usd.Stage.Open(self.layer, Usd.Stage.LoadAll)
        self.stage.SetEditTarget(Usd.EditTarget(self.layer))
        if instancing == "deinstance":
            for prim in list(self.stage.Traverse()):
                if prim.IsInstance() and _selected(str(prim.GetPath()), prims):
                    prim.SetInstanceable(False)
        self.geo = collect_geometry(self.source, path, prims=prims, purposes=purposes,
                                    instancing=instancing)

    def author_metadata(self, info, frames):
        data = dict(self.layer.customLayerData)
        data["neuralmls"] = info
        self.layer.customLayerData = data
        self.layer.documentation = f"NeuralMLS deformation of {self.input.name}"
        if frames:
            times = list(frames)
            start = min(times + ([self.layer.startTimeCode] if self.layer.HasStartTimeCode() else []))
            end = max(times + ([self.layer.endTimeCode] if self.layer.HasEndTimeCode() else []))
            self.layer.startTimeCode, self.layer.endTimeCode = start, end

    def save(self, output, flatten):
        """Write the override layer (or the flattened stage) atomically. A failed write (a
        full disk, a file size limit) is an OutputError with pxr's reason in one line."""
        _, Sdf, Tf, _, _, _ = _pxr()
        output = Path(output)
        with atomic_path(output) as tmp:
            try:
                if flatten:
                    flat = self.stage.Flatten()
                    relative_asset_paths(flat, self.source, output.resolve().parent)
                    ok = flat.Export(str(tmp))
                else:
                    # The relative sublayer path is authored on a detached copy: set on the
                    # live layer, the open stage would recompose and resolve it against the
                    # working folder (an anonymous layer has no folder of its own).
                    rel = os.path.relpath(self.input, output.resolve().parent)
                    copy = Sdf.Layer.CreateAnonymous(output.name)
                    copy.TransferContent(self.layer)
                    copy.subLayerPaths[0] = Path(rel).as_posix()
                    ok = copy.Export(str(tmp))
            except Tf.ErrorException as exc:
                raise OutputError(f"{output}: cannot write: {_pxr_reason(exc)}") from None
            if not ok:
                raise OutputError(f"{output}: USD could not write the layer")


def _pxr_reason(exc):
    """The first diagnostic of a pxr ErrorException, without pxr's source locations."""
    import re
    for line in str(exc).splitlines():
        m = re.search(r"^\s*Error in .* : '(.*)'\s*$", line)
        if m:
            return m.group(1)[:200]
    return _first_line(exc)


def relative_asset_paths(flat, source, folder):
    """Re-author, in the flattened layer ``flat``, the asset paths that were relative in
    ``source``'s layers (Flatten anchors them to absolute paths) as paths relative to
    ``folder`` (the output's), so the file resolves its textures and other assets from
    where it is written; absolute and URI paths stay as authored."""
    from pxr import UsdUtils
    anchored = {}

    def record(layer):
        def fn(asset):
            if asset and not os.path.isabs(asset) and "://" not in asset and ":" not in asset[:2]:
                absolute = layer.ComputeAbsolutePath(asset)
                if absolute and os.path.isabs(absolute):
                    anchored[absolute] = asset
            return asset
        return fn

    for layer in source.GetUsedLayers():
        if not layer.anonymous:
            UsdUtils.ModifyAssetPaths(layer, record(layer))
    if not anchored:
        return

    def rebase(asset):
        if asset not in anchored:
            return asset
        outer, bracket, inner = asset.partition("[")  # package paths: a.usdz[tex.png]
        return Path(os.path.relpath(outer, folder)).as_posix() + bracket + inner

    UsdUtils.ModifyAssetPaths(flat, rebase)


def deform_usd(rig, path, targets=None, output=None, temperature=None, mode=None,
               frames=None, flatten=False, prims=None, purposes=None, instancing="transform",
               force=False):
    """Deform a USD stage with ``rig`` and write an override layer (or a flattened stage).

    targets : (k, 3) or {name: xyz} - one static deformation; or
    frames : list of (time code, targets) - one time sample per frame (``--animate``)
    prims : fnmatch patterns of prim paths; purposes : subset of PURPOSES
    instancing : "transform" (move native instances rigidly) or "deinstance"
    returns : UsdDeformReport
    """
    _, _, _, Usd, UsdGeom, _ = _pxr()
    start = time.perf_counter()
    if Path(output).suffix.lower() not in WRITABLE_SUFFIXES:
        raise UsageError(f"{output}: USD output must end in {', '.join(WRITABLE_SUFFIXES)}")
    check_not_input(output, [path] + ([rig.path] if rig.path else []), allow=force)
    t = check_temperature(rig.default_temperature if temperature is None else temperature)
    mode = rig.default_mode if mode is None else mode
    if (targets is None) == (frames is None):
        raise UsageError("give either targets or frames")
    frame_list = ([(float(tc), rig.targets(tg)) for tc, tg in frames] if frames is not None
                  else [(None, rig.targets(targets))])
    if not frame_list:
        raise ControlPointError(f"{path}: the animation has no frames")

    writer = _StageWriter(path, prims, purposes, instancing)
    layers = [lay.realPath for lay in writer.source.GetUsedLayers() if lay.realPath]
    check_outputs([output], layers, replaceable=[path] if force else [])
    geo = writer.geo
    warnings = list(geo.warnings)
    if geo.prims:
        warnings += rig.fingerprint_warnings(geo.points, label=str(path))
    else:
        warnings.append(_nothing_to_deform(path, geo, prims or purposes).split(": ", 1)[1]
                        + "; the output layer holds no overrides")
    notes = []
    cache = {}
    max_disp = 0.0
    deformed = []
    for pg in geo.prims:
        prim = writer.source.GetPrimAtPath(pg.path)
        dst = writer.stage.GetPrimAtPath(pg.path)
        written_maps, written_points = {}, {}
        for frame_time, q in frame_list:
            times = [frame_time] if frame_time is not None else pg.times
            for tc in times:
                rest_t = _rest_time(tc)
                key = tc
                if pg.kind == "skinned":
                    disp = _deform_skinned(rig, prim, dst, pg, q, t, mode, tc, rest_t,
                                           written_maps, notes, written_points)
                    max_disp = max(max_disp, disp)
                    continue
                if tc not in cache:
                    cache[tc] = UsdGeom.XformCache(rest_t)
                m = _np_matrix(cache[tc].GetLocalToWorldTransform(prim))
                if not invertible(m):
                    notes.append(f"{pg.path}: non-invertible transform at time {tc}; skipped")
                    continue
                disp = _deform_prim(rig, prim, dst, pg, m, q, t, mode, tc, rest_t,
                                    written_maps, key, written_points)
                max_disp = max(max_disp, disp)
        if pg.kind in ("points", "skinned") and written_maps:
            _write_normals(prim, dst, written_maps, list(written_maps), UsdGeom, notes,
                           written_points)
        elif pg.kind == "points" and _normals_target(prim, UsdGeom)[0] is not None:
            notes.append(f"{pg.path}: normals left unchanged (singular linear part of a "
                         "projective transform)")
        deformed.append(pg.path)
    skinned = [pg for pg in geo.prims if pg.kind == "skinned"]
    skeletons = _move_skeletons(rig, writer, skinned, frame_list, t, mode, notes)
    restored = _restore_leaks(writer.source, writer.stage, deformed, _time_codes)
    if restored:
        notes.append(f"kept {len(restored)} prim(s) that were not selected at their rest pose "
                     f"although they reference deformed ones (e.g. {restored[0]})")
    info = {"rig_sha256": rig.sha256, "rig": os.path.basename(rig.path or ""),
            "temperature": t, "mode": mode, "frames": len(frame_list),
            "instancing": instancing}
    writer.author_metadata(info, [f for f, _ in frame_list if f is not None])
    writer.save(output, flatten)
    return UsdDeformReport(
        input=str(path), output=str(output), prims=len(deformed), points=len(geo.points),
        mode=mode, temperature=t, frames=len(frame_list), flatten=bool(flatten),
        instancing=instancing, max_displacement=max_disp,
        seconds=time.perf_counter() - start, deformed=deformed,
        skinned=[pg.path for pg in skinned], skeletons=skeletons,
        skipped=[list(s) for s in geo.skipped], warnings=warnings + notes)


def _deform_prim(rig, prim, dst, pg, m, q, t, mode, tc, rest_t, written_maps, key,
                 written_points):
    """Deform one prim at one time code: rest values come from ``prim`` (the untouched
    source stage, so opinions already authored elsewhere - e.g. on a prim that this one
    references - never leak in), results go to ``dst`` (the override stage).
    Returns the largest world displacement."""
    Gf, Sdf, _, Usd, UsdGeom, Vt = _pxr()
    ut = _usd_time(tc)
    if pg.kind == "instance":
        origin = to_world(np.zeros((1, 3)), m)
        moved, lin = rig.deform(origin, q, temperature=t, mode=mode, return_transforms=True)
        parent = _np_matrix(UsdGeom.XformCache(rest_t).GetParentToWorldTransform(prim))
        resets = UsdGeom.Xformable(prim).GetResetXformStack()
        _set_instance_transform(dst, m, parent, resets, origin[0], moved[0], lin[0], ut)
        return float(np.linalg.norm(moved - origin))
    if pg.kind == "instancer":
        inst = UsdGeom.PointInstancer(prim)
        out = UsdGeom.PointInstancer(dst)
        value = inst.GetPositionsAttr().Get(rest_t)
        local = _vec3_array(value)
        world = to_world(local, m)
        moved, lin = rig.deform(world, q, temperature=t, mode=mode, return_transforms=True)
        out.GetPositionsAttr().Set(_as_vt(value, to_local(moved, m)), ut)
        orient = inst.GetOrientationsAttr().Get(rest_t)
        local_maps = maps_to_local(lin, m)
        rot_local = _nearest_rotation(local_maps if local_maps is not None else lin)
        dq = matrix_to_quaternion(rot_local)
        if orient is not None and len(orient) == len(local):
            cur = np.array(orient, dtype=np.float64)[:, [3, 0, 1, 2]]  # Vt stores (i, j, k, w)
            new = _quat_multiply(dq, cur)
            out.GetOrientationsAttr().Set(_as_vt(orient, new[:, [1, 2, 3, 0]]), ut)
        else:
            out.GetOrientationsAttr().Set(Vt.QuathArray.FromNumpy(
                np.ascontiguousarray(dq[:, [1, 2, 3, 0]], dtype=np.float16)), ut)
        _set_extent(dst, ut, UsdGeom)
        return float(np.linalg.norm(moved - world, axis=1).max())
    value = UsdGeom.PointBased(prim).GetPointsAttr().Get(rest_t)
    local = _vec3_array(value)
    if local is None or len(local) != pg.n:
        return 0.0
    world = check_asset_points(to_world(local, m), f"{pg.path} at time {tc}")
    moved, lin = rig.deform(world, q, temperature=t, mode=mode, return_transforms=True)
    moved_local = to_local(moved, m)
    UsdGeom.PointBased(dst).GetPointsAttr().Set(_as_vt(value, moved_local), ut)
    if not prim.IsA(UsdGeom.Mesh):  # points or curves: normals follow the Jacobian
        lin = _jacobian_world_maps(rig, prim, world, lin, m, q, t, mode, rest_t, UsdGeom)
    local_maps = maps_to_local(lin, m)
    if local_maps is not None:
        written_maps[key] = local_maps
        written_points[key] = (local, moved_local)
    _set_extent(dst, ut, UsdGeom)
    return float(np.linalg.norm(moved - world, axis=1).max())


def _deform_skinned(rig, prim, dst, pg, q, t, mode, tc, rest_t, written_maps, notes,
                    written_points):
    """Deform a skinned prim at its displayed rest pose; the result goes back to its bind
    space through each point's inverse skinning matrix. Returns the largest displacement."""
    _, _, _, _, UsdGeom, _ = _pxr()
    value = UsdGeom.PointBased(prim).GetPointsAttr().Get(rest_t)
    local = _vec3_array(value)
    if local is None or len(local) != pg.n:
        return 0.0
    world = pg.skin.to_world(local)
    moved, lin = rig.deform(world, q, temperature=t, mode=mode, return_transforms=True)
    bind, ok = pg.skin.to_bind(moved)
    if not ok.all():
        bind[~ok] = local[~ok]
        notes.append(f"{pg.path}: {int((~ok).sum())} point(s) with a singular skinning matrix "
                     "kept at rest")
    ut = _usd_time(tc)
    UsdGeom.PointBased(dst).GetPointsAttr().Set(_as_vt(value, bind), ut)
    written_maps[tc] = pg.skin.maps_to_bind(lin)
    written_points[tc] = (local, bind)  # normals are refitted in bind space
    _set_extent(dst, ut, UsdGeom)
    return float(np.linalg.norm(moved - world, axis=1)[ok].max(initial=0.0))


def _move_skeletons(rig, writer, skinned, frame_list, t, mode, notes):
    """Move each skeleton of the deformed skinned prims: every joint's rest and bind
    transform by the rigid part of the MLS transform at the joint's rest position.
    Returns the skeleton paths moved."""
    Gf, _, _, Usd, UsdGeom, Vt = _pxr()
    from pxr import UsdSkel
    by_skeleton = {}
    for pg in skinned:
        by_skeleton.setdefault(pg.skin.skeleton, pg.skin.skel_query)
    if not by_skeleton:
        return []
    if len(frame_list) > 1 or frame_list[0][0] is not None:
        notes.append(f"skeleton(s) {', '.join(sorted(by_skeleton))} kept at their rest pose: "
                     "rest and bind transforms are uniform (one value, no time samples); the "
                     "skinned points carry each frame")
        return []
    q = frame_list[0][1]
    rest_t = Usd.TimeCode.EarliestTime()
    cache = UsdGeom.XformCache(rest_t)
    moved_paths = []
    for skel_path, skel_query in sorted(by_skeleton.items()):
        k = _np_matrix(cache.GetLocalToWorldTransform(writer.source.GetPrimAtPath(skel_path)))
        rest, bind = joint_frames(skel_query, rest_t)
        if not len(rest) or not invertible(k):
            continue
        origins = to_world(rest[:, 3, :3], k)
        moved, lin = rig.deform(origins, q, temperature=t, mode=mode, return_transforms=True)
        motion = rigid_motion(origins, moved, _nearest_rotation(lin))
        parents = np.array(skel_query.GetTopology().GetParentIndices(), dtype=np.int64)
        local, new_bind = moved_skeleton(rest, bind, parents, motion, k)
        dst = UsdSkel.Skeleton(writer.stage.GetPrimAtPath(skel_path))
        dst.GetRestTransformsAttr().Set(Vt.Matrix4dArray.FromNumpy(local))
        dst.GetBindTransformsAttr().Set(Vt.Matrix4dArray.FromNumpy(new_bind))
        moved_paths.append(skel_path)
    return moved_paths


def _jacobian_world_maps(rig, prim, world, lin, m, q, t, mode, rest_t, UsdGeom):
    """World-space maps whose normal transform follows the deformed surface (for prims
    with one authored normal per point and no faces), else ``lin`` unchanged."""
    attr, primvar, _ = _normals_target(prim, UsdGeom)
    if attr is None:
        return lin
    value = (primvar.ComputeFlattened(rest_t) if primvar is not None and primvar.IsIndexed()
             else attr.Get(rest_t))
    normals = _vec3_array(value)
    a = m[:3, :3].T  # column convention: x_w = A x_l + t, normals go by A⁻ᵀ
    if normals is None or len(normals) != len(world) or abs(np.linalg.det(a)) < 1e-300:
        return lin
    world_normals = normals @ np.linalg.inv(a)
    return jacobian_maps(world, world_normals,
                         lambda x: rig.deform(x, q, temperature=t, mode=mode), lin,
                         difference_step(world))


def _set_extent(prim, ut, UsdGeom):
    boundable = UsdGeom.Boundable(prim)
    extent = UsdGeom.Boundable.ComputeExtentFromPlugins(boundable, ut)
    if extent is not None:
        boundable.GetExtentAttr().Set(extent, ut)


def _set_instance_transform(dst, m, parent, resets, origin, moved, lin, ut):
    """Move an instance root rigidly: world' = world · T(-o) · Rᵀ · T(o')."""
    Gf, Sdf, _, _, _, _ = _pxr()
    rot = _nearest_rotation(lin[None])[0]
    r4 = np.eye(4)
    r4[:3, :3] = rot.T  # row-vector convention
    r4[3, :3] = moved - origin @ rot.T
    world_new = m @ r4
    local_new = world_new if resets else world_new @ np.linalg.inv(parent)
    attr = dst.CreateAttribute("xformOp:transform:neuralmls", Sdf.ValueTypeNames.Matrix4d)
    attr.Set(Gf.Matrix4d(local_new.tolist()), ut)
    order = (["!resetXformStack!"] if resets else []) + ["xformOp:transform:neuralmls"]
    order_attr = dst.GetAttribute("xformOpOrder") or dst.CreateAttribute(
        "xformOpOrder", Sdf.ValueTypeNames.TokenArray, variability=Sdf.VariabilityUniform)
    order_attr.Set(order)


def _restore_leaks(source, stage, deformed, times_of):
    """Re-author source values on prims we did not deform whose points changed anyway
    (an opinion we wrote reached them through an internal reference or inherit)."""
    _, _, _, Usd, UsdGeom, _ = _pxr()
    restored = []
    done = set(deformed)
    for prim in source.Traverse():
        path = str(prim.GetPath())
        if path in done or not prim.IsA(UsdGeom.PointBased):
            continue
        dst = stage.GetPrimAtPath(path)
        if not dst:
            continue
        changed = False
        for name in ("points", "extent", "normals", "primvars:normals"):
            a, b = prim.GetAttribute(name), dst.GetAttribute(name)
            if not a or not a.HasValue():
                continue
            for tc in times_of(a):
                ut = _usd_time(tc)
                va, vb = a.Get(ut), b.Get(ut)
                if va is not None and (vb is None or not np.array_equal(np.array(va), np.array(vb))):
                    b.Set(va, ut)
                    changed = True
        if changed:
            restored.append(path)
    return restored


# ----------------------------------------------------------------------------- animation file
def load_frames(spec, names, positions):
    """Frames for ``--animate``: a deformation file whose deformations carry a ``time``.

    Returns [(time code, (k, 3) targets)] sorted by time.
    """
    from .control_points import parse_control_points, read_json, split_deformation_spec
    path, name = split_deformation_spec(spec)
    if name:
        raise ControlPointError(f"{spec}: --animate uses every deformation in the file; "
                                "drop ':NAME'")
    data = read_json(path)
    raw = data.get("deformations") if isinstance(data, dict) else None
    if not isinstance(raw, list) or not raw:
        raise ControlPointError(f"{path}: --animate needs a 'deformations' list with a 'time' "
                                "on each")
    cpf = parse_control_points(data, path=str(path), require_points=False)
    if cpf.k and set(cpf.names) != set(names):
        raise ControlPointError(f"{path}: control-point names differ from the rig's")
    frames = []
    for i, (entry, deformation) in enumerate(zip(raw, cpf.deformations, strict=True)):
        tc = entry.get("time") if isinstance(entry, dict) else None
        if not isinstance(tc, (int, float)) or isinstance(tc, bool) or not math.isfinite(tc):
            raise ControlPointError(f"{path}: deformations[{i}] ('{deformation.name}') needs a "
                                    "finite numeric 'time' (time code) for --animate")
        frames.append((float(tc), deformation.resolve(names, positions, source=str(path))))
    times = [f[0] for f in frames]
    if len(set(times)) != len(times):
        raise ControlPointError(f"{path}: two deformations share a time code")
    return sorted(frames, key=lambda f: f[0])


def deform_usd_cli(rig, args, console):
    """``neuralmls deform`` for USD inputs."""
    from .control_points import load_deformation
    name = None
    if args.animate:
        frames = load_frames(args.deformation, rig.names, rig.control_points)
        targets = None
    else:
        notes = []
        deformation, targets = load_deformation(args.deformation, rig.names, rig.control_points,
                                                warnings=notes)
        for note in notes:
            console.warn(note)
        frames, name = None, deformation.name
    report = deform_usd(rig, args.asset, targets=targets, output=args.output,
                        temperature=args.temperature, mode=args.mode, frames=frames,
                        flatten=args.flatten, prims=args.prim, purposes=args.purpose,
                        instancing=getattr(args, "instancing", "transform"), force=args.force)
    for w in report.warnings:
        console.warn(w)
    for p in report.skinned:
        console.info(f"  skinned {p}: deformed at its skeleton's rest pose")
    for p, why in report.skipped:
        console.info(f"  skipped {p}: {why}")
    console.result({"deformation": name, **report.as_dict()}, report.summary())
    return 0
