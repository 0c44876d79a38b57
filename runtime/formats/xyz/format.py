"""``.xyz`` point clouds as a one-piece asset: ``x y z`` then any columns, kept verbatim
(:mod:`.point_cloud`); unit normals in columns 4-6 follow the deformation's Jacobian."""

from ...atomic_io import atomic_write_bytes
from ...mls import transform_normals
from ..base import Format, OnePieceAsset, check_asset_points, prefetch_mls
from . import kernel
from .document import parse_xyz


class XyzAsset(OnePieceAsset):
    def __init__(self, path, options=None):
        super().__init__(path)
        self.doc = parse_xyz(path)
        self.points = check_asset_points(self.doc.positions, path)

    def point_normals(self):
        return self.doc.normals

    def has_normals(self):
        return self.doc.normals is not None

    def write(self, output, info=None):
        moved, maps = self.result
        normals = None
        if maps is not None and self.doc.normals is not None:
            normals = transform_normals(self.doc.normals, maps)
        atomic_write_bytes(output, self.doc.render_bytes(moved, normals))
        return [] if normals is None else [
            f"{len(normals)} point normal(s) turned by the deformation's Jacobian"]


def prefetch(path):
    """The compiled reader (a large file) and MLS kernel, in the background."""
    kernel.prefetch(path)
    prefetch_mls(path)


FORMAT = Format("xyz", (".xyz",), XyzAsset, prefetch=prefetch)
