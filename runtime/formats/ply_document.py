"""PLY files as a document: positions, normals and faces read, the file written back.

Binary PLY (either byte order) whose vertex element holds only scalar properties, and
whose faces, if any, all have the same corner count, is read with numpy views of the
bytes - no trimesh - and written back in its own layout: a copy of the input bytes with
the ``x y z`` (and ``nx ny nz``) fields replaced in their own types, every other
property, element, comment and byte as read. Anything else (ASCII, mixed polygon sizes,
list properties on vertices, integer coordinates, elements with lists before the faces)
is read and written by trimesh (:func:`.point_cloud.load_ply`). Both kinds answer the
same :class:`PlyDocument` interface.
"""

from dataclasses import dataclass

import numpy as np

from ..bounded_read import read_regular_file
from ..errors import AssetError
from .base import fan_triangulate
from .point_cloud import PLY_TYPES, export_ply, load_ply, ply_header, ply_normals

FACE_LISTS = ("vertex_indices", "vertex_index")  # the face element's corner list, by name


@dataclass
class PlyDocument:
    """positions : (n, 3) float64; normals : (n, 3) float64 or None (the nx ny nz
    properties); triangles : (t, 3) int64 (empty for a cloud); encoding : 'ascii' |
    'binary'; layout : 'binary' when read from the bytes, 'trimesh' otherwise."""

    path: str
    positions: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    encoding: str
    layout: str
    raw: bytes = None  # the file (binary layout)
    vertex_offset: int = 0  # where the vertex element starts in ``raw``
    vertex_dtype: np.dtype = None  # one vertex row, as the header declares it
    geom: object = None  # the trimesh geometry (trimesh layout)

    def render_bytes(self, positions, normals=None):
        """The file with ``positions`` (n, 3) and, when the file has normals and they are
        given, ``normals`` (n, 3)."""
        if self.layout != "binary":
            return export_ply(self.geom, positions, self.encoding,
                              None if normals is None or self.normals is None else normals)
        out = bytearray(self.raw)
        rows = np.frombuffer(out, dtype=self.vertex_dtype, count=len(self.positions),
                             offset=self.vertex_offset)
        columns = [("x", "y", "z", positions)]
        if normals is not None and self.normals is not None:
            columns.append(("nx", "ny", "nz", normals))
        for *names, values in columns:
            values = np.asarray(values, dtype=np.float64)
            for axis, name in enumerate(names):
                rows[name] = values[:, axis]
        return out


def read_ply(path):
    """:class:`PlyDocument` of ``path`` (AssetError naming the file on malformed input)."""
    raw = read_regular_file(path, None, AssetError, "asset")
    if not raw.startswith(b"ply"):
        raise AssetError(f"{path}: not a PLY file (no 'ply' header)")
    header = ply_header(raw, path)
    doc = _binary_document(path, raw, header)
    if doc is not None:
        return doc
    geom, points, encoding = load_ply(path, raw=raw, header=header)
    faces = getattr(geom, "faces", None)
    triangles = np.zeros((0, 3), np.int64) if faces is None else np.asarray(faces, np.int64)
    return PlyDocument(path=str(path), positions=points, normals=ply_normals(geom),
                       triangles=triangles, encoding=encoding, layout="trimesh", geom=geom)


def _scalar_dtype(properties, order):
    """numpy dtype of a row of scalar properties, or None when one is a list."""
    if any(kind != "scalar" for _, kind, _ in properties):
        return None
    return np.dtype([(name, order + PLY_TYPES[ty]) for name, _, ty in properties])


def _binary_document(path, raw, header):
    """The document read from numpy views of the bytes, or None (see the module
    docstring for when)."""
    if header.encoding != "binary":
        return None
    order = "<" if header.byte_order == "little" else ">"
    names = [e.name for e in header.elements]
    if names.count("vertex") != 1 or names.count("face") > 1:
        return None
    try:
        found = _element_layout(raw, header, order, "face" in names)
    except (ValueError, TypeError):  # property names numpy will not take (duplicates...)
        return None
    if found is None:
        return None
    vertex, faces, offset = found
    if vertex is None or offset > len(raw):
        return None
    voff, vdtype, count = vertex
    rows = np.frombuffer(raw, dtype=vdtype, count=count, offset=voff)
    positions = np.stack([rows[n].astype(np.float64) for n in ("x", "y", "z")], axis=1)
    normals = None
    if all(n in vdtype.names for n in ("nx", "ny", "nz")) and \
            all(vdtype[n].kind == "f" for n in ("nx", "ny", "nz")):
        normals = np.stack([rows[n].astype(np.float64) for n in ("nx", "ny", "nz")], axis=1)
        if not np.isfinite(normals).all():
            normals = None
    if faces is None:
        triangles = np.zeros((0, 3), np.int64)
    else:
        sizes, corners = faces
        bad = np.flatnonzero((corners < 0) | (corners >= count))
        if len(bad):
            row = int(np.searchsorted(np.cumsum(sizes), bad[0], side="right"))
            raise AssetError(f"{path}: face {row + 1} refers to vertex {int(corners[bad[0]])} "
                             f"but the PLY has {count} vertices (0-based)")
        triangles = fan_triangulate(sizes, corners)
    if count == 0:
        raise AssetError(f"{path}: PLY has no vertices")
    return PlyDocument(path=str(path), positions=positions, normals=normals,
                       triangles=triangles, encoding="binary", layout="binary", raw=raw,
                       vertex_offset=voff, vertex_dtype=vdtype)


def _element_layout(raw, header, order, has_faces):
    """((vertex offset, row dtype, count), (f, c) faces or None, end offset) or None."""
    offset, vertex, faces = header.body, None, None
    for element in header.elements:
        if vertex is not None and (faces is not None or not has_faces):
            break  # what follows is kept as read, not parsed
        if element.name == "vertex":
            dtype = _scalar_dtype(element.properties, order)
            if dtype is None or any(n not in dtype.names or dtype[n].kind != "f"
                                    for n in ("x", "y", "z")):
                return None
            vertex = (offset, dtype, element.count)
            offset += dtype.itemsize * element.count
        elif element.name == "face":
            if vertex is None:
                return None
            found = _faces(raw, offset, element, order)
            if found is None:
                return None
            *faces, size = found
            offset += size
        else:  # an element before those read: it must have a fixed size to step over
            dtype = _scalar_dtype(element.properties, order)
            if dtype is None:
                return None
            offset += dtype.itemsize * element.count
    return vertex, faces, offset


def _faces(raw, offset, element, order):
    """(sizes (f,) int64, corners (sum(sizes),) int64, bytes the element takes) of a face
    element with one corner list, or None (no corner list, two lists, past the end).

    Faces that all have the same corner count are read as one numpy view; otherwise
    each face's start is found by one pass over the counts (the only sequential step),
    and the corners are gathered in bulk."""
    lists = [p for p in element.properties if p[1] == "list"]
    if len(lists) != 1 or lists[0][0] not in FACE_LISTS or \
            any(kind not in ("scalar", "list") for _, kind, _ in element.properties):
        return None
    if element.count == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    before = after = 0  # bytes of the scalar properties before and after the list
    count_type = item_type = None
    for _, kind, ty in element.properties:
        if kind == "list":
            count_type, item_type = ty
        elif count_type is None:
            before += np.dtype(PLY_TYPES[ty]).itemsize
        else:
            after += np.dtype(PLY_TYPES[ty]).itemsize
    count_dtype = np.dtype(order + PLY_TYPES[count_type])
    item_dtype = np.dtype(order + PLY_TYPES[item_type])
    if count_dtype.kind not in "iu" or item_dtype.kind not in "iu":
        return None
    fixed = before + count_dtype.itemsize + after
    end = len(raw)
    if offset + before + count_dtype.itemsize > end:
        return None
    first = int(np.frombuffer(raw, count_dtype, 1, offset + before)[0])
    row = fixed + first * item_dtype.itemsize
    if first >= 0 and offset + row * element.count <= end:
        counts = np.ndarray((element.count,), count_dtype, raw, offset + before, (row,))
        if (counts == first).all():
            starts = offset + np.arange(element.count, dtype=np.int64) * row
            return (*_gather_corners(raw, starts, np.full(element.count, first, np.int64),
                                     before + count_dtype.itemsize, item_dtype),
                    row * element.count)
    starts = np.empty(element.count, np.int64)
    sizes = np.empty(element.count, np.int64)
    at, width = offset, count_dtype.itemsize
    signed = count_dtype.kind == "i"
    big = order == ">"
    for i in range(element.count):  # each face's start depends on the counts before it
        if at + before + width > end:
            return None
        if width == 1:
            c = raw[at + before]
            c = c - 256 if signed and c > 127 else c
        else:
            c = int.from_bytes(raw[at + before:at + before + width], "big" if big else "little",
                               signed=signed)
        if c < 0:
            return None
        starts[i], sizes[i] = at, c
        at += fixed + c * item_dtype.itemsize
    if at > end:
        return None
    return (*_gather_corners(raw, starts, sizes, before + width, item_dtype), at - offset)


def _gather_corners(raw, starts, sizes, lead, item_dtype):
    """(sizes, corners) with corners read at starts + lead + j * itemsize, j < size
    (unaligned reads: one view of the bytes per alignment, no per-byte index arrays)."""
    total = int(sizes.sum())
    j = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    byte = np.repeat(starts + lead, sizes) + j * item_dtype.itemsize
    width = item_dtype.itemsize
    corners = np.empty(total, np.int64)
    for align in range(width):
        pick = np.flatnonzero(byte % width == align)
        if len(pick):
            view = np.frombuffer(raw, item_dtype, (len(raw) - align) // width, align)
            corners[pick] = view[(byte[pick] - align) // width]
    return sizes, corners
