"""Point clouds and PLY files: ``.xyz`` text and ``.ply`` (via trimesh).

``.xyz``: one point per line, ``x y z`` then any further columns (normals, colours,
labels), which are kept verbatim; blank and ``#`` lines are copied through. When
columns 4-6 hold a unit vector on every point line (``x y z nx ny nz ...``), they are
read as normals and rewritten with the deformation.
``.ply``: vertices (and faces, if any) read with trimesh without processing, so
vertex order and count are preserved; written in the input's encoding (ascii or
binary).
"""

import re
from dataclasses import dataclass

import numpy as np

from ..bounded_read import read_regular_file
from ..errors import AssetError
from . import text_kernel
from .base import split_bom

PLY_HEADER_MAX = 65536  # bytes searched for 'end_header'
PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
             "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
             "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
             "float64": "f8"}  # PLY property types as numpy type codes


@dataclass
class PlyElement:
    """name, count, properties [(name, "scalar", type) | (name, "list", (count type,
    item type))]; a type is a key of PLY_TYPES."""

    name: str
    count: int
    properties: list


@dataclass
class PlyHeader:
    """encoding 'ascii' | 'binary', byte_order 'little' | 'big', elements, body offset."""

    encoding: str
    byte_order: str
    elements: list
    body: int


def _read_bytes(path, what):
    """The whole file (a regular file: FIFOs and devices are refused without blocking)."""
    return read_regular_file(path, None, AssetError, "asset")


@dataclass
class XyzDocument:
    path: str
    lines: list
    positions: np.ndarray  # (n, 3) float64
    point_line: np.ndarray  # (n,) int
    tails: list  # n str: the columns after x y z (None when read by the compiled scanner)
    normals: np.ndarray = None  # (n, 3) float64 when columns 4-6 are unit normals
    raw: bytes = None  # the file's bytes when the compiled scanner read it (lines None)
    scan: dict = None  # the compiled scanner's line spans and column offsets
    bom: bytes = b""  # a UTF-8 byte-order mark before the first line, written back as read

    def render_bytes(self, positions, normals=None):
        """:meth:`render` as UTF-8 bytes; files read by the compiled scanner are rebuilt
        by it (:mod:`.text_kernel`: the same bytes, without Python strings)."""
        if self.raw is None:
            return self.bom + self.render(positions, normals).encode("utf-8")
        use = normals is not None and self.normals is not None
        out = text_kernel.render_xyz(self.raw, self.scan, positions,
                                     normals if use else None, use)
        return self.bom + out.tobytes() if self.bom else out

    def render(self, positions, normals=None):
        """The file's text with ``positions`` (n, 3) and, if given, ``normals`` (n, 3)
        in columns 4-6 (only when the file has normals); without ``bom``."""
        lines = list(self.lines)
        rows = np.asarray(positions, dtype=np.float64)
        tails = self.tails
        fmt = "{:.9g} {:.9g} {:.9g}"
        if normals is not None and self.normals is not None:
            rows = np.hstack([rows, np.asarray(normals, dtype=np.float64)])
            fmt += " {:.7g} {:.7g} {:.7g}"
            tails = ["".join(" " + t for t in tail.split()[3:]) for tail in tails]
        for i, row in enumerate(rows.tolist()):
            li = self.point_line[i]
            end = "\r\n" if lines[li].endswith("\r\n") else ("\n" if lines[li].endswith("\n") else "")
            lines[li] = fmt.format(*row) + tails[i] + end
        return "".join(lines)


def parse_xyz(path):
    bom, raw = split_bom(_read_bytes(path, "point-cloud"))
    doc = _parse_xyz_body(path, raw)
    doc.bom = bom
    return doc


def _parse_xyz_body(path, raw):
    if b"\x00" in raw[:65536]:
        raise AssetError(f"{path}: not a text .xyz file (binary data)")
    if text_kernel.worth_it(len(raw)) and text_kernel.xyz_fast_path(raw):
        scan = text_kernel.scan_xyz(raw)
        if scan is not None and np.isfinite(scan["positions"]).all():
            doc = XyzDocument(path=str(path), lines=None, positions=scan["positions"],
                              point_line=scan["point_line"], tails=None, raw=raw, scan=scan)
            normals = scan["column_normals"]
            if normals is not None and _unit_normals(normals):
                doc.normals = normals
            return doc
    lines = raw.decode("utf-8", errors="replace").splitlines(keepends=True)
    pts, idx, tails = [], [], []
    for lineno, line in enumerate(lines):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        try:
            pts.append([float(parts[0]), float(parts[1]), float(parts[2])])
        except (ValueError, IndexError):
            raise AssetError(f"{path}:{lineno + 1}: expected 'x y z ...', got {s[:60]!r}") from None
        idx.append(lineno)
        tails.append("".join(" " + t for t in parts[3:]))
    if not pts:
        raise AssetError(f"{path}: no points")
    doc = XyzDocument(path=str(path), lines=lines, positions=np.array(pts, dtype=np.float64),
                      point_line=np.array(idx, dtype=np.int64), tails=tails)
    _take_normal_columns(doc)
    return doc


def _take_normal_columns(doc):
    """Read columns 4-6 as normals when they are unit vectors on every point line."""
    heads = [t.split()[:3] for t in doc.tails]
    if any(len(h) < 3 for h in heads):
        return
    try:
        normals = np.array(heads, dtype=np.float64)
    except ValueError:
        return
    if _unit_normals(normals):
        doc.normals = normals


def _unit_normals(normals):
    """Columns 4-6 read as normals: finite unit vectors (within 1 %) on every line."""
    length = np.linalg.norm(normals, axis=1)
    return bool(np.isfinite(normals).all() and np.all(np.abs(length - 1.0) < 1e-2))


def ply_normals(geom):
    """The PLY's vertex normals (n, 3) float64 (its nx, ny, nz properties), or None."""
    raw = (getattr(geom, "metadata", None) or {}).get("_ply_raw", {})
    data = raw.get("vertex", {}).get("data") if isinstance(raw, dict) else None
    names = (list(data) if isinstance(data, dict)
             else getattr(getattr(data, "dtype", None), "names", None) or ())
    if not all(k in names for k in ("nx", "ny", "nz")):
        return None
    normals = np.stack([np.asarray(data[k], dtype=np.float64).reshape(-1) for k in ("nx", "ny", "nz")],
                       axis=1)
    return normals if len(normals) == len(geom.vertices) and np.isfinite(normals).all() else None


def load_ply(path, raw=None, header=None):
    """(trimesh geometry, (n, 3) float64 vertices, encoding 'ascii' | 'binary').

    raw, header : the file's bytes and :func:`ply_header`, when the caller has them."""
    import trimesh

    if raw is None:
        raw = _read_bytes(path, "PLY")
        if not raw.startswith(b"ply"):
            raise AssetError(f"{path}: not a PLY file (no 'ply' header)")
    header = header or ply_header(raw, path)
    try:
        geom = trimesh.load(path, file_type="ply", process=False, force=None)
    except Exception as exc:  # trimesh raises many types for malformed files
        detail = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise AssetError(f"{path}: malformed PLY ({detail})") from None
    vertices = getattr(geom, "vertices", None)
    if vertices is None or len(vertices) == 0:
        raise AssetError(f"{path}: PLY has no vertices")
    _check_ply_contents(path, geom, {e.name: e.count for e in header.elements})
    return geom, np.array(vertices, dtype=np.float64), header.encoding


def ply_header(raw, path):
    """The :class:`PlyHeader` of a PLY file's bytes, after checking that the body can hold
    what the header declares (so a header declaring 1e9 vertices over a small body is
    refused before any reader allocates for it). AssetError naming the file otherwise."""
    end = re.search(rb"end_header\r?\n", raw[:PLY_HEADER_MAX])
    if end is None:
        raise AssetError(f"{path}: malformed PLY (no 'end_header' in the first "
                         f"{PLY_HEADER_MAX} bytes)")
    lines = raw[:end.start()].decode("ascii", errors="replace").splitlines()
    formats = [ln.split()[1] for ln in lines if ln.split()[:1] == ["format"] and len(ln.split()) > 1]
    encoding = "ascii" if formats[:1] == ["ascii"] else "binary"
    byte_order = "big" if formats[:1] == ["binary_big_endian"] else "little"
    elements, minimum = [], []  # minimum: bytes per row at least
    for ln in lines:
        words = ln.split()
        if words[:1] == ["element"]:
            if len(words) != 3 or not words[2].isdigit():
                raise AssetError(f"{path}: malformed PLY header line {ln.strip()[:60]!r}")
            elements.append(PlyElement(words[1], int(words[2]), []))
            minimum.append(0)
        elif words[:1] == ["property"] and elements:
            if words[1:2] == ["list"]:
                types = tuple(words[2:4])
                size = _type_size(types[0])
                if len(words) == 5 and all(t in PLY_TYPES for t in types):
                    elements[-1].properties.append((words[4], "list", types))
                else:
                    elements[-1].properties.append((" ".join(words[2:]), "unknown", None))
            else:
                size = _type_size(words[1] if len(words) > 1 else "")
                kind = "scalar" if len(words) == 3 and words[1] in PLY_TYPES else "unknown"
                elements[-1].properties.append((words[-1], kind, words[1] if kind == "scalar" else None))
            minimum[-1] += size if encoding == "binary" else 2
    body = len(raw) - end.end()
    needed = sum(e.count * row for e, row in zip(elements, minimum, strict=True)) \
        - (1 if encoding == "ascii" else 0)
    if needed > body:
        counts = ", ".join(f"{e.name}: {e.count:,}" for e in elements)
        raise AssetError(f"{path}: the PLY header declares {counts} but the body holds only "
                         f"{body:,} bytes (truncated or forged header)")
    return PlyHeader(encoding, byte_order, elements, end.end())


def _type_size(name):
    """Bytes of a PLY property type (1 for a name this reader does not know)."""
    return np.dtype(PLY_TYPES[name]).itemsize if name in PLY_TYPES else 1


def _check_ply_contents(path, geom, declared):
    """AssetError unless the vertices and faces read are the ones the header declares and
    every face index names an existing vertex."""
    n = len(geom.vertices)
    if "vertex" in declared and declared["vertex"] != n:
        raise AssetError(f"{path}: the PLY header declares {declared['vertex']:,} vertices but "
                         f"{n:,} were read")
    faces = getattr(geom, "faces", None)
    if faces is None or not len(faces):
        return
    faces = np.asarray(faces)
    bad = (faces < 0) | (faces >= n)
    if bad.any():
        row = int(np.argmax(bad.any(axis=1)))
        raise AssetError(f"{path}: face {row + 1} refers to vertex {int(faces[row][bad[row]][0])} "
                         f"but the PLY has {n} vertices (0-based)")


def export_ply(geom, positions, encoding, normals=None):
    """PLY bytes of ``geom`` with its vertices replaced by ``positions`` (n, 3) and, if
    given, vertex normals (n, 3) written as nx, ny, nz."""
    out = geom.copy()
    out.vertices = np.asarray(positions, dtype=np.float64)
    if normals is None:
        return out.export(file_type="ply", encoding=encoding)
    normals = np.asarray(normals, dtype=np.float64)
    if hasattr(out, "faces"):
        out.vertex_normals = normals
        return out.export(file_type="ply", encoding=encoding, vertex_normal=True)
    return _cloud_ply(out.vertices, normals, getattr(out, "colors", None), encoding)


def _cloud_ply(positions, normals, colors, encoding):
    """PLY bytes of a point cloud: float x y z nx ny nz (+ uchar red green blue alpha)."""
    fields = [(k, "<f4") for k in ("x", "y", "z", "nx", "ny", "nz")]
    has_colors = colors is not None and len(colors) == len(positions)
    if has_colors:
        fields += [(k, "u1") for k in ("red", "green", "blue", "alpha")]
    rows = np.zeros(len(positions), dtype=fields)
    for axis, k in enumerate("xyz"):
        rows[k] = np.asarray(positions)[:, axis]
        rows["n" + k] = normals[:, axis]
    if has_colors:
        rgba = np.asarray(colors, dtype=np.uint8)
        rgba = np.hstack([rgba, np.full((len(rgba), 1), 255, np.uint8)]) if rgba.shape[1] == 3 else rgba
        for axis, k in enumerate(("red", "green", "blue", "alpha")):
            rows[k] = rgba[:, axis]
    fmt = "ascii" if encoding == "ascii" else "binary_little_endian"
    header = (f"ply\nformat {fmt} 1.0\nelement vertex {len(rows)}\n"
              + "".join(f"property {'float' if t == '<f4' else 'uchar'} {k}\n" for k, t in fields)
              + "end_header\n").encode("ascii")
    if encoding != "ascii":
        return header + rows.tobytes()
    cols = [rows[k].astype(np.float64) if t == "<f4" else rows[k].astype(np.int64) for k, t in fields]
    fmt_row = " ".join("%.8g" if t == "<f4" else "%d" for _, t in fields)
    body = "\n".join(fmt_row % tuple(r) for r in zip(*[c.tolist() for c in cols], strict=True))
    return header + (body + "\n").encode("ascii")
