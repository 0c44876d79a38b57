"""The singular lock: each control point reaches its target exactly, at any temperature.

Plain MLS interpolates because its weight 1/d² goes to infinity at each control point.
A learned field at a smooth temperature does not: the control points lag behind their
targets. The lock restores the singularity only near each control point, as runtime
math on the rig's control points and its recorded radii (``defaults.lock_radius``):

    z_i(x) = logit_i(x) / T + log(1 + rho_i(x)),
    rho_i(x) = (r_i / d_i)² · max(0, 1 - (d_i / r_i)²)² = (r_i / d_i - d_i / r_i)²  (d_i < r_i)

with d_i = |x - c_i|, r_i the lock radius of control point i (0: no lock), and weights
softmax(z). So the network's unnormalised weight exp(logit_i / T) is multiplied by
(1 + rho_i): 1 outside r_i (nothing changes there; rho_i and its slope are 0 at r_i, so
the weights stay continuously differentiable), growing like (r_i / d_i)² inside, and a
point at c_i gets weight exactly 1 on control point i, so rigid MLS maps c_i to its target.

The lock is added after the division by the temperature: its reach and strength are then
the same at every T, and the temperature stays the dial of the network's field alone.
Added before it, the factor would be (1 + rho_i)^(1/T), whose region of noticeable effect
widens as T falls.

Cost: per locked control point, one pass over the points' x coordinates finds the few
inside the slab |x - c_x| < r; the lock is evaluated on those alone (exact differences).
About 4 ms per control point per million points here, memory O(n).
"""

import numpy as np

MAX_LOCK_RADIUS = 1e15  # like the control points' coordinates: squares stay finite


def lock_terms(points, control_points, radii):
    """The lock's nonzero entries for these points.

    points : (n, 3) float; control_points : (k, 3) float; radii : (k,) float >= 0
    returns : (rows, cols, values, exact_rows, exact_cols): log(1 + rho) (float32) at
        (rows, cols) for points strictly inside a lock but not at its centre, each pair
        once, and the points lying exactly on a locked control point (one-hot there)
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cps = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    parts = ([], [], [], [], [])
    xs = np.ascontiguousarray(pts[:, 0])
    gap = np.empty_like(xs)
    for i in np.flatnonzero(radii > 0):
        c, r2 = cps[i], radii[i] ** 2
        np.subtract(xs, c[0], out=gap)
        rows = np.flatnonzero(np.abs(gap, out=gap) < radii[i])
        d = pts[rows] - c
        u = np.einsum("ij,ij->i", d, d) / r2  # (d / r)²
        inside = u < 1.0
        rows, u = rows[inside], u[inside]
        at = u == 0.0
        parts[3].append(rows[at])
        parts[4].append(np.full(int(at.sum()), i))
        parts[0].append(rows[~at])
        parts[1].append(np.full(int((~at).sum()), i))
        parts[2].append(np.log1p((1.0 - u[~at]) ** 2 / u[~at]).astype(np.float32))
    if not parts[0]:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0, np.float32), empty, empty
    return tuple(np.concatenate(p) for p in parts)


def check_lock_radius(value, k):
    """The lock radii as a (k,) float64 array, or None if ``value`` is not k numbers in
    [0, MAX_LOCK_RADIUS] (booleans are not numbers here)."""
    if not isinstance(value, list) or len(value) != k or not all(
            isinstance(r, (int, float)) and not isinstance(r, bool) for r in value):
        return None
    try:
        radii = np.asarray(value, dtype=np.float64)
    except OverflowError:  # an integer beyond float range
        return None
    if not (np.isfinite(radii) & (radii >= 0) & (radii <= MAX_LOCK_RADIUS)).all():
        return None
    return radii
