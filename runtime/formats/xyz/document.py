"""``.xyz`` point clouds: text, one point per line.

``.xyz``: one point per line, ``x y z`` then any further columns (normals, colours,
labels), which are kept verbatim; blank and ``#`` lines are copied through. When
columns 4-6 hold a unit vector on every point line (``x y z nx ny nz ...``), they are
read as normals and rewritten with the deformation.
PLY files are :mod:`.ply_document`'s.
"""

from dataclasses import dataclass

import numpy as np

from ...bounded_read import read_regular_file
from ...errors import AssetError
from . import kernel
from ..base import split_bom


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
        by it (:mod:`.kernel`: the same bytes, without Python strings)."""
        if self.raw is None:
            return self.bom + self.render(positions, normals).encode("utf-8")
        use = normals is not None and self.normals is not None
        out = kernel.render_xyz(self.raw, self.scan, positions,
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
    if kernel.worth_it(len(raw)) and kernel.xyz_fast_path(raw):
        scan = kernel.scan_xyz(raw)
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
