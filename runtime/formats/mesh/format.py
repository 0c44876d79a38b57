"""Meshes trimesh reads and the other rooms do not: STL (ASCII and binary) and OFF, as
one-piece assets written back in the same format (and, for STL, the same encoding).

Reading goes through trimesh's own readers, on bytes read with a bound
(:func:`neuralmls.runtime.bounded_read.read_regular_file`), and what they return is
checked like every other format's points (finite, in range, faces inside the vertices).
Every failure is one line naming the file (AssetError); nothing is written then.

Writing keeps what the format can hold and says what it cannot:

- STL has no shared vertices: each triangle's three corners are points of their own (a
  corner shared by several triangles is deformed identically each time, so the surface
  stays closed). Facet normals are recomputed from the deformed triangles. A binary
  file keeps its 80-byte header and each triangle's 2-byte attribute (colour, in some
  tools) as read; an ASCII file keeps its solid's name, its numbers are rewritten.
- OFF is written by trimesh: polygons come back as triangles (trimesh splits them when it
  reads), vertex and face colours (COFF) and comments are not kept, numbers are written
  with 10 decimals.
"""

import io

import numpy as np

from ...atomic_io import atomic_write_bytes
from ...bounded_read import read_regular_file
from ...errors import AssetError, first_line, require
from ..base import NOTHING, Format, OnePieceAsset, prefetch_mls

MAX_BINARY_BYTES = 2 << 30  # a binary STL (numpy views of the bytes: ~1x their size)
MAX_TEXT_BYTES = 64 << 20  # ASCII STL / OFF: trimesh splits the text into Python strings
STL_HEADER = 84  # 80 bytes of header, then the uint32 triangle count
STL_RECORD = np.dtype([("normals", "<f4", (3,)), ("vertices", "<f4", (3, 3)),
                       ("attributes", "<u2")])


def _trimesh():
    return require("STL and OFF files need trimesh (pip install trimesh)", "trimesh")


def _is_binary_stl(raw):
    """A binary STL: its length is exactly what its triangle count says (as trimesh reads it)."""
    if len(raw) < STL_HEADER:
        return False
    count = int(np.frombuffer(raw, "<u4", 1, 80)[0])
    return len(raw) == STL_HEADER + count * STL_RECORD.itemsize


class MeshDocument:
    """A mesh file as trimesh read it: ``positions`` (n, 3) float64, ``faces`` (t, 3) int64,
    ``kind`` ("stl-binary", "stl-ascii" or "off") and what writing it back keeps."""

    def __init__(self, path, raw, kind, mesh):
        self.path, self.kind, self.mesh = path, kind, mesh
        self.positions = np.asarray(mesh.vertices, dtype=np.float64)
        self.faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        n = len(self.positions)
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= n):
            raise AssetError(f"{path}: a face refers to a vertex that does not exist "
                             f"({n} vertices)")
        self.header = raw[:80] if kind == "stl-binary" else None
        self.attributes = None
        if kind == "stl-binary":
            records = np.frombuffer(raw, STL_RECORD, len(self.faces), STL_HEADER)
            self.attributes = records["attributes"].copy()

    def render(self, moved):
        """The file's bytes with the points at ``moved`` (n, 3)."""
        trimesh = _trimesh()
        if self.kind == "stl-binary":  # the float32 corners stored: their facets' normals
            moved = np.asarray(moved, np.float32).astype(np.float64)
        mesh = trimesh.Trimesh(vertices=moved, faces=self.faces, process=False,
                               metadata=dict(self.mesh.metadata))
        if self.kind == "stl-binary":
            records = np.zeros(len(self.faces), STL_RECORD)
            records["normals"] = mesh.face_normals
            records["vertices"] = mesh.triangles
            records["attributes"] = self.attributes
            count = np.array([len(self.faces)], "<u4").tobytes()
            return self.header + count + records.tobytes()
        if self.kind == "stl-ascii":
            return trimesh.exchange.stl.export_stl_ascii(mesh).encode("ascii")
        return trimesh.exchange.off.export_off(mesh).encode("ascii")


def read_mesh(path):
    """The :class:`MeshDocument` of an STL or OFF file (AssetError: one line)."""
    suffix = str(path).lower().rsplit(".", 1)[-1]
    raw = read_regular_file(path, MAX_BINARY_BYTES, AssetError, "asset")
    if suffix == "stl" and _is_binary_stl(raw):
        kind = "stl-binary"
    elif suffix == "stl" and not raw.lstrip()[:5].lower() == b"solid":
        if len(raw) < STL_HEADER:
            why = f"{len(raw)} bytes: shorter than a binary STL's header"
        else:
            count = int(np.frombuffer(raw, "<u4", 1, 80)[0])
            why = (f"binary: its header says {count} triangle(s), its "
                   f"{len(raw) - STL_HEADER} bytes after the header do not hold that")
        raise AssetError(f"{path}: not a readable STL file ({why})")
    else:
        kind = "stl-ascii" if suffix == "stl" else "off"
        if len(raw) > MAX_TEXT_BYTES:
            raise AssetError(f"{path}: {len(raw)} bytes is more than a text {suffix.upper()} "
                             f"file may hold here ({MAX_TEXT_BYTES >> 20} MiB)")
    trimesh = _trimesh()
    try:
        mesh = trimesh.load(io.BytesIO(raw), file_type=suffix, force="mesh", process=False)
    except Exception as exc:  # trimesh's readers raise anything on malformed bytes
        raise AssetError(f"{path}: not a readable {suffix.upper()} file "
                         f"({first_line(exc)})") from None
    if not isinstance(mesh, trimesh.Trimesh) or not len(mesh.vertices):
        raise AssetError(f"{path}: no vertices")
    return MeshDocument(path, raw, kind, mesh)


class MeshAsset(OnePieceAsset):
    def __init__(self, path, options=None):
        super().__init__(path, read_mesh(path))

    def triangles(self):
        return self.doc.faces

    def needs(self):
        """Only positions: STL's facet normals are recomputed, OFF holds none."""
        return NOTHING

    def write(self, output, info=None):
        moved, _ = self.result
        atomic_write_bytes(output, self.doc.render(moved))
        if self.doc.kind == "off":
            return ["OFF written by trimesh: polygons as triangles, colours and comments "
                    "not kept"]
        kept = ("header and triangle attributes kept" if self.doc.kind == "stl-binary"
                else "solid name kept")
        return [f"{len(self.doc.faces)} STL facet normal(s) recomputed from the deformed "
                f"triangles ({kept})"]

    def describe(self):
        return {"stl-binary": "binary STL", "stl-ascii": "ASCII STL", "off": "OFF"}[
            self.doc.kind]


# one room, two formats: an STL is written back as STL, an OFF as OFF
FORMATS = (Format("stl", (".stl",), MeshAsset, prefetch=prefetch_mls),
           Format("off", (".off",), MeshAsset, prefetch=prefetch_mls))
