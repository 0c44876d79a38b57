"""OBJ meshes and polygon soups as a one-piece asset.

The output is the input file with new ``v`` positions and ``vn`` normals refitted to the
deformed faces (:mod:`neuralmls.runtime.normals`); every other line is kept byte for byte
(:mod:`.obj_document`). An output in another folder gets a copy of each material library
beside it with its map paths re-anchored (:mod:`.mtl`). All files appear together or none.
"""

import contextlib

import numpy as np

from ...atomic_io import atomic_path, check_not_input
from ...mls import transform_normals
from ...normals import fitted_mesh_normals
from ..base import (ALL_MAPS, MAPS_AT_POINTS, NOTHING, Format, OnePieceAsset,
                    maps_at, prefetch_reader_and_mls)
from .mtl import material_libraries
from . import kernel
from .document import parse_obj


class ObjAsset(OnePieceAsset):
    def __init__(self, path, options=None):
        super().__init__(path, parse_obj(path))

    def triangles(self):
        return self.doc.triangles()

    def needs(self):
        """Normals refitted from the faces need the maps at a few points; ``vn`` lines
        without faces are turned by every map; no normals need none."""
        if not len(self.doc.normals):
            return NOTHING
        return MAPS_AT_POINTS if len(self.doc.face_sizes) else ALL_MAPS

    def write(self, output, info=None):
        moved, maps = self.result
        doc = self.doc
        normals = None
        if maps is not None and len(doc.normals):
            def turned(elements):  # where the refit is undefined: the linear maps' result
                out = doc.normals[elements].copy()
                vertex = doc.vn_vertex[elements]
                used = vertex >= 0
                out[used] = transform_normals(out[used], maps_at(maps, vertex[used]))
                return out

            # each vn index is one group: the faces whose corners use it
            normals = fitted_mesh_normals(doc.normals, np.arange(len(doc.normals)),
                                          doc.face_normal_index, doc.face_sizes,
                                          doc.face_vertices, self.points, moved, turned)
        mtllib = {int(i): doc.line(int(i)) for i in doc.mtllib_line}
        replaced, copies = material_libraries(mtllib, doc.mtllib_line, self.path, output)
        check_not_input(output, [p for p, _ in copies.values()])
        for copy, (source_mtl, _) in copies.items():
            check_not_input(copy, [self.path, source_mtl])
        with contextlib.ExitStack() as stack:  # all files appear together, or none
            target = stack.enter_context(atomic_path(output))  # its folder's errors first
            for copy, (_, data) in copies.items():
                stack.enter_context(atomic_path(copy)).write_bytes(data)
            with open(target, "wb") as fh:  # piece by piece: bounded memory
                for piece in doc.render_pieces(moved, normals, replaced):
                    fh.write(piece)
        notes = [f"material library {source} copied to {copy} (file references re-anchored "
                 "to the output's folder; mtllib names the copy)"
                 for copy, (source, _) in copies.items()]
        if normals is not None:
            notes.append(f"{len(normals)} vn normal(s) refitted to the deformed faces")
        return notes


FORMAT = Format("obj", (".obj",), ObjAsset, prefetch=prefetch_reader_and_mls(kernel.prefetch))
