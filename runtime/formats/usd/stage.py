"""USD stages, reading: the composed geometry to deform, in world space.

Every ``UsdGeom.PointBased`` prim of the composed stage (Mesh, Points, BasisCurves, ...)
that is active, loaded and visible, optionally narrowed by prim path patterns and purpose;
PointInstancers (their instance positions), native instance roots (their origins) and
skinned prims (at the skeleton's rest pose, :mod:`.usd_skel`). Points go to the rig's
space (the stage's world space) through each prim's local-to-world transform.
"""

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...bounded_read import check_regular_file
from ...errors import AssetError
from ...transforms import invertible, is_affine, np_matrix, to_world
from ..base import check_asset_points, fan_triangulate
from ..scene_common import selected as _selected
from .skel import resolve_rest, skin_bindings

def _pxr():
    from pxr import Gf, Sdf, Tf, Usd, UsdGeom, Vt
    return Gf, Sdf, Tf, Usd, UsdGeom, Vt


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
        raise AssetError(f"{p}: cannot open USD stage ({_pxr_first_line(exc)})") from None
    if stage is None:
        raise AssetError(f"{p}: cannot open USD stage")
    return stage


def _pxr_first_line(exc):
    for line in str(exc).splitlines():
        line = line.strip()
        if line and not line.startswith(("Error in", "Failed", "--")):
            return line[:200]
    return str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__


def composition_warnings(stage):
    errors = stage.GetCompositionErrors() if hasattr(stage, "GetCompositionErrors") else []
    return [f"composition: {str(e).strip().splitlines()[0][:200]}" for e in errors]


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
    """Find what to deform on a composed stage -> StageGeometry (world rest points).
    (prims, purposes and instancing are checked by the format: AssetOptions.)"""
    _, _, _, Usd, UsdGeom, _ = _pxr()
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
        m = np_matrix(cache.GetLocalToWorldTransform(prim))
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
    k = np_matrix(cache.GetLocalToWorldTransform(skel_prim))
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
