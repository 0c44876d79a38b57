"""PLY meshes and point clouds as a one-piece asset, written in the input's encoding
(:mod:`.point_cloud`). Vertex normals are refitted to the deformed faces, or follow the
deformation's Jacobian on a cloud without faces."""

import numpy as np

from ..atomic_io import atomic_write_bytes
from ..mls import transform_normals
from ..normals import fitted_mesh_normals
from .base import Format, OnePieceAsset, check_asset_points
from .point_cloud import export_ply, load_ply, ply_normals


class PlyAsset(OnePieceAsset):
    def __init__(self, path, options=None):
        super().__init__(path)
        self.geom, points, self.encoding = load_ply(path)
        self.points = check_asset_points(points, path)
        self.normals = ply_normals(self.geom)

    def triangles(self):
        faces = getattr(self.geom, "faces", None)
        return np.zeros((0, 3), dtype=np.int64) if faces is None else np.asarray(faces, np.int64)

    def point_normals(self):
        return self.normals if not len(self.triangles()) else None

    def has_normals(self):
        return self.normals is not None

    def write(self, output, info=None):
        moved, maps = self.result
        normals = self.normals
        faces = self.triangles()
        if maps is not None and normals is not None:
            normals = transform_normals(normals, maps)
            if len(faces):  # vertex normals: one group per vertex
                normals = fitted_mesh_normals(self.normals, np.arange(len(normals)),
                                              faces.ravel(), np.full(len(faces), 3),
                                              faces.ravel(), self.points, moved, normals)
        atomic_write_bytes(output, export_ply(self.geom, moved, self.encoding, normals))
        if maps is None or self.normals is None:
            return []
        how = "refitted to the deformed faces" if len(faces) else \
            "turned by the deformation's Jacobian"
        return [f"{len(normals)} vertex normal(s) {how}"]


FORMAT = Format("ply", (".ply",), PlyAsset)
