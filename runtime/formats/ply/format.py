"""PLY meshes and point clouds as a one-piece asset (:mod:`.ply_document`): binary and
ASCII files are written back in their own layout with only positions and normals changed
(:mod:`.ply_ascii` for ASCII). Vertex normals are refitted to the deformed faces, or
follow the deformation's Jacobian on a cloud without faces."""

import numpy as np

from ...atomic_io import atomic_path
from ...mls import transform_normals
from ...normals import fitted_mesh_normals
from ..base import (MAPS_AT_POINTS, NOTHING, Format, Needs, OnePieceAsset,
                    maps_at, prefetch_mls)
from .document import read_ply


class PlyAsset(OnePieceAsset):
    def __init__(self, path, options=None):
        super().__init__(path, read_ply(path))
        self.normals = self.doc.normals
        self.warnings.extend(self.doc.warnings)

    def triangles(self):
        return self.doc.triangles

    def needs(self):
        """Normals refitted from the faces need the maps at a few points; a cloud's normals
        follow the Jacobian; no normals need nothing."""
        if self.normals is None:
            return NOTHING
        return MAPS_AT_POINTS if len(self.triangles()) else Needs.jacobian(self.normals)

    def write(self, output, info=None):
        moved, maps = self.result
        normals = self.normals
        faces = self.triangles()
        if maps is not None and normals is not None:
            if len(faces):  # vertex normals: one group per vertex
                normals = fitted_mesh_normals(
                    self.normals, np.arange(len(normals)), faces.ravel(),
                    np.full(len(faces), 3), faces.ravel(), self.points, moved,
                    lambda rows: transform_normals(self.normals[rows], maps_at(maps, rows)))
            else:
                normals = transform_normals(normals, maps)
        with atomic_path(output) as target, open(target, "wb") as fh:  # piece by piece
            for piece in self.doc.render_pieces(moved, normals):
                fh.write(piece)
        if maps is None or self.normals is None:
            return []
        how = "refitted to the deformed faces" if len(faces) else \
            "turned by the deformation's Jacobian"
        return [f"{len(normals)} vertex normal(s) {how}"]


FORMAT = Format("ply", (".ply",), PlyAsset, prefetch=prefetch_mls)
