"""PLY files as a document: positions, normals and faces read, the file written back.

The header is read strictly (:mod:`.ply_header`). A binary body (either byte order) is
read here, with numpy views of the bytes: every element is walked, so a body that ends
early, holds bytes after its last element, or names a corner count that does not fit is
refused; faces may mix polygon sizes (Blender writes them so). It is written back in its
own layout: a copy of the input bytes with the ``x y z`` (and ``nx ny nz``) fields
replaced in their own types, every other property, element, comment and byte as read.
The vertex element must hold scalar properties only, with float ``x y z`` (integer
coordinates cannot hold deformed positions); face corner lists must hold integers.
An ASCII body is read and written back in its own layout the same way, value by value in
its lines (:mod:`.ply_ascii`). Both answer the same :class:`PlyDocument` interface.
"""

from dataclasses import dataclass

import numpy as np

from ...bounded_read import read_regular_file
from ...errors import AssetError
from ..base import fan_triangulate
from .ascii import FACE_LISTS, read_ascii_ply, render_ascii_ply
from .header import PLY_TYPES, parse_ply_header, shown


@dataclass
class PlyDocument:
    """positions : (n, 3) float64; normals : (n, 3) float64 or None (the nx ny nz
    properties, when every one is finite); triangles : (t, 3) int64 (empty for a cloud);
    encoding : 'ascii' | 'binary'; warnings : what was read but not used."""

    path: str
    positions: np.ndarray
    normals: object  # np.ndarray or None
    triangles: np.ndarray
    encoding: str
    warnings: list
    raw: object = None  # the file's bytes
    vertex_offset: int = 0  # where the vertex element starts in ``raw``
    vertex_dtype: object = None  # np.dtype of one vertex row (binary)
    layout: object = None  # where the replaced values are in the lines (ASCII)

    def render_bytes(self, positions, normals=None):
        """The file (bytes) with ``positions`` (n, 3) and, when the file has normals and
        they are given, ``normals`` (n, 3)."""
        return b"".join(self.render_pieces(positions, normals))

    def render_pieces(self, positions, normals=None):
        """:meth:`render_bytes` in consecutive pieces (bytes-like; write each as is): an
        ASCII file's output never exists whole."""
        if normals is not None and self.normals is None:
            normals = None
        if self.encoding == "ascii":
            yield from render_ascii_ply(self.raw, self.layout, positions, normals)
            return
        yield self._binary_bytes(positions, normals)

    def _binary_bytes(self, positions, normals):
        out = bytearray(self.raw)
        rows = np.frombuffer(out, dtype=self.vertex_dtype, count=len(self.positions),
                             offset=self.vertex_offset)
        columns = [("x", "y", "z", positions)]
        if normals is not None:
            columns.append(("nx", "ny", "nz", normals))
        for *names, values in columns:
            values = np.asarray(values, dtype=np.float64)
            for axis, name in enumerate(names):
                rows[name] = values[:, axis]
        return out  # a bytearray: written as is, no copy


def read_ply(path):
    """:class:`PlyDocument` of ``path`` (AssetError naming the file on malformed input)."""
    raw = read_regular_file(path, None, AssetError, "asset")
    if not raw.startswith(b"ply"):
        raise AssetError(f"{path}: not a PLY file (no 'ply' header)")
    header = parse_ply_header(raw, path)
    if header.encoding == "binary":
        return _read_binary(path, raw, header)
    positions, normals, faces, layout = read_ascii_ply(path, raw, header)
    normals, warnings = _finite_normals(path, normals)
    return PlyDocument(path=str(path), positions=positions, normals=normals,
                       triangles=_triangles(path, faces, warnings), encoding="ascii",
                       warnings=warnings, raw=raw, layout=layout)


def _triangles(path, faces, warnings):
    """(t, 3) int64 fan triangles of (sizes, corners) faces or None; polygons of fewer
    than 3 corners get a warning (kept in the file, not used)."""
    if faces is None:
        return np.zeros((0, 3), np.int64)
    sizes, corners = faces
    short = int((sizes < 3).sum())
    if short:
        warnings.append(f"{path}: {short} face(s) with fewer than 3 corners (kept in the "
                        "file, not used)")
    return fan_triangulate(sizes, corners)


def _finite_normals(path, normals):
    """(normals or None, warnings): normals with a NaN/inf entry are left as read."""
    if normals is None or np.isfinite(normals).all():
        return normals, []
    bad = int((~np.isfinite(normals)).any(axis=1).sum())
    return None, [f"{path}: {bad} vertex normal(s) are NaN/inf: the normals are left as read"]


def _read_binary(path, raw, header):
    order = "<" if header.byte_order == "little" else ">"
    vertex = header.element("vertex")
    if vertex is None or vertex.count == 0:
        raise AssetError(f"{path}: PLY has no vertices")
    vdtype = _vertex_dtype(path, vertex, order)
    offset, vertex_offset, faces = header.body, None, None
    for element in header.elements:
        if element is vertex:
            vertex_offset = offset
            offset += vdtype.itemsize * element.count
            if offset > len(raw):
                raise AssetError(f"{path}: the PLY body ends inside its vertices (truncated)")
        else:
            rows = _walk(path, raw, offset, element, order)
            if element.name == "face":
                faces = _face_corners(path, raw, element, rows, order, vertex.count)
            offset = rows.end
    if offset != len(raw):
        raise AssetError(f"{path}: {len(raw) - offset:,} byte(s) after the PLY's last element "
                         "(the header does not describe the body)")
    vrows = np.frombuffer(raw, dtype=vdtype, count=vertex.count, offset=vertex_offset)
    positions = np.stack([vrows[n].astype(np.float64) for n in "xyz"], axis=1)
    normals = None
    if all(n in vdtype.names and vdtype[n].kind == "f" for n in ("nx", "ny", "nz")):
        normals = np.stack([vrows[n].astype(np.float64) for n in ("nx", "ny", "nz")], axis=1)
    normals, warnings = _finite_normals(path, normals)
    return PlyDocument(path=str(path), positions=positions, normals=normals,
                       triangles=_triangles(path, faces, warnings), encoding="binary",
                       warnings=warnings, raw=raw, vertex_offset=vertex_offset,
                       vertex_dtype=vdtype)


def _vertex_dtype(path, vertex, order):
    """numpy dtype of a vertex row: scalar properties only, float x y z."""
    if any(kind != "scalar" for _, kind, _ in vertex.properties):
        raise AssetError(f"{path}: PLY vertices with list properties are not supported")
    dtype = np.dtype([(name, order + PLY_TYPES[ty]) for name, _, ty in vertex.properties])
    missing = [n for n in "xyz" if n not in dtype.names]
    if missing:
        raise AssetError(f"{path}: PLY vertices have no {'/'.join(missing)} property")
    ints = [n for n in "xyz" if dtype[n].kind != "f"]
    if ints:
        raise AssetError(f"{path}: PLY vertex coordinates {'/'.join(ints)} are integers, which "
                         "cannot hold deformed positions (convert them to float)")
    return dtype


@dataclass
class _Rows:
    """An element's rows: per list property, its counts (count,) and the byte offset of
    each row's first item (count,); end: where the element ends."""

    lists: dict
    end: int


def _layout(element, order):
    """[(name, kind, dtype)] with kind 'scalar' or 'list' (dtype: the count's; the item's
    dtype in ``items``)."""
    props, items = [], {}
    for name, kind, ty in element.properties:
        if kind == "scalar":
            props.append((name, "scalar", np.dtype(order + PLY_TYPES[ty])))
        else:
            props.append((name, "list", np.dtype(order + PLY_TYPES[ty[0]])))
            items[name] = np.dtype(order + PLY_TYPES[ty[1]])
    return props, items


def _walk(path, raw, offset, element, order):
    """:class:`_Rows` of ``element`` starting at ``offset``; AssetError when its rows do not
    fit in the file (a count that runs past the end, or a negative one)."""
    props, items = _layout(element, order)
    n = element.count
    if not any(kind == "list" for _, kind, _ in props):  # fixed rows: only its end matters
        size = sum(dt.itemsize for _, _, dt in props) * n
        if offset + size > len(raw):
            raise AssetError(f"{path}: the PLY body ends inside element {element.name!r} "
                             "(truncated)")
        return _Rows({}, offset + size)
    if n == 0:
        return _Rows({p[0]: (np.zeros(0, np.int64),) * 2 for p in props if p[1] == "list"},
                     offset)
    uniform = _uniform_rows(raw, offset, n, props, items)
    if uniform is not None:
        return uniform
    return _rows_one_by_one(path, raw, offset, element, props, items,
                            "little" if order == "<" else "big")


def _first_row(raw, at, props, items):
    """{list name: (count, item offset within the row)} and the row's size, or None
    when the row does not fit."""
    lists, pos = {}, 0
    for name, kind, dt in props:
        if at + pos + dt.itemsize > len(raw):
            return None
        if kind == "list":
            count = int(np.frombuffer(raw, dt, 1, at + pos)[0])
            if count < 0:
                return None
            lists[name] = (count, pos + dt.itemsize)
            pos += dt.itemsize + count * items[name].itemsize
        else:
            pos += dt.itemsize
    return lists, pos


def _uniform_rows(raw, offset, n, props, items):
    """:class:`_Rows` when every row has the first row's counts (one strided view per
    list checks it), else None."""
    first = _first_row(raw, offset, props, items)
    if first is None:
        return None
    lists, row = first
    if row <= 0 or offset + row * n > len(raw):
        return None
    starts = offset + np.arange(n, dtype=np.int64) * row
    out = {}
    pos = 0
    for name, kind, dt in props:
        if kind == "list":
            count, item_at = lists[name]
            seen = np.ndarray((n,), dt, raw, offset + pos, (row,))
            if (seen != count).any():
                return None
            out[name] = (np.full(n, count, np.int64), starts + item_at)
            pos += dt.itemsize + count * items[name].itemsize
        else:
            pos += dt.itemsize
    return _Rows(out, offset + row * n)


def _rows_one_by_one(path, raw, offset, element, props, items, byteorder):
    """Each row's start found from the counts before it (the one sequential step)."""
    n, end = element.count, len(raw)
    counts = {name: np.empty(n, np.int64) for name, kind, _ in props if kind == "list"}
    item_at = {name: np.empty(n, np.int64) for name in counts}
    steps = []  # per property: (list name or None, width, signed, item size)
    for name, kind, dt in props:
        steps.append((name if kind == "list" else None, dt.itemsize, dt.kind == "i",
                      items[name].itemsize if kind == "list" else 0))
    at = offset
    for i in range(n):
        for name, width, signed, item in steps:
            if at + width > end:
                raise AssetError(f"{path}: the PLY body ends inside {element.shown} {i + 1} "
                                 "(truncated)")
            if name is None:
                at += width
                continue
            c = raw[at] if width == 1 else int.from_bytes(raw[at:at + width], byteorder,
                                                          signed=signed)
            if width == 1 and signed and c > 127:
                c -= 256
            if c < 0 or at + width + c * item > end:
                raise AssetError(f"{path}: {element.shown} {i + 1}: a {shown(name)} count of {c} "
                                 + ("(negative)" if c < 0 else "runs past the end of the file"))
            counts[name][i], item_at[name][i] = c, at + width
            at += width + c * item
    return _Rows({k: (counts[k], item_at[k]) for k in counts}, at)


def _face_corners(path, raw, element, rows, order, vertex_count):
    """(sizes (f,), corners (sum,)) int64 of the face element; every corner names a vertex."""
    names = [p[0] for p in element.properties if p[1] == "list" and p[0] in FACE_LISTS]
    if len(names) != 1:
        raise AssetError(f"{path}: the PLY face element has " + (
            "no vertex_indices list" if not names else
            f"two corner lists ({' and '.join(names)})"))
    name = names[0]
    item = np.dtype(order + PLY_TYPES[dict((p[0], p[2]) for p in element.properties)[name][1]])
    if item.kind not in "iu":
        raise AssetError(f"{path}: PLY face corners ({name}) must be integers, not {item.name}")
    sizes, first = rows.lists[name]
    total = int(sizes.sum())
    j = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    byte = np.repeat(first, sizes) + j * item.itemsize
    corners = np.empty(total, np.int64)
    width = item.itemsize
    for align in range(width):  # unaligned reads: one view of the bytes per alignment
        pick = np.flatnonzero(byte % width == align)
        if len(pick):
            view = np.frombuffer(raw, item, (len(raw) - align) // width, align)
            corners[pick] = view[(byte[pick] - align) // width]
    bad = np.flatnonzero((corners < 0) | (corners >= vertex_count))
    if len(bad):
        face = int(np.searchsorted(np.cumsum(sizes), bad[0], side="right"))
        raise AssetError(f"{path}: face {face + 1} refers to vertex {int(corners[bad[0]])} but "
                         f"the PLY has {vertex_count} vertices (0-based)")
    return sizes, corners
