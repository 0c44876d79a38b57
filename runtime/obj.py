"""OBJ files read and rewritten line by line, so a deformed file is the input file with
new positions.

Nothing is merged, split or reordered: every ``v`` keeps its index, faces keep their
``v/vt/vn`` indices, and ``vt``, groups, ``mtllib``/``usemtl``, smoothing groups and
comments are copied byte for byte. Only ``v`` lines (positions; a ``w`` or vertex
colour tail is kept) and ``vn`` lines (normals, transformed with the per-vertex linear
map of the first vertex that uses them) are rewritten. (trimesh re-serialises and
splits vertices at UV seams, which is why it is not used to write OBJ here.)
"""

from dataclasses import dataclass

import numpy as np

from neuralmls.errors import AssetError


@dataclass
class ObjDocument:
    """A parsed OBJ file.

    lines : list of str, the file's lines with their line endings
    positions : (n, 3) float64, the ``v`` positions in file order
    v_line : (n,) int, line index of each ``v``
    v_tail : list of n str, tokens after x y z (w or colours), kept verbatim
    normals : (m, 3) float64, the ``vn`` normals in file order
    vn_line : (m,) int, line index of each ``vn``
    vn_vertex : (m,) int, a vertex index using each normal (-1 when unused)
    face_count : int, number of ``f``/``l``/``p`` elements
    face_sizes : (f,) int, corner count of each ``f`` polygon
    face_vertices : (sum(face_sizes),) int, 0-based vertex index of each corner
    """

    path: str
    lines: list
    positions: np.ndarray
    v_line: np.ndarray
    v_tail: list
    normals: np.ndarray
    vn_line: np.ndarray
    vn_vertex: np.ndarray
    face_count: int
    face_sizes: np.ndarray
    face_vertices: np.ndarray

    def triangles(self):
        """Fan triangulation of the polygons, (t, 3) int (degenerate polygons dropped)."""
        return fan_triangulate(self.face_sizes, self.face_vertices)

    def render(self, positions, normals=None):
        """The file's text with ``positions`` (n, 3) and optionally ``normals`` (m, 3)."""
        lines = list(self.lines)
        for i, (x, y, z) in enumerate(np.asarray(positions, dtype=np.float64).tolist()):
            li = self.v_line[i]
            lines[li] = f"v {x:.9g} {y:.9g} {z:.9g}{self.v_tail[i]}{_ending(lines[li])}"
        if normals is not None:
            for j, (x, y, z) in enumerate(np.asarray(normals, dtype=np.float64).tolist()):
                li = self.vn_line[j]
                lines[li] = f"vn {x:.7g} {y:.7g} {z:.7g}{_ending(lines[li])}"
        return "".join(lines)


def fan_triangulate(sizes, corners):
    """Polygons given as sizes (f,) and flat corner indices -> triangles (t, 3) int."""
    sizes = np.asarray(sizes, dtype=np.int64)
    corners = np.asarray(corners, dtype=np.int64)
    keep = sizes >= 3
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])[keep]
    n_tri = sizes[keep] - 2
    if not len(n_tri):
        return np.zeros((0, 3), dtype=np.int64)
    first = np.repeat(starts, n_tri)
    offset = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    return np.stack([corners[first], corners[first + offset + 1], corners[first + offset + 2]],
                    axis=1)


def _ending(line):
    if line.endswith("\r\n"):
        return "\r\n"
    return "\n" if line.endswith("\n") else ""


def _resolve(index_token, count, path, lineno, what):
    try:
        idx = int(index_token)
    except ValueError:
        raise AssetError(f"{path}:{lineno}: malformed {what} index {index_token!r}") from None
    if idx > 0:
        idx -= 1
    elif idx < 0:
        idx += count
    else:
        raise AssetError(f"{path}:{lineno}: {what} index 0 is not valid in OBJ (indices start at 1)")
    if not 0 <= idx < count:
        raise AssetError(f"{path}:{lineno}: face refers to {what} {index_token} but only "
                         f"{count} are defined before it")
    return idx


def parse_obj(path):
    """Read an OBJ file into an :class:`ObjDocument` (AssetError on malformed input)."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        raise AssetError(f"{path}: asset not found") from None
    except IsADirectoryError:
        raise AssetError(f"{path}: is a directory, expected an OBJ file") from None
    except OSError as exc:
        raise AssetError(f"{path}: cannot read: {exc.strerror}") from None
    if b"\x00" in raw[:65536]:
        raise AssetError(f"{path}: not a text OBJ file (binary data)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    lines = text.splitlines(keepends=True)
    positions, v_line, v_tail = [], [], []
    normals, vn_line = [], []
    vn_vertex_map = {}
    n_vt = 0
    faces = 0
    face_sizes, face_vertices = [], []
    for lineno, line in enumerate(lines):
        head = line[:3]
        if head.startswith("v "):
            parts = line.split()
            if len(parts) < 4:
                raise AssetError(f"{path}:{lineno + 1}: vertex needs x y z: {line.strip()[:60]!r}")
            try:
                xyz = [float(parts[1]), float(parts[2]), float(parts[3])]
            except ValueError:
                raise AssetError(f"{path}:{lineno + 1}: malformed vertex "
                                 f"{line.strip()[:60]!r}") from None
            positions.append(xyz)
            v_line.append(lineno)
            v_tail.append("".join(" " + t for t in parts[4:]))
        elif head.startswith("vn "):
            parts = line.split()
            try:
                normals.append([float(parts[1]), float(parts[2]), float(parts[3])])
            except (ValueError, IndexError):
                raise AssetError(f"{path}:{lineno + 1}: malformed normal "
                                 f"{line.strip()[:60]!r}") from None
            vn_line.append(lineno)
        elif head.startswith("vt "):
            n_vt += 1
        elif head.startswith(("f ", "l ", "p ")):
            faces += 1
            nv = len(positions)
            corners = line.split()[1:]
            is_face = head[0] == "f"
            if is_face:
                face_sizes.append(len(corners))
            for corner in corners:
                fields = corner.split("/")
                vi = _resolve(fields[0], nv, path, lineno + 1, "vertex")
                if is_face:
                    face_vertices.append(vi)
                if len(fields) > 1 and fields[1]:
                    _resolve(fields[1], n_vt, path, lineno + 1, "texture coordinate")
                if len(fields) > 2 and fields[2]:
                    ni = _resolve(fields[2], len(normals), path, lineno + 1, "normal")
                    vn_vertex_map.setdefault(ni, vi)
    if not positions:
        raise AssetError(f"{path}: no vertices (no 'v' lines)")
    pos = np.array(positions, dtype=np.float64)
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        first = int(np.argmax(bad))
        raise AssetError(f"{path}:{v_line[first] + 1}: vertex {first + 1} is not finite "
                         f"({int(bad.sum())} such vertices)")
    vn_vertex = np.full(len(normals), -1, dtype=np.int64)
    for ni, vi in vn_vertex_map.items():
        vn_vertex[ni] = vi
    return ObjDocument(path=str(path), lines=lines, positions=pos,
                       v_line=np.array(v_line, dtype=np.int64), v_tail=v_tail,
                       normals=np.array(normals, dtype=np.float64).reshape(-1, 3),
                       vn_line=np.array(vn_line, dtype=np.int64), vn_vertex=vn_vertex,
                       face_count=faces, face_sizes=np.array(face_sizes, dtype=np.int64),
                       face_vertices=np.array(face_vertices, dtype=np.int64))
