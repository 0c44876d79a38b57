"""Point clouds and PLY files: ``.xyz`` text and ``.ply`` (via trimesh).

``.xyz``: one point per line, ``x y z`` then any further columns (normals, colours,
labels), which are kept verbatim; blank and ``#`` lines are copied through. When
columns 4-6 hold a unit vector on every point line (``x y z nx ny nz ...``), they are
read as normals and rewritten with the deformation.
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
    tails: list  # n str: the columns after x y z
    normals: np.ndarray = None  # (n, 3) float64 when columns 4-6 are unit normals

    def render(self, positions, normals=None):
        """The file's text with ``positions`` (n, 3) and, if given, ``normals`` (n, 3)
        in columns 4-6 (only when the file has normals)."""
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
    length = np.linalg.norm(normals, axis=1)
    if not (np.isfinite(normals).all() and np.all(np.abs(length - 1.0) < 1e-2)):
        return
    doc.normals = normals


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
