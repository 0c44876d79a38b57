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
    bind transforms follow the MLS transform at each joint (see :mod:`.skel`).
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

import os
from pathlib import Path

import numpy as np

from ... import mls
from ...atomic_io import atomic_path
from ...errors import AssetError, OutputError
from ...normals import prefetch as prefetch_normal_sums
from ...transforms import (invertible, linear_invertible, maps_to_local, nearest_rotation, np_matrix,
                           to_local, to_world)
from ..base import (ALL_MAPS, INSTANCING, MAPS_AT_POINTS, NOTHING, PURPOSES, Asset, AssetOptions,
                    Format, FormatOption, Needs, Sample, check_asset_points)
from ..scene_common import PRIM
from .package import is_package, write_package
from .normals import _as_vt, _normals_target, _write_normals
from .layer import (_restore_leaks, _set_extent, _set_instance_transform, _set_instancer,
                    relative_asset_paths)
from .skel import joint_frames, moved_skeleton, rigid_motion
from .stage import (_nothing_to_deform, _pxr_first_line, _pxr, _rest_time, _selected,
                        _time_codes, _usd_time, _vec3_array, collect_geometry, open_stage,
                        stage_triangles)

SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
# A root layer this large holds ~100k points or more (a crate Mesh with normals takes ~37
# bytes a point): MLS and the normals' refit will run compiled kernels.
PREFETCH_MIN_BYTES = 4 << 20
_EYE4 = np.eye(4)
WRITABLE_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")  # .usdz: a flattened package
LAYER_METADATA = ("upAxis", "metersPerUnit", "startTimeCode", "endTimeCode",
                  "timeCodesPerSecond", "framesPerSecond", "defaultPrim", "kilogramsPerUnit")


class UsdAsset(Asset):
    """A composed stage: one piece per deformable prim (see the module docstring).

    geo : StageGeometry of the source stage; the override layer and its stage are made
    when the first sample is asked for (training and previews only read)."""

    def __init__(self, path, options):
        super().__init__(path=str(path))
        self.options = options
        self.packaged = False  # written as a .usdz package (set by write)
        self.input = Path(path).resolve()
        # Keep the source stage alive: layer handles expire with the last stage using them.
        self.source = open_stage(path)
        self.geo = collect_geometry(self.source, path, prims=options.prims,
                                    purposes=options.purposes, instancing=options.instancing)
        self.points = self.geo.points
        self.pieces = [pg.path for pg in self.geo.prims]
        self.warnings = list(self.geo.warnings)
        self.skipped = self.geo.skipped
        if not self.geo.prims:
            self.empty_reason = _nothing_to_deform(path, self.geo,
                                                   options.prims or options.purposes)
            self.warnings.append(self.empty_reason.split(": ", 1)[1]
                                 + "; the output layer holds no overrides")
        self.layer = self.stage = None
        self._normals_done = set()  # prim paths whose normals were refitted at some time
        self._xforms = {}
        self.skeletons = []

    # ------------------------------------------------------------------ reading
    def triangles(self):
        return stage_triangles(self.geo)

    def inputs(self):
        return [self.path] + [lay.realPath for lay in self.source.GetUsedLayers()
                              if lay.realPath]

    def _override_stage(self):
        """The anonymous override layer over the input's root layer, and its stage."""
        if self.stage is None:
            _, Sdf, _, Usd, _, _ = _pxr()
            root = self.source.GetRootLayer()
            self.layer = Sdf.Layer.CreateAnonymous("neuralmls_override.usda")
            self.layer.subLayerPaths.append(root.identifier)
            for key in LAYER_METADATA:
                if root.pseudoRoot.HasInfo(key):
                    self.layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
            self.stage = Usd.Stage.Open(self.layer, Usd.Stage.LoadAll)
            self.stage.SetEditTarget(Usd.EditTarget(self.layer))
            if self.options.instancing == "deinstance":
                for prim in list(self.stage.Traverse()):
                    if prim.IsInstance() and _selected(str(prim.GetPath()), self.options.prims):
                        prim.SetInstanceable(False)
        return self.stage

    def _xform(self, tc):
        """UsdGeom.XformCache at the rest value of time ``tc``."""
        if tc not in self._xforms:
            _, _, _, _, UsdGeom, _ = _pxr()
            self._xforms[tc] = UsdGeom.XformCache(_rest_time(tc))
        return self._xforms[tc]

    def samples(self, time=None):
        """Each prim at ``time`` (a frame), or at each of its own time samples (None).
        Rest values come from the untouched source stage, so opinions authored on the
        override stage (e.g. on a prim this one references) never leak in."""
        stage = self._override_stage()
        for pg in self.geo.prims:
            prim, dst = self.source.GetPrimAtPath(pg.path), stage.GetPrimAtPath(pg.path)
            for tc in ([time] if time is not None else pg.times):
                sample = self._sample(pg, prim, dst, tc)
                if sample is not None:
                    yield sample
        yield from self._skeleton_samples(time)

    def _sample(self, pg, prim, dst, tc):
        _, _, _, _, UsdGeom, _ = _pxr()
        rest_t, ut = _rest_time(tc), _usd_time(tc)
        is_mesh = prim.IsA(UsdGeom.Mesh)
        has_normals = _normals_target(prim, UsdGeom)[0] is not None  # else: no maps wanted
        if pg.kind == "skinned":
            value = UsdGeom.PointBased(prim).GetPointsAttr().Get(rest_t)
            local = _vec3_array(value)
            if local is None or len(local) != pg.n:
                return None

            def accept_skinned(moved, lin):
                bind, ok = pg.skin.to_bind(moved)
                if not ok.all():
                    bind[~ok] = local[~ok]
                    self.warnings.append(f"{pg.path}: {int((~ok).sum())} point(s) with a "
                                         "singular skinning matrix kept at rest")
                UsdGeom.PointBased(dst).GetPointsAttr().Set(_as_vt(value, bind), ut)
                _set_extent(dst, ut, UsdGeom)
                if lin is not None:  # normals are refitted in bind space
                    _write_normals(prim, dst, tc, _maps_in(lin, pg.skin.maps_to_bind),
                                   (local, bind), UsdGeom, self.warnings)
            return Sample(pg.path, tc, pg.skin.to_world(local), accept_skinned,
                          needs=_needs(has_normals, is_mesh))
        m = np_matrix(self._xform(tc).GetLocalToWorldTransform(prim))
        if not invertible(m):
            self.warnings.append(f"{pg.path}: non-invertible transform at time {tc}; skipped")
            return None
        if pg.kind == "instance":
            parent = np_matrix(self._xform(tc).GetParentToWorldTransform(prim))
            resets = UsdGeom.Xformable(prim).GetResetXformStack()
            origin = to_world(np.zeros((1, 3)), m)

            def accept_instance(moved, lin):
                _set_instance_transform(dst, m, parent, resets, origin[0], moved[0], lin[0], ut)
            return Sample(pg.path, tc, origin, accept_instance)
        if pg.kind == "instancer":
            inst = UsdGeom.PointInstancer(prim)
            value = inst.GetPositionsAttr().Get(rest_t)
            local = _vec3_array(value)
            if local is None:
                return None
            orient = inst.GetOrientationsAttr().Get(rest_t)

            def accept_instancer(moved, lin):
                _set_instancer(dst, value, to_local(moved, m), maps_to_local(lin, m), lin,
                               orient, ut)
            return Sample(pg.path, tc, to_world(local, m), accept_instancer)
        value = UsdGeom.PointBased(prim).GetPointsAttr().Get(rest_t)
        local = _vec3_array(value)
        if local is None or len(local) != pg.n:
            return None
        world = check_asset_points(to_world(local, m), f"{pg.path} at time {tc}")
        # Under an identity transform (a stage's usual single mesh) the moved points are
        # local already: no copy (nothing writes into the results handed back).
        identity = np.array_equal(m, _EYE4)

        def accept_points(moved, lin):
            moved_local = moved if identity else to_local(moved, m)
            UsdGeom.PointBased(dst).GetPointsAttr().Set(_as_vt(value, moved_local), ut)
            _set_extent(dst, ut, UsdGeom)
            if lin is not None and linear_invertible(m):
                _write_normals(prim, dst, tc, _maps_in(lin, lambda maps, rows: maps_to_local(
                    maps, m)), (local, moved_local), UsdGeom, self.warnings)
                self._normals_done.add(pg.path)
        normals = None if is_mesh else _world_point_normals(prim, m, rest_t, len(world))
        return Sample(pg.path, tc, world, accept_points, needs=_needs(has_normals, is_mesh, normals))

    def _skeleton_samples(self, time):
        """Joint origins of each skeleton of the skinned prims (static deformations only:
        rest and bind transforms are uniform, they hold no time samples)."""
        _, _, _, Usd, _, Vt = _pxr()
        from pxr import UsdSkel
        by_skeleton = {}
        for pg in self.geo.prims:
            if pg.kind == "skinned":
                by_skeleton.setdefault(pg.skin.skeleton, pg.skin.skel_query)
        if not by_skeleton:
            return
        if time is not None:
            note = (f"skeleton(s) {', '.join(sorted(by_skeleton))} kept at their rest pose: "
                    "rest and bind transforms are uniform (one value, no time samples); the "
                    "skinned points carry each frame")
            if note not in self.warnings:
                self.warnings.append(note)
            return
        rest_t = Usd.TimeCode.EarliestTime()
        for skel_path, skel_query in sorted(by_skeleton.items()):
            k = np_matrix(self._xform(None).GetLocalToWorldTransform(
                self.source.GetPrimAtPath(skel_path)))
            rest, bind = joint_frames(skel_query, rest_t)
            if not len(rest) or not invertible(k):
                continue
            origins = to_world(rest[:, 3, :3], k)

            def accept_joints(moved, lin, skel_path=skel_path, skel_query=skel_query, k=k,
                              rest=rest, bind=bind, origins=origins):
                motion = rigid_motion(origins, moved, nearest_rotation(lin))
                parents = np.array(skel_query.GetTopology().GetParentIndices(), dtype=np.int64)
                local, new_bind = moved_skeleton(rest, bind, parents, motion, k)
                dst = UsdSkel.Skeleton(self.stage.GetPrimAtPath(skel_path))
                dst.GetRestTransformsAttr().Set(Vt.Matrix4dArray.FromNumpy(local))
                dst.GetBindTransformsAttr().Set(Vt.Matrix4dArray.FromNumpy(new_bind))
                self.skeletons.append(skel_path)
            yield Sample(skel_path, None, origins, accept_joints)

    # ------------------------------------------------------------------ writing
    def write(self, output, info):
        """Normals of every deformed prim, then the override layer (or the flattened
        stage) written atomically. Returns notes."""
        _, _, _, _, UsdGeom, _ = _pxr()
        stage = self._override_stage()
        for pg in self.geo.prims:  # normals were written as each sample was accepted
            prim = self.source.GetPrimAtPath(pg.path)
            if (pg.kind == "points" and pg.path not in self._normals_done
                    and _normals_target(prim, UsdGeom)[0] is not None):
                self.warnings.append(f"{pg.path}: normals left unchanged (singular linear part "
                                     "of a projective transform)")
        restored = _restore_leaks(self.source, stage, self.pieces, _time_codes)
        if restored:
            self.warnings.append(f"kept {len(restored)} prim(s) that were not selected at their "
                                 "rest pose although they reference deformed ones "
                                 f"(e.g. {restored[0]})")
        meta = {key: info[key] for key in ("rig_sha256", "rig", "temperature", "mode", "frames")}
        self._author_metadata(dict(meta, instancing=self.options.instancing), info["times"])
        self._save(output, self.options.flatten)
        return [f"skinned {pg.path}: deformed at its skeleton's rest pose"
                for pg in self.geo.prims if pg.kind == "skinned"]

    def details(self):
        return {"flatten": bool(self.options.flatten), "instancing": self.options.instancing,
                "skinned": [pg.path for pg in self.geo.prims if pg.kind == "skinned"],
                "skeletons": list(self.skeletons)}

    def pose(self):
        skinned = sum(pg.kind == "skinned" for pg in self.geo.prims)
        if not skinned:
            return None
        return (f"rest pose: {skinned} skinned prim(s) at their skeleton's restTransforms, "
                "not the animated pose pxr and DCCs show at a time code")

    def describe(self):
        skinned = sum(pg.kind == "skinned" for pg in self.geo.prims)
        kind = ("usdz package, flattened" if self.packaged else
                "flattened" if self.options.flatten else "override layer")
        return kind + (f", {skinned} skinned" if skinned else "")

    def _author_metadata(self, info, frames):
        data = dict(self.layer.customLayerData)
        data["neuralmls"] = info
        self.layer.customLayerData = data
        self.layer.documentation = f"NeuralMLS deformation of {self.input.name}"
        if frames:
            times = list(frames)
            start = min(times + ([self.layer.startTimeCode] if self.layer.HasStartTimeCode() else []))
            end = max(times + ([self.layer.endTimeCode] if self.layer.HasEndTimeCode() else []))
            self.layer.startTimeCode, self.layer.endTimeCode = start, end

    def _save(self, output, flatten):
        """Write the override layer (or the flattened stage) atomically. A failed write (a
        full disk, a file size limit) is an OutputError with pxr's reason in one line."""
        _, Sdf, Tf, _, _, _ = _pxr()
        output = Path(output)
        self.packaged = is_package(output)
        with atomic_path(output) as tmp:
            try:
                if is_package(output):
                    ok = write_package(self.stage, tmp)
                elif flatten:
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


def _maps_in(lin, to_space):
    """The per-point maps of a sample in a prim's own space, as a callable index (m,) ->
    (m, 3, 3) for :func:`_write_normals`: ``lin`` is the (n, 3, 3) array or a lazy
    ``maps(index)`` (mls.PointMaps), ``to_space(maps, rows)`` takes world maps of the
    points ``rows`` to the prim's space (rows None: all points)."""
    if callable(lin):
        return lambda index: to_space(lin(index), index)
    local = to_space(lin, None)
    return lambda index: local[index]


def prefetch(path):
    """Start loading the compiled MLS and normals kernels in the background (numba's
    import, their cached code) for a large stage, so it overlaps loading the rig.

    pxr is imported first, here: its extension modules and numba's loaded by two threads
    at once can deadlock (seen: both waiting in their dlopen)."""
    try:
        size = os.stat(path).st_size
    except OSError:
        return
    if size >= PREFETCH_MIN_BYTES:
        _pxr()
        from pxr import UsdSkel, UsdUtils  # noqa: F401  (imported later otherwise)
        mls.prefetch()
        prefetch_normal_sums()


def _world_point_normals(prim, m, rest_t, n):
    """World-space normals (n, 3) of a prim with one authored normal per point and no
    faces (Points, curves), or None: the deform loop makes their maps follow the Jacobian."""
    _, _, _, _, UsdGeom, _ = _pxr()
    attr, primvar, _ = _normals_target(prim, UsdGeom)
    if attr is None:
        return None
    value = (primvar.ComputeFlattened(rest_t) if primvar is not None and primvar.IsIndexed()
             else attr.Get(rest_t))
    normals = _vec3_array(value)
    a = m[:3, :3].T  # column convention: x_w = A x_l + t, normals go by A⁻ᵀ
    if normals is None or len(normals) != n or abs(np.linalg.det(a)) < 1e-300:
        return None
    return normals @ np.linalg.inv(a)


def _needs(has_normals, is_mesh, normals=None):
    """What a prim's sample needs: the Jacobian at the world ``normals`` of a prim without
    faces, the maps at a few points of a mesh whose normals are refitted, every map of
    other prims with normals, nothing without them."""
    if normals is not None:
        return Needs.jacobian(normals)
    if not has_normals:
        return NOTHING
    return MAPS_AT_POINTS if is_mesh else ALL_MAPS


def _pxr_reason(exc):
    """The first diagnostic of a pxr ErrorException, without pxr's source locations."""
    import re
    for line in str(exc).splitlines():
        m = re.search(r"^\s*Error in .* : '(.*)'\s*$", line)
        if m:
            return m.group(1)[:200]
    return _pxr_first_line(exc)


# ----------------------------------------------------------------------------- Python API
def load_stage_points(path, prims=None, purposes=None, instancing="transform"):
    """Open a stage and collect its geometry (StageGeometry; ``.points`` world rest points);
    AssetError when nothing on it deforms."""
    asset = FORMAT.open(path, AssetOptions(prims=prims, purposes=purposes,
                                           instancing=instancing))
    if asset.empty_reason:
        raise AssetError(asset.empty_reason)
    return asset.geo


PURPOSE = FormatOption("purpose", "purposes", "use only prims of this purpose (repeatable)",
                       ("train", "deform", "view"), "multi", choices=PURPOSES)
INSTANCING_OPTION = FormatOption(
    "instancing", "instancing", "move native instances rigidly at their root (default) or "
    "de-instance them and deform their points", ("deform",), "choice", choices=INSTANCING,
    default="transform")
FLATTEN = FormatOption("flatten", "flatten", "write one self-contained flattened layer",
                       ("deform",), "flag", default=False)

FORMAT = Format("usd", SUFFIXES, UsdAsset, writable=WRITABLE_SUFFIXES,
                declares=(PRIM, PURPOSE, INSTANCING_OPTION, FLATTEN), animates=True,
                space="world", prefetch=prefetch)
