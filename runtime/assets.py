"""Asset adapters: read an asset's points, write the same asset with new points.

One adapter per file format, all with the same small surface::

    asset = load_asset("chair.obj")          # .obj, .xyz, .ply
    asset.points                              # (n, 3) float64 rest positions
    asset.triangles()                         # (t, 3) int, empty for point clouds
    asset.write("out.obj", new_points, maps)  # maps: (n, 3, 3) per-point linear maps;
                                              # returns notes (list of str) on what it did
    asset.point_normals                       # (n, 3) normals of a point cloud, or None

Normals are written to fit the deformed surface (:mod:`neuralmls.runtime.normals`):
meshes re-derive them from their faces; point clouds (``point_normals``) get maps from
the deformation's Jacobian in the deform loop.

The deformation itself lives in one place (:mod:`neuralmls.runtime.deform`); these
classes only translate between files and arrays. Writes are atomic.
"""

import contextlib
from pathlib import Path

import numpy as np

from .atomic_io import atomic_path, atomic_write_bytes, atomic_write_text, check_not_input
from .control_points import MAX_COORDINATE  # one bound for every coordinate read
from .errors import AssetError, UsageError

from .mls import transform_normals
from .mtl import material_libraries
from .normals import fitted_mesh_normals
from .obj import parse_obj
from .point_cloud import export_ply, load_ply, parse_xyz, ply_normals



def check_asset_points(points, path):
    """AssetError unless ``points`` is a non-empty finite array of sane magnitude."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.size == 0:
        raise AssetError(f"{path}: no points")
    if not np.isfinite(pts).all():
        raise AssetError(f"{path}: {int((~np.isfinite(pts).all(axis=1)).sum())} point(s) are "
                         "NaN or infinite")
    big = float(np.abs(pts).max())
    if big > MAX_COORDINATE:
        raise AssetError(f"{path}: coordinate magnitude {big:.3g} is out of range "
                         f"(> {MAX_COORDINATE:g})")
    return pts


class ObjAsset:
    kind = "obj"
    point_normals = None  # vn are refitted from the faces in write()

    def __init__(self, path):
        self.path = str(path)
        self.doc = parse_obj(path)
        self.points = check_asset_points(self.doc.positions, path)

    def write(self, output, points, linear_maps=None):
        normals = None
        doc = self.doc
        if linear_maps is not None and len(doc.normals):
            rotated = doc.normals.copy()
            used = doc.vn_vertex >= 0
            rotated[used] = transform_normals(rotated[used], linear_maps[doc.vn_vertex[used]])
            # each vn index is one group: the faces whose corners use it
            normals = fitted_mesh_normals(doc.normals, np.arange(len(doc.normals)),
                                          doc.face_normal_index, doc.face_sizes,
                                          doc.face_vertices, self.points, points, rotated)
        replaced, copies = material_libraries(doc.lines, doc.mtllib_line, self.path, output)
        check_not_input(output, [p for p, _ in copies.values()])
        for copy, (source_mtl, _) in copies.items():
            check_not_input(copy, [self.path, source_mtl])
        with contextlib.ExitStack() as stack:  # all files appear together, or none
            for copy, (_, data) in copies.items():
                stack.enter_context(atomic_path(copy)).write_bytes(data)
            stack.enter_context(atomic_path(output)).write_bytes(
                doc.render(points, normals, replaced).encode("utf-8"))
        notes = [f"material library {source} copied to {copy} (file references re-anchored "
                 "to the output's folder; mtllib names the copy)"
                 for copy, (source, _) in copies.items()]
        if normals is not None:
            notes.append(f"{len(normals)} vn normal(s) refitted to the deformed faces")
        return notes

    def triangles(self):
        return self.doc.triangles()


class XyzAsset:
    kind = "xyz"

    def __init__(self, path):
        self.path = str(path)
        self.doc = parse_xyz(path)
        self.points = check_asset_points(self.doc.positions, path)
        self.point_normals = self.doc.normals

    def write(self, output, points, linear_maps=None):
        normals = None
        if linear_maps is not None and self.point_normals is not None:
            normals = transform_normals(self.point_normals, linear_maps)
        atomic_write_text(output, self.doc.render(points, normals))
        return [] if normals is None else [
            f"{len(normals)} point normal(s) turned by the deformation's Jacobian"]

    def triangles(self):
        return np.zeros((0, 3), dtype=np.int64)


class PlyAsset:
    kind = "ply"

    def __init__(self, path):
        self.path = str(path)
        self.geom, points, self.encoding = load_ply(path)
        self.points = check_asset_points(points, path)
        self.normals = ply_normals(self.geom)
        faces = self.triangles()
        self.point_normals = self.normals if not len(faces) else None

    def write(self, output, points, linear_maps=None):
        normals = self.normals
        if linear_maps is not None and normals is not None:
            normals = transform_normals(normals, linear_maps)
            faces = self.triangles()
            if len(faces):  # vertex normals: one group per vertex
                normals = fitted_mesh_normals(self.normals, np.arange(len(normals)),
                                              faces.ravel(), np.full(len(faces), 3),
                                              faces.ravel(), self.points, points, normals)
        atomic_write_bytes(output, export_ply(self.geom, points, self.encoding, normals))
        if linear_maps is None or self.normals is None:
            return []
        how = "refitted to the deformed faces" if len(self.triangles()) else \
            "turned by the deformation's Jacobian"
        return [f"{len(normals)} vertex normal(s) {how}"]

    def triangles(self):
        faces = getattr(self.geom, "faces", None)
        return np.zeros((0, 3), dtype=np.int64) if faces is None else np.asarray(faces, np.int64)


ADAPTERS = {".obj": ObjAsset, ".xyz": XyzAsset, ".ply": PlyAsset}
USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")


def asset_kind(path):
    suffix = Path(path).suffix.lower()
    if suffix in ADAPTERS:
        return ADAPTERS[suffix].kind
    if suffix in USD_SUFFIXES:
        return "usd"
    raise UsageError(f"{path}: unsupported asset type '{suffix or '(none)'}' "
                     f"(supported: {', '.join(list(ADAPTERS) + list(USD_SUFFIXES))})")


def load_asset(path):
    """Open an OBJ/XYZ/PLY asset by extension."""
    kind = asset_kind(path)
    if kind == "usd":
        raise UsageError(f"{path}: USD stages are handled by neuralmls.runtime.usd")
    return ADAPTERS[Path(path).suffix.lower()](path)
