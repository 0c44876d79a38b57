"""Normals that fit the deformed surface.

Turning a normal by the local MLS rotation ignores how the transform varies across
space: where a part stretches or bends, the rotated normal is no longer perpendicular
to the deformed surface. Two exact-in-the-limit replacements, one per kind of asset:

Meshes (faces known)
    Corners are grouped by the authored normal they use (an OBJ ``vn`` index, a USD
    vertex, face, or (vertex, value) of a faceVarying primvar). For each group the
    angle-weighted normal of the faces it touches is computed at rest (N0) and after
    deformation (N1), and the authored normal is turned by the minimal rotation taking
    N0 to N1. An authored normal equal to the recomputed one becomes the deformed
    surface's own normal; an authored deviation (custom or smoothed normals) is carried
    over; a split normal (hard edge) only sees the faces on its side, so it stays split.
Point clouds (no faces)
    The normal of the deformed surface at x is the inverse transpose of the Jacobian J
    of x -> T_x(x) applied to the rest normal; only J on the tangent plane matters
    (cof(J) n = J t1 x J t2 for an orthonormal frame t1, t2, n). J t is taken by central
    differences of the deformation along two tangents (4 extra deformed points per
    point, through the rig's weights).

Groups or points where these are undefined (no faces, degenerate faces, a turn of
about 180°) keep the per-point linear-map result given as the fallback.
"""

import math

import numpy as np

from .compiled import Kernels
from .cpu import default_threads, run_blocks

CHUNK_CORNERS = 1 << 19  # face corners per block: bounds the temporaries (~150 MB)
COMPILED_MIN_CORNERS = 1 << 20  # fewer: numpy is about as fast as loading numba
CHUNK_ELEMENTS = 1 << 16  # normal elements turned per block (~15 MB of temporaries)
CHUNK_PROBED = 1 << 17  # cloud points whose Jacobian is probed at once (4 probes each)


def kernels():
    """The compiled normal sums ({name: function}), or None without numba (loads them)."""
    return _KERNELS.get()


def status():
    """'compiled (numba X)', or why the numpy path computes the normal sums."""
    return _KERNELS.status()


def prefetch():
    """Start loading the compiled normal sums in the background (for a mesh of at least
    COMPILED_MIN_CORNERS corners about to be refitted)."""
    _KERNELS.prefetch()


def _unit(v, eps=1e-300):
    """Rows of v (n, 3) normalised; rows shorter than eps become zero."""
    length = np.linalg.norm(v, axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(length > eps, v / np.maximum(length, eps), 0.0)


def corner_weighted_normals(point_sets, face_sizes, face_vertices, corner_group, n_groups):
    """Sum over each group of (face unit normal × corner angle), for each point set.

    point_sets : list of (n, 3) float arrays sharing one topology (e.g. rest, deformed)
    face_sizes : (f,) int; face_vertices : (sum(face_sizes),) int
    corner_group : (sum(face_sizes),) int, group of each face corner (-1: none)
    returns : list of (n_groups, 3) float64, not normalised (zero where a group has no area)
    """
    sets = [np.asarray(p, dtype=np.float64) for p in point_sets]
    sizes = np.asarray(face_sizes, dtype=np.int64)
    corners, group = _indices(face_vertices), _indices(corner_group)
    out = [np.zeros((n_groups, 3)) for _ in sets]
    if not len(sizes) or not n_groups:
        return out
    ends = np.cumsum(sizes)
    compiled = _KERNELS.get() if len(corners) >= COMPILED_MIN_CORNERS else None
    blocks, face_lo = [], 0  # (face_lo, face_hi, first corner, end corner)
    while face_lo < len(sizes):  # blocks of whole faces, ~CHUNK_CORNERS corners each
        first = int(ends[face_lo] - sizes[face_lo])
        face_hi = max(int(np.searchsorted(ends, first + CHUNK_CORNERS, side="right")), face_lo + 1)
        blocks.append((face_lo, face_hi, first, int(ends[face_hi - 1])))
        face_lo = face_hi
    if compiled is None:
        for face_lo, face_hi, first, last in blocks:
            _accumulate(out, sets, sizes[face_lo:face_hi], corners[first:last],
                        group[first:last])
        return out

    def one_set(i):
        """The same arithmetic in the same order as :func:`_accumulate`, per corner:
        identical sums. Each block's sums go to ``acc`` as numpy's bincounts do, over just
        the range of groups the block names (adding +0.0 to the others would change
        nothing)."""
        acc, pts, temp = out[i], sets[i], np.zeros((n_groups, 3))
        for face_lo, face_hi, first, last in blocks:
            g, sz, cn = group[first:last], sizes[face_lo:face_hi], corners[first:last]
            face_n, y, x = np.empty((len(sz), 3)), np.empty(len(cn)), np.empty(len(cn))
            compiled["terms"](pts, sz, cn, g, face_n, y, x)
            np.arctan2(y, x, out=y)  # numpy's, as the numpy path: one atan2 for both
            compiled["add"](sz, g, face_n, y, temp)
            lo, hi = max(int(g.min()), 0), int(g.max()) + 1
            if hi > lo:
                acc[lo:hi] += temp[lo:hi]
                temp[lo:hi] = 0.0

    # the point sets are independent: one thread each (the kernel releases the GIL)
    run_blocks(one_set, range(len(sets)), min(len(sets), default_threads()), limit_blas=False)
    return out


def _indices(a):
    """An index array as int32 or int64, as given (a large mesh's int32 tables are not
    copied; the compiled sums take both)."""
    a = np.asarray(a)
    return a if a.dtype in (np.int32, np.int64) else a.astype(np.int64)


def _unit_in_place(v):
    """:func:`_unit` of v (n, 3) float64 written into v, block by block (bounded memory;
    the same floats row by row); returns v."""
    for lo in range(0, len(v), CHUNK_ELEMENTS):
        v[lo:lo + CHUNK_ELEMENTS] = _unit(v[lo:lo + CHUNK_ELEMENTS])
    return v


def _cross(a, b):
    """Row-wise cross products of (n, 3) arrays (faster than np.cross on long arrays)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


# The order of every sum below is written out, one IEEE operation per array operation
# (elementwise products, sums and square roots are correctly rounded, so equal on every
# CPU), never left to numpy's reductions (reduceat's pairwise blocks, einsum's and
# norm's SIMD lanes depend on the numpy build and the CPU's vector width). The compiled
# sums (_corner_terms, _add_terms) do the same operations in the same order and take the
# angles from the same np.arctan2, so both paths give the same floats on every CPU.

def _length(x, y, z):
    """sqrt((x² + y²) + z²), elementwise (float arrays or scalars)."""
    return np.sqrt((x * x + y * y) + z * z)


def _dot3(ax, ay, az, bx, by, bz):
    """a·b as ((0 + ax bx) + az bz) + (0 + ay by), elementwise: the order numpy's einsum
    used for the dot of 3 on the CPUs these sums were first checked on, so the results
    there are those of before (0 + p turns a -0.0 product into +0.0)."""
    return ((0.0 + ax * bx) + az * bz) + (0.0 + ay * by)


def _newell_sums(terms, starts, sizes):
    """Per face, the sum of its corners' terms (c, 3) in corner order,
    ((t0 + t1) + t2) + ...; faces are taken largest first, so each step adds one corner
    to the faces that have one more (sum(sizes) additions, max(sizes) steps)."""
    total = terms[starts]  # a copy: the first corner's term of every face
    order = np.argsort(-sizes, kind="stable")
    neg_sorted = -sizes[order]
    for c in range(1, int(sizes.max(initial=0))):
        faces = order[:int(np.searchsorted(neg_sorted, -c, side="left"))]  # size > c
        total[faces] += terms[starts[faces] + c]
    return total


def _accumulate(out, sets, sizes, corners, group):
    """Add one block of whole faces' corner contributions into each ``out`` (g, 3)."""
    keep = sizes >= 3  # points and edges (and empty 'f' lines) have no normal to give
    if not keep.all():
        corner_keep = np.repeat(keep, sizes)
        sizes, corners, group = sizes[keep], corners[corner_keep], group[corner_keep]
        if not len(sizes):
            return
    starts = np.cumsum(sizes) - sizes  # each face's first corner within the block
    n_c = len(corners)
    nxt = np.arange(1, n_c + 1)
    nxt[starts + sizes - 1] = starts  # the last corner of a face wraps to its first
    prv = np.arange(-1, n_c - 1)
    prv[starts] = starts + sizes - 1
    use = group >= 0
    g = group[use]
    v, v_next, v_prev = corners, corners[nxt], corners[prv]
    origin_v = np.repeat(corners[starts], sizes)
    for acc, pts in zip(out, sets, strict=True):
        p, p_next = pts[v], pts[v_next]
        origin = pts[origin_v]
        # Newell's normal of each polygon (relative to its first corner), normalised
        s = _newell_sums(_cross(p - origin, p_next - origin), starts, sizes)
        length = _length(s[:, 0], s[:, 1], s[:, 2])[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            face_n = np.where(length > 1e-300, s / length, 0.0)
        e1, e2 = p_next - p, pts[v_prev] - p
        k = _cross(e1, e2)
        angle = np.arctan2(_length(k[:, 0], k[:, 1], k[:, 2]),
                           _dot3(e1[:, 0], e1[:, 1], e1[:, 2], e2[:, 0], e2[:, 1], e2[:, 2]))
        contrib = np.repeat(face_n, sizes, axis=0)[use] * angle[use, None]
        for axis in range(3):  # bincount adds in corner order, from 0.0
            acc[:, axis] += np.bincount(g, weights=contrib[:, axis], minlength=len(acc))


def _corner_terms(pts, sizes, corners, group, face_n, y, x):
    """Compiled first half of :func:`_accumulate` for one point set and block: each
    face's unit Newell normal into face_n (f, 3) (zero for faces of < 3 corners or no
    area), and for each corner in a group the arguments of its angle,
    y = |e1 × e2| and x = e1 · e2, into y, x (c,) (0 elsewhere), in the numpy path's
    order."""
    start = 0
    for f in range(len(sizes)):
        m = sizes[f]
        face_n[f, 0] = face_n[f, 1] = face_n[f, 2] = 0.0
        if m < 3:
            for c in range(m):
                y[start + c] = x[start + c] = 0.0
            start += m
            continue
        o = corners[start]
        ox, oy, oz = pts[o, 0], pts[o, 1], pts[o, 2]
        sx = sy = sz = 0.0
        for c in range(m):
            a = corners[start + c]
            b = corners[start + (c + 1 if c + 1 < m else 0)]
            ax, ay, az = pts[a, 0] - ox, pts[a, 1] - oy, pts[a, 2] - oz
            bx, by, bz = pts[b, 0] - ox, pts[b, 1] - oy, pts[b, 2] - oz
            cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
            if c == 0:
                sx, sy, sz = cx, cy, cz
            else:
                sx, sy, sz = sx + cx, sy + cy, sz + cz
        length = math.sqrt((sx * sx + sy * sy) + sz * sz)
        if length > 1e-300:
            face_n[f, 0], face_n[f, 1], face_n[f, 2] = sx / length, sy / length, sz / length
        for c in range(m):
            y[start + c] = x[start + c] = 0.0
            if group[start + c] < 0:
                continue
            v = corners[start + c]
            nxt = corners[start + (c + 1 if c + 1 < m else 0)]
            prv = corners[start + (c - 1 if c > 0 else m - 1)]
            px, py, pz = pts[v, 0], pts[v, 1], pts[v, 2]
            e1x, e1y, e1z = pts[nxt, 0] - px, pts[nxt, 1] - py, pts[nxt, 2] - pz
            e2x, e2y, e2z = pts[prv, 0] - px, pts[prv, 1] - py, pts[prv, 2] - pz
            kx = e1y * e2z - e1z * e2y
            ky = e1z * e2x - e1x * e2z
            kz = e1x * e2y - e1y * e2x
            y[start + c] = math.sqrt((kx * kx + ky * ky) + kz * kz)
            x[start + c] = ((0.0 + e1x * e2x) + e1z * e2z) + (0.0 + e1y * e2y)
        start += m


def _add_terms(sizes, group, face_n, angle, temp):
    """Compiled second half: temp (g, 3) += face unit normal × angle (c,) for each corner
    in a group, in corner order (as the numpy path's bincounts add them)."""
    start = 0
    for f in range(len(sizes)):
        m = sizes[f]
        if m >= 3:
            nx, ny, nz = face_n[f, 0], face_n[f, 1], face_n[f, 2]
            for c in range(m):
                g = group[start + c]
                if g >= 0:
                    a = angle[start + c]
                    temp[g, 0] += nx * a
                    temp[g, 1] += ny * a
                    temp[g, 2] += nz * a
        start += m


def self_test_inputs(seed=0, n=500, faces=1000):
    """A polygon soup (points (n, 3), sizes (f,), corners, groups) on which any change of
    summation order shows: coordinates over 40 orders of magnitude, signed zeros,
    repeated vertices, faces of 1 to 6 and of 7 to 40 corners (past numpy's 8-wide
    pairwise blocks), groups used by many corners."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-20, 20, size=(n, 1))
    pts[:n // 10] = 0.0
    pts[n // 10:n // 5] *= -0.0
    sizes = rng.integers(1, 7, size=faces)
    sizes[::25] = rng.integers(7, 41, size=len(sizes[::25]))
    corners = rng.integers(0, n, size=int(sizes.sum()))
    group = rng.integers(-1, n // 4, size=len(corners))
    return pts, sizes, corners, group


def _self_test(found):
    """Compile now (both index widths: an OBJ's tables are int32) and check against the
    numpy path, bit for bit, on :func:`self_test_inputs`. Both paths do the same
    operations in one written order, so this holds on every CPU; a failure means the
    compiler reordered something, and the numpy path is kept."""
    pts, sizes, corners, group = self_test_inputs()
    want = [np.zeros((len(pts), 3))]
    _accumulate(want, [pts], sizes, corners, group)
    for kind in (np.int64, np.int32):
        got = np.zeros((len(pts), 3))
        c, g = corners.astype(kind), group.astype(kind)
        face_n, y, x = np.empty((len(sizes), 3)), np.empty(len(c)), np.empty(len(c))
        found["terms"](pts, sizes, c, g, face_n, y, x)
        np.arctan2(y, x, out=y)
        found["add"](sizes, g, face_n, y, got)
        if not np.array_equal(got, want[0]):
            raise RuntimeError("normals kernel self-test: results differ from numpy's")


def minimal_rotation_apply(a, b, v):
    """Rotate v (n, 3) by the smallest rotation taking unit a (n, 3) to unit b (n, 3).

    R v = (a·b) v + (a×b)×v + (a×b)((a×b)·v)/(1 + a·b); undefined for a·b = -1.
    """
    c = np.einsum("ij,ij->i", a, b)
    w = _cross(a, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.einsum("ij,ij->i", w, v) / (1.0 + c)
    return c[:, None] * v + _cross(w, v) + w * k[:, None]


def fitted_mesh_normals(normals, element_group, corner_group, face_sizes, face_vertices,
                        rest, deformed, fallback):
    """Authored mesh normals carried onto the deformed surface (see the module docstring).

    normals : (e, 3) authored normals (OBJ vn lines, USD normal elements)
    element_group : (e,) int, the group of each element (0..g-1)
    corner_group : (c,) int, the group of each face corner (-1: none)
    face_sizes, face_vertices : the polygons (f,), (c,)
    rest, deformed : (n, 3) points before and after deformation (same space as normals)
    fallback : what an element whose group is undefined gets (e.g. the linear-map result):
        (e, 3) normals, or a callable elements (m,) int -> (m, 3) normals, called once
        with just those elements (non-zero authored normals in an undefined group; often
        none), so a costly fallback is computed only where it is used
    returns : (e, 3) float64 unit normals (zero authored normals stay zero)
    """
    normals = np.asarray(normals, dtype=np.float64)
    element_group = np.asarray(element_group, dtype=np.int64)
    n_groups = int(max(element_group.max(initial=-1), np.max(corner_group, initial=-1)) + 1)
    n0, n1 = corner_weighted_normals([rest, deformed], face_sizes, face_vertices, corner_group,
                                     n_groups)
    scale = max(float(np.abs(n0).max(initial=0.0)), 1e-300)
    ok = (np.linalg.norm(n0, axis=1) > 1e-9 * scale) & (np.linalg.norm(n1, axis=1) > 1e-9 * scale)
    u0, u1 = _unit_in_place(n0), _unit_in_place(n1)
    ok &= np.einsum("ij,ij->i", u0, u1) > -0.999
    g = element_group
    out = np.empty_like(normals)

    def turn(lo):  # bounded temporaries; row by row the same arithmetic
        gb, hi = g[lo:lo + CHUNK_ELEMENTS], lo + CHUNK_ELEMENTS
        out[lo:hi] = _unit(minimal_rotation_apply(u0[gb], u1[gb], normals[lo:hi]))

    run_blocks(turn, range(0, len(g), CHUNK_ELEMENTS), default_threads(), limit_blas=False)
    nonzero = np.abs(normals).sum(axis=1) > 0
    need = np.flatnonzero(~(ok[g] & (g >= 0)) & nonzero)
    if len(need):
        out[need] = (fallback(need) if callable(fallback)
                     else np.asarray(fallback, dtype=np.float64)[need])
    out[~nonzero] = 0.0
    return out


def value_groups(keys):
    """Group ids (m,) for rows of an (m, d) key array (equal rows share a group)."""
    _, inverse = np.unique(np.asarray(keys), axis=0, return_inverse=True)
    return inverse.reshape(-1)


def tangent_frames(normals):
    """Two unit tangents (n, 3), (n, 3) with t1 × t2 = n for unit normals (n, 3)."""
    n = _unit(np.asarray(normals, dtype=np.float64))
    helper = np.where((np.abs(n[:, 0]) < 0.9)[:, None], [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = _unit(np.cross(helper, n))
    t2 = np.cross(n, t1)
    return t1, t2


def jacobian_maps(points, normals, deform, linear_maps, step):
    """Per-point linear maps whose normal transform follows the deformed surface.

    Returns L (n, 3, 3) with L t = J t on each point's tangent plane (J the Jacobian of
    x -> T_x(x), by central differences of ``deform`` with ``step``) and L n = M n
    (M the given linear map), so ``transform_normals(normals, L)`` is
    normalise(J⁻ᵀ n). Points with zero normals keep M.

    points : (n, 3); normals : (n, 3) in the same space
    deform : callable (m, 3) -> (m, 3), the deformation (e.g. rig.deform with targets)
    linear_maps : (n, 3, 3) the MLS linear maps at the points
    step : float, the difference step (in the points' units)
    """
    pts = np.asarray(points, dtype=np.float64)
    maps = np.asarray(linear_maps, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    out = np.empty((len(pts), 3, 3))
    for lo in range(0, len(pts), CHUNK_PROBED):  # bounded: the probes' weights and maps
        rows = slice(lo, lo + CHUNK_PROBED)
        p, m = pts[rows], maps[rows]
        t1, t2 = tangent_frames(normals[rows])
        n = np.cross(t1, t2)
        probes = np.concatenate([p + step * t1, p - step * t1, p + step * t2, p - step * t2])
        moved = np.asarray(deform(probes), dtype=np.float64).reshape(4, len(p), 3)
        jt1 = (moved[0] - moved[1]) / (2.0 * step)
        jt2 = (moved[2] - moved[3]) / (2.0 * step)
        jn = np.einsum("nij,nj->ni", m, n)
        image = np.stack([jt1, jt2, jn], axis=2)  # columns L t1, L t2, L n
        frame = np.stack([t1, t2, n], axis=2)  # orthonormal: inverse = transpose
        valid = (np.linalg.norm(n, axis=1) > 0.5)
        out[rows] = np.where(valid[:, None, None], image @ np.swapaxes(frame, 1, 2), m)
    return out


def difference_step(points):
    """The finite-difference step for :func:`jacobian_maps`: 1e-3 of the bounding-box
    diagonal (float32 weights keep ~1e-4 relative accuracy at that step)."""
    pts = np.asarray(points, dtype=np.float64)
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) if len(pts) else 0.0
    return 1e-3 * diag if diag > 0 else 1e-3


_KERNELS = Kernels(globals(), {"terms": _corner_terms, "add": _add_terms},
                   self_test=_self_test)
