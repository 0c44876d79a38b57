"""ASCII PLY through trimesh (read without processing, so vertex order and count are
kept; written in ASCII). The header is checked strictly first (:mod:`.ply_header`), and
what trimesh reads is checked against it."""

import numpy as np

from ..errors import AssetError


def load_ascii_ply(path, raw, header):
    """(trimesh geometry, (n, 3) float64 vertices) of an ASCII PLY: its bytes ``raw``
    (read once, so what is checked is what is parsed) and ``header``."""
    import io

    import trimesh

    try:
        geom = trimesh.load(io.BytesIO(raw), file_type="ply", process=False, force=None)
    except Exception as exc:  # trimesh raises many types for malformed files
        detail = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise AssetError(f"{path}: malformed PLY ({detail})") from None
    vertices = getattr(geom, "vertices", None)
    if vertices is None or len(vertices) == 0:
        raise AssetError(f"{path}: PLY has no vertices")
    _check_contents(path, geom, {e.name: e.count for e in header.elements})
    return geom, np.array(vertices, dtype=np.float64)


def ascii_normals(geom):
    """The PLY's vertex normals (n, 3) float64 (its nx, ny, nz properties), or None."""
    raw = (getattr(geom, "metadata", None) or {}).get("_ply_raw", {})
    data = raw.get("vertex", {}).get("data") if isinstance(raw, dict) else None
    names = (list(data) if isinstance(data, dict)
             else getattr(getattr(data, "dtype", None), "names", None) or ())
    if not all(k in names for k in ("nx", "ny", "nz")):
        return None
    normals = np.stack([np.asarray(data[k], dtype=np.float64).reshape(-1)
                        for k in ("nx", "ny", "nz")], axis=1)
    return normals if len(normals) == len(geom.vertices) else None


def ascii_triangles(geom):
    """(t, 3) int64 triangles of the geometry (none for a cloud)."""
    faces = getattr(geom, "faces", None)
    if faces is None:
        return np.zeros((0, 3), np.int64)
    return np.asarray(faces, np.int64).reshape(-1, 3)


def _check_contents(path, geom, declared):
    """AssetError unless the vertices read are the ones the header declares and every face
    index names an existing vertex."""
    n = len(geom.vertices)
    if "vertex" in declared and declared["vertex"] != n:
        raise AssetError(f"{path}: the PLY header declares {declared['vertex']:,} vertices but "
                         f"{n:,} were read")
    faces = ascii_triangles(geom)
    bad = (faces < 0) | (faces >= n)
    if bad.any():
        row = int(np.argmax(bad.any(axis=1)))
        raise AssetError(f"{path}: face {row + 1} refers to vertex {int(faces[row][bad[row]][0])} "
                         f"but the PLY has {n} vertices (0-based)")


def export_ascii_ply(geom, positions, normals=None):
    """ASCII PLY bytes of ``geom`` with its vertices replaced by ``positions`` (n, 3) and,
    if given, vertex normals (n, 3) written as nx, ny, nz."""
    import trimesh

    out = geom.copy()
    out.vertices = np.asarray(positions, dtype=np.float64)
    if hasattr(out, "faces") and not len(ascii_triangles(out)):  # faces of < 3 corners only
        out = trimesh.PointCloud(out.vertices)
    if normals is None:
        return out.export(file_type="ply", encoding="ascii")
    normals = np.asarray(normals, dtype=np.float64)
    if hasattr(out, "faces"):
        out.vertex_normals = normals
        return out.export(file_type="ply", encoding="ascii", vertex_normal=True)
    return _cloud_ply(out.vertices, normals, getattr(out, "colors", None))


def _cloud_ply(positions, normals, colors):
    """ASCII PLY bytes of a point cloud: float x y z nx ny nz (+ uchar red green blue alpha)."""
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
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(rows)}\n"
              + "".join(f"property {'float' if t == '<f4' else 'uchar'} {k}\n" for k, t in fields)
              + "end_header\n").encode("ascii")
    cols = [rows[k].astype(np.float64) if t == "<f4" else rows[k].astype(np.int64) for k, t in fields]
    fmt_row = " ".join("%.8g" if t == "<f4" else "%d" for _, t in fields)
    body = "\n".join(fmt_row % tuple(r) for r in zip(*[c.tolist() for c in cols], strict=True))
    return header + (body + "\n").encode("ascii")
