"""Point clouds and PLY files: ``.xyz`` text and ``.ply`` (via trimesh).

``.xyz``: one point per line, ``x y z`` then any further columns (normals, colours,
labels), which are kept verbatim; blank and ``#`` lines are copied through.
``.ply``: vertices (and faces, if any) read with trimesh without processing, so
vertex order and count are preserved; written in the input's encoding (ascii or
binary).
"""

from dataclasses import dataclass

import numpy as np

from neuralmls.errors import AssetError


def _read_bytes(path, what):
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except FileNotFoundError:
        raise AssetError(f"{path}: asset not found") from None
    except IsADirectoryError:
        raise AssetError(f"{path}: is a directory, expected a {what} file") from None
    except OSError as exc:
        raise AssetError(f"{path}: cannot read: {exc.strerror}") from None


@dataclass
class XyzDocument:
    path: str
    lines: list
    positions: np.ndarray  # (n, 3) float64
    point_line: np.ndarray  # (n,) int
    tails: list  # n str

    def render(self, positions):
        lines = list(self.lines)
        for i, (x, y, z) in enumerate(np.asarray(positions, dtype=np.float64).tolist()):
            li = self.point_line[i]
            end = "\r\n" if lines[li].endswith("\r\n") else ("\n" if lines[li].endswith("\n") else "")
            lines[li] = f"{x:.9g} {y:.9g} {z:.9g}{self.tails[i]}{end}"
        return "".join(lines)


def parse_xyz(path):
    raw = _read_bytes(path, "point-cloud")
    if b"\x00" in raw[:65536]:
        raise AssetError(f"{path}: not a text .xyz file (binary data)")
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
    return XyzDocument(path=str(path), lines=lines, positions=np.array(pts, dtype=np.float64),
                       point_line=np.array(idx, dtype=np.int64), tails=tails)


def load_ply(path):
    """(trimesh geometry, (n, 3) float64 vertices, encoding 'ascii' | 'binary')."""
    import trimesh

    raw = _read_bytes(path, "PLY")
    if not raw.startswith(b"ply"):
        raise AssetError(f"{path}: not a PLY file (no 'ply' header)")
    header = raw[:4096].split(b"end_header")[0]
    encoding = "ascii" if b"format ascii" in header else "binary"
    try:
        geom = trimesh.load(path, file_type="ply", process=False, force=None)
    except Exception as exc:  # trimesh raises many types for malformed files
        detail = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise AssetError(f"{path}: malformed PLY ({detail})") from None
    vertices = getattr(geom, "vertices", None)
    if vertices is None or len(vertices) == 0:
        raise AssetError(f"{path}: PLY has no vertices")
    return geom, np.array(vertices, dtype=np.float64), encoding


def export_ply(geom, positions, encoding):
    """PLY bytes of ``geom`` with its vertices replaced by ``positions`` (n, 3)."""
    out = geom.copy()
    out.vertices = np.asarray(positions, dtype=np.float64)
    return out.export(file_type="ply", encoding=encoding)
