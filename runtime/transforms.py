"""4×4 transforms in the row-vector convention (USD's, and glTF's column-major matrices
read row by row) and rotations as quaternions.

Points are rows: ``x_world = x_local · M[:3, :3] + M[3, :3]`` (then a homogeneous divide
for projective matrices). Linear maps of points are column-convention (3, 3) matrices, as
the MLS solvers return them. Quaternions are (w, x, y, z).
"""

import numpy as np

from .rotations import _horn_matrix, _quaternion_eigh, best_rotation


def np_matrix(gf_matrix):
    """A 4×4 float64 array from a row-major 4×4 matrix (pxr Gf.Matrix4d, glTF's
    column-major list read as rows: both are the row-vector convention)."""
    return np.array(gf_matrix, dtype=np.float64).reshape(4, 4)


def is_affine(m):
    return np.allclose(m[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-12)


def is_translation(m):
    """The 4×4 matrix only translates: its 3×3 part is exactly the identity (affine)."""
    return bool(np.array_equal(m[:3, :3], _EYE3)) and is_affine(m)


_EYE3 = np.eye(3)


def to_world(local, m):
    """Row-vector points (n, 3) through a USD 4×4 matrix (homogeneous divide if projective).
    A pure translation (most prims of a stage) is one addition: the same floats as the
    product with the identity, without its pass over the points."""
    if is_translation(m):
        return local + m[3, :3]
    h = local @ m[:3, :3] + m[3, :3]
    if is_affine(m):
        return h
    w = local @ m[:3, 3] + m[3, 3]
    return h / w[:, None]


def to_local(world, m):
    return to_world(world, np.linalg.inv(m))


def invertible(m):
    """Points can be taken back to local space: det of the 3×3 part (affine) or of the
    whole matrix (projective) is far from zero."""
    if not np.isfinite(m).all():
        return False
    part = m[:3, :3] if is_affine(m) else m
    scale = max(float(np.abs(part).max()), 1e-300)
    return abs(np.linalg.det(part)) > 1e-12 * scale ** len(part)


def linear_invertible(m):
    """The 3×3 linear part of a 4×4 matrix is far from singular (linear maps and normals
    can go to the local space)."""
    a = m[:3, :3]
    scale = max(float(np.abs(a).max()), 1e-300)
    return abs(np.linalg.det(a)) > 1e-12 * scale ** 3


def maps_to_local(maps, m):
    """World-space column-vector linear maps (n, 3, 3) -> the prim's local space, or None
    when the transform's linear part is singular (possible for projective matrices)."""
    if not linear_invertible(m):
        return None
    a = m[:3, :3].T  # column convention: x_w = A x_l + t
    if np.array_equal(a, _EYE3):  # a translation leaves the maps as they are
        return maps
    return np.linalg.inv(a) @ maps @ a


def quat_multiply(a, b):
    """Hamilton products of (n, 4) quaternions stored (w, x, y, z)."""
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=1)


def matrix_to_quaternion(r):
    """Rotation matrices (n, 3, 3) -> unit quaternions (n, 4) as (w, x, y, z)."""
    # The rotation maximising tr(Rᵀ M) for M = R is R itself: reuse Horn's matrix with
    # S = Rᵀ, whose top eigenvector is exactly R's quaternion.
    return _quaternion_eigh(_horn_matrix(np.swapaxes(r, 1, 2)))


def nearest_rotation(m):
    """Closest proper rotation to each (n, 3, 3) matrix."""
    return best_rotation(np.swapaxes(m, 1, 2))
