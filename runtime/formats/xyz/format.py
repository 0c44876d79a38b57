"""``.xyz`` point clouds as a one-piece asset: ``x y z`` then any columns, kept verbatim
(:mod:`.point_cloud`); unit normals in columns 4-6 follow the deformation's Jacobian."""

from ...atomic_io import atomic_write_bytes
from ...mls import transform_normals
from ..base import NOTHING, Format, Needs, OnePieceAsset, prefetch_reader_and_mls
from . import kernel
from .document import parse_xyz


class XyzAsset(OnePieceAsset):
    def __init__(self, path, options=None):
        super().__init__(path, parse_xyz(path))

    def needs(self):
        """A cloud's normals follow the deformation's Jacobian; none: nothing."""
        return NOTHING if self.doc.normals is None else Needs.jacobian(self.doc.normals)

    def write(self, output, info=None):
        moved, maps = self.result
        normals = None
        if maps is not None and self.doc.normals is not None:
            normals = transform_normals(self.doc.normals, maps)
        atomic_write_bytes(output, self.doc.render_bytes(moved, normals))
        return [] if normals is None else [
            f"{len(normals)} point normal(s) turned by the deformation's Jacobian"]


FORMAT = Format("xyz", (".xyz",), XyzAsset, prefetch=prefetch_reader_and_mls(kernel.prefetch))
