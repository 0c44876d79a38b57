"""Writing a plain mesh as OBJ (``v`` and ``f`` lines, nothing else): the one mesh writer
of bench's files and the Blender add-on's training input."""

import numpy as np

from ...atomic_io import atomic_path


def write_mesh(path, points, faces=None, face_sizes=None, digits=17):
    """Write a mesh as a plain OBJ, atomically: ``v`` lines, then ``f`` lines (nothing else).

    points : (n, 3) positions, each written with ``digits`` significant digits (17: every
        float64 - and so every float32 - reads back exactly; 7: compact, float32 to about
        its rounding)
    faces : (t, k) 0-based corner indices of faces of one size k (e.g. triangles); or,
        with ``face_sizes`` (f,) corners per face, the flat (sum of sizes,) corners, written
        grouped by size (their order does not matter); None: a point cloud (no ``f`` lines)
    """
    fmt = f"v %.{int(digits)}g %.{int(digits)}g %.{int(digits)}g"
    with atomic_path(path) as tmp, open(tmp, "w", encoding="ascii") as fh:
        np.savetxt(fh, np.asarray(points), fmt=fmt)
        if faces is None:
            return
        corners = np.asarray(faces, dtype=np.int64) + 1
        if face_sizes is None:
            np.savetxt(fh, corners.reshape(len(corners), -1),
                       fmt="f" + " %d" * corners.reshape(len(corners), -1).shape[1])
            return
        sizes = np.asarray(face_sizes, dtype=np.int64)
        ends = np.cumsum(sizes)
        for size in np.unique(sizes):
            rows = np.flatnonzero(sizes == size)
            idx = (ends[rows] - size)[:, None] + np.arange(size)
            np.savetxt(fh, corners[idx], fmt="f" + " %d" * int(size))
