"""Locks: each control point reaches its target exactly where the rig promises it.

A learned field at a smooth temperature does not interpolate: the control points lag
behind their targets. A lock corrects the weights near each control point c_i, inside a
ball of radius r_i (``0``: no lock for that control point). Two forms exist.

**Blend lock** (``defaults.lock``, rig format 3; what ``neuralmls train`` writes for the
surface objective). Near c_i the weights are blended towards control point i alone:

    w'(x) = (1 - a(x)) · w(x) + a_i(x) · e_i,    a_i(x) = λ_i(T) · φ(|x - c_i|² / r_i²),
    φ(u) = max(0, 1 - u)²,                         a(x) = Σ_i a_i(x)

with w = softmax(logits / T) the network's weights and e_i the one-hot row of control
point i. φ is 1 at c_i, falls smoothly (a polynomial in |x - c_i|²) and reaches 0 with
zero slope at r_i, so the correction has no kink and nothing changes beyond r_i. The radii
are at most half the distance to the nearest other control point, so no two balls
overlap: a(x) ≤ 1 and w' is a convex blend of two weight rows (non-negative, rows sum to
1, equal to e_i at c_i when λ_i = 1).

The strength λ_i depends on the temperature. With s_i(T) = softmax(L_i / T)_i the
network's own weight at c_i (L: the (k, k) logits at the control points, computed once
when the rig loads) and δ_i = 1 - s_i(T_d) its deficit at the rig's default
temperature T_d:

    λ_i(T) = 1                            if T <= T_d or 1 - s_i(T) <= δ_i
    λ_i(T) = δ_i / (1 - s_i(T))           otherwise

So at and below the default temperature every control point is one-hot at its own
position: rigid MLS maps it to its target exactly (interpolation). Above it the lock lifts
the weight at c_i by exactly δ_i - never more than it lifts it at T_d - so the control
points approach their targets smoothly as T rises (approximation), and no vertex is
pulled further ahead of its neighbours than the default temperature's small correction:
a singular lock at a high temperature pulls the one vertex at c_i all the way while its
neighbours lag (a needle). λ is continuous in T (1 at T_d from both sides). All of this
is a handful of elementwise operations on (n, k) arrays: the portable ONNX graphs compute
the same formula, with L and T_d as constants.

**Singular lock** (``defaults.lock_radius``, rigs of format 2): log(1 + ρ_i) with
ρ_i = (r_i / d_i - d_i / r_i)² (d_i < r_i) added to logit i / T, so the weight at c_i is
exactly 1 at every temperature. Rigs that record it keep loading and give the same
weights as before; new rigs do not write it (its needles, above).

Cost: per locked control point, one pass over the points' x coordinates finds the few
inside the slab |x - c_x| < r; the lock is evaluated on those alone (exact differences).
"""

import numpy as np

MAX_LOCK_RADIUS = 1e15  # like the control points' coordinates: squares stay finite
LOCK_FORMS = ("blend",)
OVERLAP_TOLERANCE = 1e-9  # relative slack on r_i + r_j <= |c_i - c_j| (rounding of the writer)


def _inside(points, centre, radius, xs, gap):
    """(rows, u): the points strictly inside the ball, u = (d / r)² in [0, 1)."""
    np.subtract(xs, centre[0], out=gap)
    rows = np.flatnonzero(np.abs(gap, out=gap) < radius)
    d = points[rows] - centre
    u = np.einsum("ij,ij->i", d, d) / (radius * radius)
    inside = u < 1.0
    return rows[inside], u[inside]


def nearest_distances(control_points):
    """(k,) float64: each control point's distance to its nearest other one (inf for k = 1).

    control_points : (k, 3) float
    """
    cps = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
    d = np.sqrt(((cps[:, None, :] - cps[None, :, :]) ** 2).sum(axis=2))
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def self_weights(anchor_logits, temperature):
    """(k,) float64: softmax(L / T)[i, i], each control point's own weight at itself.

    anchor_logits : (k, k) float, the network's logits at the control points
    """
    z = np.asarray(anchor_logits, dtype=np.float64) / float(temperature)
    z -= z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return np.diagonal(e) / e.sum(axis=1)


def deficits(anchor_logits, temperature):
    """(k,) float64: 1 - softmax(L / T)[i, i], how far each control point's own weight at
    itself falls short of 1, summed from the other entries of its row (no cancellation
    when that weight is close to 1; the portable graphs compute it the same way).

    anchor_logits : (k, k) float, the network's logits at the control points
    """
    z = np.asarray(anchor_logits, dtype=np.float64) / float(temperature)
    e = np.exp(z - z.max(axis=1, keepdims=True))
    own = np.diagonal(e).copy()
    np.fill_diagonal(e, 0.0)
    others = e.sum(axis=1)
    return others / (others + own)


def _profile(u):
    """φ as a function of u = (d / r)² in [0, 1): (1 - u)²."""
    return (1.0 - u) ** 2


class BlendLock:
    """The blend lock of a rig (see the module docstring).

    control_points : (k, 3) float; radius : (k,) float >= 0, no two balls overlapping
    anchor_logits : (k, k) float, the rig's network at its control points
    default_temperature : T_d, the rig's default temperature (exact at and below it)
    """

    form = "blend"

    def __init__(self, control_points, radius, anchor_logits, default_temperature):
        self.control_points = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
        self.radius = np.asarray(radius, dtype=np.float64).reshape(-1)
        self.anchor_logits = np.asarray(anchor_logits, dtype=np.float64)
        self.default_temperature = float(default_temperature)
        self.deficit = deficits(self.anchor_logits, self.default_temperature)

    def strengths(self, temperature):
        """(k,) float64 λ_i(T) in [0, 1]."""
        t = float(temperature)
        if t <= self.default_temperature:
            return np.ones(len(self.radius))
        lack = deficits(self.anchor_logits, t)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(lack <= self.deficit, 1.0, self.deficit / lack)

    def apply(self, points, weights, temperature):
        """Blend ``weights`` (n, k) float32 in place towards each control point near it.

        points : (n, 3) rig-space points, the rows of ``weights``
        returns : weights
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lam = self.strengths(temperature)
        xs = np.ascontiguousarray(pts[:, 0])
        gap = np.empty_like(xs)
        for i in np.flatnonzero((self.radius > 0) & (lam > 0)):
            rows, u = _inside(pts, self.control_points[i], self.radius[i], xs, gap)
            if not len(rows):
                continue
            a = (lam[i] * _profile(u)).astype(np.float32)
            block = weights[rows]
            block *= (np.float32(1.0) - a)[:, None]
            block[:, i] += a
            weights[rows] = block
        return weights

    def weights(self, points, logits, temperature, softmax):
        """The locked weights (n, k) float32 of ``logits`` at ``points``."""
        return self.apply(points, softmax(logits, temperature), temperature)


class SingularLock:
    """The singular lock of a format-2 rig (``defaults.lock_radius``)."""

    form = "singular"

    def __init__(self, control_points, radius):
        self.control_points = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
        self.radius = np.asarray(radius, dtype=np.float64).reshape(-1)

    def terms(self, points):
        """The lock's nonzero entries for these points (see :func:`lock_terms`)."""
        return lock_terms(points, self.control_points, self.radius)

    def weights(self, points, logits, temperature, softmax):
        return softmax(logits, temperature, self.terms(points))


def lock_terms(points, control_points, radii):
    """The singular lock's nonzero entries for these points.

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
        rows, u = _inside(pts, cps[i], radii[i], xs, gap)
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


def radii_overlap(control_points, radii):
    """True when two lock balls overlap (r_i + r_j > |c_i - c_j|, beyond rounding)."""
    cps = np.asarray(control_points, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    d = np.sqrt(((cps[:, None, :] - cps[None, :, :]) ** 2).sum(axis=2))
    reach = r[:, None] + r[None, :]
    np.fill_diagonal(reach, 0.0)
    return bool((reach > d * (1.0 + OVERLAP_TOLERANCE)).any())
