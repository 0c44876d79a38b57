"""Writing what the deform loop hands back into the output layer: instance and
point-instancer transforms, extents, asset paths of a flattened stage made relative to
its new folder, and the opinions a flattened stage would otherwise leak."""

import os
from pathlib import Path

import numpy as np

from ...atomic_io import atomic_path
from ...errors import OutputError
from ...transforms import matrix_to_quaternion, nearest_rotation, quat_multiply
from .normals import _as_vt
from .stage import _pxr, _pxr_first_line, _usd_time


def _set_instancer(dst, value, moved_local, local_maps, lin, orient, ut):
    """Instance positions moved, orientations turned by the MLS rotation at each."""
    _, _, _, _, UsdGeom, Vt = _pxr()
    out = UsdGeom.PointInstancer(dst)
    out.GetPositionsAttr().Set(_as_vt(value, moved_local), ut)
    dq = matrix_to_quaternion(nearest_rotation(local_maps if local_maps is not None else lin))
    if orient is not None and len(orient) == len(moved_local):
        cur = np.array(orient, dtype=np.float64)[:, [3, 0, 1, 2]]  # Vt stores (i, j, k, w)
        new = quat_multiply(dq, cur)
        out.GetOrientationsAttr().Set(_as_vt(orient, new[:, [1, 2, 3, 0]]), ut)
    else:
        out.GetOrientationsAttr().Set(Vt.QuathArray.FromNumpy(
            np.ascontiguousarray(dq[:, [1, 2, 3, 0]], dtype=np.float16)), ut)
    _set_extent(dst, ut, UsdGeom)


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


def _set_extent(prim, ut, UsdGeom):
    boundable = UsdGeom.Boundable(prim)
    extent = UsdGeom.Boundable.ComputeExtentFromPlugins(boundable, ut)
    if extent is not None:
        boundable.GetExtentAttr().Set(extent, ut)


def _set_instance_transform(dst, m, parent, resets, origin, moved, lin, ut):
    """Move an instance root rigidly: world' = world · T(-o) · Rᵀ · T(o')."""
    Gf, Sdf, _, _, _, _ = _pxr()
    rot = nearest_rotation(lin[None])[0]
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


def export_layer(layer, path, what, make_folder=False):
    """Export the Sdf ``layer`` to ``path`` atomically (``make_folder``: creating its
    folder first); OutputError with pxr's reason, naming ``what`` was written."""
    _, _, Tf, _, _, _ = _pxr()
    path = Path(path)
    if make_folder:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{path.parent}: cannot create the folder ({exc.strerror})") from None
    with atomic_path(path) as tmp:
        try:
            ok = layer.Export(str(tmp))
        except Tf.ErrorException as exc:
            raise OutputError(f"{path}: cannot write the {what}: {_pxr_first_line(exc)}") from None
        if not ok:
            raise OutputError(f"{path}: USD could not write the {what}")
