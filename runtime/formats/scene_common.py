"""What the scene formats (USD and glTF) share, owned by neither: a skinned piece's
per-point blended matrices (:class:`SkinBinding`, read through UsdSkel or a glTF skin),
the test of which 3x3 maps can be inverted, and the selection of pieces by path patterns.
"""

import fnmatch
from dataclasses import dataclass

import numpy as np

from .base import FormatOption

# the option both scene formats declare (fnmatch patterns of piece paths)
PRIM = FormatOption("prim", "prims", "use only prims (glTF: nodes) whose path (or an "
                    "ancestor's) matches this fnmatch pattern (repeatable)",
                    ("train", "deform", "view"), "multi")


@dataclass
class SkinBinding:
    """How one skinned prim is displayed at rest, or why it is not deformed."""

    path: str
    skeleton: str  # Skeleton prim path
    skip: str = None  # reason when the prim cannot be deformed as skinned
    query: object = None  # UsdSkel.SkinningQuery
    skel_query: object = None  # UsdSkel.SkeletonQuery
    lin: np.ndarray = None  # (n, 3, 3) row-vector linear parts of A at rest
    offset: np.ndarray = None  # (n, 3) translations of A at rest

    def to_world(self, local):
        """Bind-space points (n, 3) -> displayed world points (n, 3)."""
        return np.einsum("ni,nij->nj", local, self.lin) + self.offset

    def to_bind(self, world):
        """World points (n, 3) -> bind-space points (n, 3) through each point's A⁻¹,
        and a (n,) mask of the points whose A is invertible (others are left NaN)."""
        ok = invertible_rows(self.lin)
        out = np.full_like(world, np.nan)
        rhs = (world - self.offset)[ok]
        out[ok] = np.linalg.solve(np.swapaxes(self.lin[ok], 1, 2), rhs[:, :, None])[:, :, 0]
        return out, ok

    def maps_to_bind(self, maps, rows=None):
        """World column-vector linear maps (n, 3, 3) -> bind space: a⁻¹ · L · a with
        a = Aᵀ (the 3×3 part, column convention); identity where A is singular.
        rows : (m,) int, the points the m maps belong to (None: all n points)."""
        lin = self.lin if rows is None else self.lin[rows]
        a = np.swapaxes(lin, 1, 2)
        ok = invertible_rows(lin)
        out = np.broadcast_to(np.eye(3), maps.shape).copy()
        out[ok] = np.linalg.solve(a[ok], maps[ok] @ a[ok])
        return out


def invertible_rows(lin):
    """(n, 3, 3) -> (n,) bool: det far from zero relative to the entries' size."""
    scale = np.maximum(np.abs(lin).max(axis=(1, 2)), 1e-300)
    det = np.linalg.det(lin)
    return np.isfinite(det) & (np.abs(det) > 1e-12 * scale ** 3)



def selected(path, patterns):
    """Whether the piece at ``path`` (a USD prim path or a glTF node path, '/'-separated) is
    selected by the fnmatch ``patterns`` (None or empty: everything); a pattern matching an
    ancestor selects its subtree."""
    if not patterns:
        return True
    parts = path.split("/")
    prefixes = ["/".join(parts[:i]) for i in range(2, len(parts) + 1)]
    return any(fnmatch.fnmatchcase(pre, pat) for pat in patterns for pre in prefixes)
