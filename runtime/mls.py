"""Moving Least Squares deformation driven by per-point control-point weights.

At a point x with weights w (k,) over control points P (k, 3) -> Q (k, 3), MLS finds
the transform T_x minimising Σ_i w_i |T_x(p_i) - q_i|². With normalised weights ŵ
(rows sum to 1) the centroids are p* = ŵP and q* = ŵQ, and with p̂ = p - p*,
q̂ = q - q*:

- rigid:      T(x) = R (x - p*) + q*,  R the rotation maximising tr(R S),
              S = Σ ŵ_i p̂_i q̂_iᵀ = ŵ·vec(p_i q_iᵀ) - p* q*ᵀ  (det R = +1 always);
- similarity: T(x) = s R (x - p*) + q*,  s = tr(R S) / Σ ŵ_i |p̂_i|²;
- affine:     T(x) = Aᵀ (x - p*) + q*,  A = (Σ ŵ_i p̂_i p̂_iᵀ)⁻¹ S.

Scaling the weights of a point by any positive factor changes nothing (Proposition 1
of the NeuralMLS supplement for the rigid case; true for all three here because the
weights are normalised first), so softmax output can be passed as is.

Everything is one GEMM per block of points plus closed-form per-point 3×3 algebra on
contiguous per-component arrays: no Python loop over points, no (N, k, 3, 3) temporary.
The moments are taken relative to each point's dominant control point r:
Σ ŵ (p - p_r)(q - q_r)ᵀ - (p* - p_r)(q* - q_r)ᵀ equals S exactly but has no
cancellation, which matters at low temperature where the weights are nearly one-hot
and S is tiny. The best rotation uses Horn's quaternion form in closed form
(:mod:`.rotations`). Blocks run in parallel threads.
"""

import numpy as np

from . import mls_kernel
from .modes import MLS_MODES
from .cpu import default_threads, run_blocks
from .rotations import (  # noqa: F401 (the rotation helpers, named from here as before)
    _adjugate_columns, _cofactors, _horn_matrix, _matrices_to_soa, _quaternion_eigh,
    _quaternion_to_soa, _rotation_soa, _soa_to_matrices, _sym4_minors, _top_eigenvalue,
    best_rotation, best_rotation_svd, quaternion_to_matrix)

# Rigid and similarity MLS of large inputs use the compiled kernel (mls_kernel, needs
# numba: the 'fast' extra) when it is available. "auto": for calls of at least
# KERNEL_MIN_POINTS points (loading numba costs ~0.5-1 s once per process, which small
# inputs would not win back); True: always; False: never. backend() says what is used.
use_kernel = "auto"
KERNEL_MIN_POINTS = 100_000

CHUNK = 16384  # points per block: keeps the per-component temporaries in cache (measured)
MODES = MLS_MODES  # the modes a rig may name (runtime.modes)


def backend(n=None):
    """What solves rigid/similarity MLS of n points (None: a large input): the compiled
    kernel ('compiled (numba X)') or 'numpy' with the reason. Loads the kernel if needed."""
    if _kernel_for(KERNEL_MIN_POINTS if n is None else n):
        return mls_kernel.status()
    if not use_kernel:
        return "numpy (use_kernel is False)"
    if use_kernel == "auto" and (n is not None and n < KERNEL_MIN_POINTS):
        return f"numpy (fewer than {KERNEL_MIN_POINTS} points)"
    return f"numpy ({mls_kernel.status()})"


SOLVERS = ("auto", "numpy", "compiled")


def prefetch():
    """Start loading the compiled kernel in the background for a coming large call (unless
    ``use_kernel`` is False), so numba's start-up overlaps other work. Callers start it
    before importing pxr's modules or after, never while (both loading extension modules
    in two threads at once can deadlock)."""
    if use_kernel:
        mls_kernel.prefetch()


def _kernel_for(n, solver=None):
    """Whether the compiled kernel solves n points: ``solver`` "numpy"/"compiled" decides
    for one call; None follows the process default ``use_kernel``."""
    if solver not in (None, *SOLVERS):
        raise ValueError(f"unknown MLS solver {solver!r} (one of {', '.join(SOLVERS)})")
    use = {None: use_kernel, "auto": "auto", "numpy": False, "compiled": True}[solver]
    if use is False or (use == "auto" and n < KERNEL_MIN_POINTS):
        return False
    return mls_kernel.kernel() is not None


def _check(points, weights, sources, targets):
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(weights)
    p = np.asarray(sources, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    if w.ndim != 2 or w.shape != (len(x), len(p)):
        raise ValueError(f"weights must be (n, k) = ({len(x)}, {len(p)}), got {w.shape}")
    if q.shape != p.shape:
        raise ValueError(f"targets {q.shape} must match sources {p.shape}")
    return x, w, p, q


def _outer_rows(a, b):
    """Row-wise outer products of (k, 3) arrays, flattened to (k, 9)."""
    return (a[:, :, None] * b[:, None, :]).reshape(len(a), 9)


def _inverse_sym3(a):
    """Inverses of (A + λI) for symmetric positive semi-definite 3×3 matrices A given as
    (9, n), already scaled to unit trace (or zero); λ = 1e-10 (1 where A = 0), well above
    round-off so rank-deficient A (coplanar or collinear control points) stay stable."""
    trace = a[0] + a[4] + a[8]
    ridge = np.where(trace > 0, 1e-10, 1.0)
    m00, m11, m22 = a[0] + ridge, a[4] + ridge, a[8] + ridge
    m01, m02, m12 = a[1], a[2], a[5]
    c00, c01, c02, c10, c11, c12, c20, c21, c22 = _cofactors(m00, m01, m02, m01, m11, m12,
                                                             m02, m12, m22)
    det = m00 * c00 + m01 * c10 + m02 * c20
    return np.stack([c00, c10, c20, c01, c11, c21, c02, c12, c22]) / det  # adjugate / det


def _linear_part_soa(s, a, spread, mode, rotation, tiny):
    """Per-point linear maps (9, n) row-major from the moments (9, n).

    tiny : (n,) moments at or below this are round-off, not geometry (see _solve_block):
    a zero covariance gives the identity rotation, a zero spread unit scale, a zero
    second moment the identity affine map - the same answer whatever the point order.
    """
    if mode == "affine":
        # M = A⁻¹ S, written as I + (A + λI)⁻¹ (S - A): equal for full-rank A, and where the
        # weighted control points do not span 3-D (k < 4, coplanar) the missing directions
        # keep the identity instead of collapsing. lin = Mᵀ.
        trace = a[0] + a[4] + a[8]
        significant = trace > tiny
        inv_trace = np.where(significant, 1.0 / np.where(significant, trace, 1.0), 0.0)
        ai = _inverse_sym3(a * inv_trace)  # scale-free: the weights may be ~1e-100
        d = (s - a) * inv_trace
        eye = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
        return np.stack([eye[3 * i + j] + sum(ai[3 * j + m] * d[3 * m + i] for m in range(3))
                         for i in range(3) for j in range(3)])
    if rotation is best_rotation:
        lin = _rotation_soa(s, tiny)
    else:
        lin = _matrices_to_soa(rotation(_soa_to_matrices(
            s * (np.sqrt(np.einsum("in,in->n", s, s)) > tiny))))
    if mode == "similarity":
        s_geo = s * (np.sqrt(np.einsum("in,in->n", s, s)) > tiny)
        tr = sum(lin[3 * i + j] * s_geo[3 * j + i] for i in range(3) for j in range(3))
        significant = spread > tiny
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(significant, tr / np.where(significant, spread, 1.0), 1.0)
        lin = lin * scale
    return lin


def _rest_table(p, mode):
    """Rows of per-control-point quantities of the sources alone whose weighted sums are
    raw moments: p (3), then vec(p pᵀ) (9, affine) or |p|² (1, similarity), and last a
    row of ones (the weights' sum)."""
    rows = [p.T]
    if mode == "affine":
        rows.append(_outer_rows(p, p).T)
    elif mode == "similarity":
        rows.append(np.einsum("ij,ij->i", p, p)[None])
    rows.append(np.ones((1, len(p))))
    return np.ascontiguousarray(np.vstack(rows))


def _pose_table(p, q):
    """Rows whose weighted sums are the target moments: q (3), vec(p qᵀ) (9)."""
    return np.ascontiguousarray(np.vstack([q.T, _outer_rows(p, q).T]))


def _outer_soa(a, b):
    """Per-point outer products of (3, n) arrays -> (9, n) row-major."""
    return (a[:, None, :] * b[None, :, :]).reshape(9, -1)


class _RestBlock:
    """The target-independent part of MLS for one block of points (see _rest_block)."""

    __slots__ = ("weights_t", "inv_total", "dominant", "c", "e", "pr", "wp", "epr", "a",
                 "spread", "rel")


def _rest_block(x, w, p, mode):
    """Everything of one block that depends on the points, weights and sources only.

    x : (m, 3) centred points; w : (m, k) weights; p : (k, 3) centred sources.
    Moments are taken relative to each point's dominant control point r: with W' the
    weights without w_r and c = Σ W' = 1 - ŵ_r (summed, so exact even when ŵ_r is
    1 - 1e-30), Σ ŵ (p - p_r)(q - q_r)ᵀ = W'·vec(pqᵀ) - p_r (W'q)ᵀ - (W'p) q_rᵀ + c p_r q_rᵀ.
    Every term is O(c), so nothing cancels at low temperature; p, q are centred first
    so the remaining cancellation is bounded by the shape's proportions.
    """
    m = len(x)
    wc = np.array(w, dtype=np.float64)
    if not wc.min() >= 0:
        raise ValueError("weights must be >= 0 with a positive total at every point")
    dominant = np.argmax(wc, axis=1)
    rows = np.arange(m)
    w_dom = wc[rows, dominant]
    wc[rows, dominant] = 0.0
    r = _RestBlock()
    r.weights_t = np.ascontiguousarray(wc.T)  # (k, m) the non-dominant weights
    mom = _rest_table(p, mode) @ r.weights_t  # raw moments of the sources; last row: Σ W'
    total = mom[-1] + w_dom
    if not np.all(total > 0):
        raise ValueError("weights must be >= 0 with a positive total at every point")
    r.inv_total = 1.0 / total
    mom *= r.inv_total
    r.dominant, r.c = dominant, mom[-1]
    r.pr = np.take(p.T, dominant, axis=1)  # (3, m)
    r.wp = mom[0:3]
    dp = r.wp - r.c * r.pr  # p* - p_r
    r.e = 1.0 - r.c
    r.epr = r.e * r.pr
    r.a = r.spread = None
    if mode == "affine":
        r.a = mom[3:12] - _outer_soa(r.wp, r.wp + r.epr) - _outer_soa(r.epr, dp)
    elif mode == "similarity":
        r.spread = (mom[3] - 2.0 * np.einsum("in,in->n", r.pr, r.wp)
                    + r.c * np.einsum("in,in->n", r.pr, r.pr) - np.einsum("in,in->n", dp, dp))
    r.rel = x.T - r.pr - dp  # x - p*
    return r


def _pose_block(r, pose_table, q, mode, rotation, extent2):
    """MLS of one prepared block for centred targets q (k, 3) -> moved (m, 3), maps (9, m).

    pose_table : _pose_table(p, q)
    """
    mom = pose_table @ r.weights_t
    mom *= r.inv_total
    qr = np.take(q.T, r.dominant, axis=1)  # (3, m)
    wq = mom[0:3]
    dq = wq - r.c * qr  # q* - q_r
    # Σ ŵ (p - p_r)(q - q_r)ᵀ - dp dqᵀ, expanded and regrouped (e = ŵ_r = 1 - c):
    # = W'·vec(pqᵀ) - (W'p)(W'q + e q_r)ᵀ - (e p_r) dqᵀ
    s = mom[3:12] - _outer_soa(r.wp, wq + r.e * qr) - _outer_soa(r.epr, dq)
    # Round-off in these moments is ~1e-16 of c·extent² (every term is O(c)); anything
    # below 1e-12 of it is treated as zero rather than as geometry.
    tiny = 1e-12 * r.c * extent2
    lin = _linear_part_soa(s, r.a, r.spread, mode, rotation, tiny)
    rel = r.rel
    moved = np.stack([lin[3 * i] * rel[0] + lin[3 * i + 1] * rel[1] + lin[3 * i + 2] * rel[2]
                      for i in range(3)]) + qr + dq
    return moved.T, lin


def _solve_block(x, w, p, q, mode, rotation, extent2):
    """MLS for one block: x (m, 3), w (m, k) -> moved (m, 3), linear maps (9, m)."""
    return _pose_block(_rest_block(x, w, p, mode), _pose_table(p, q), q, mode, rotation, extent2)


def _extent2(p, q):
    """Squared radius of the centred control points at rest and posed (the round-off scale)."""
    return max(float(np.einsum("ij,ij->i", p, p).max()), float(np.einsum("ij,ij->i", q, q).max()),
               1e-300)


def _solve(points, weights, sources, targets, mode, return_transforms, chunk_size, rotation,
           threads=None, solver=None):
    x, w, p, q = _check(points, weights, sources, targets)
    # Centre both point sets (the solution is translation invariant): keeps the moment
    # arithmetic well conditioned for assets far from the origin.
    cp, cq = p.mean(axis=0), q.mean(axis=0)
    p, q = p - cp, q - cq
    extent2 = _extent2(p, q)
    out = np.empty((len(x), 3))
    maps = np.empty((len(x), 3, 3)) if return_transforms else None
    starts = range(0, len(x), chunk_size)

    compiled = (mode in ("rigid", "similarity") and rotation is best_rotation
                and _kernel_for(len(x), solver))

    def run(lo):
        hi = min(lo + chunk_size, len(x))
        if compiled:
            lin9 = None if maps is None else maps[lo:hi].reshape(-1, 9)
            flagged = mls_kernel.solve_block(x[lo:hi], cp, cq, w[lo:hi], p, q,
                                             mode == "similarity", extent2, out[lo:hi], lin9)
            if len(flagged):  # ill-conditioned or degenerate points: the general numpy path
                m2, l2 = _solve_block(x[lo:hi][flagged] - cp, w[lo:hi][flagged], p, q,
                                      mode, rotation, extent2)
                out[lo + flagged] = m2 + cq
                if maps is not None:
                    maps[lo + flagged] = _soa_to_matrices(l2)
            return
        moved, lin = _solve_block(x[lo:hi] - cp, w[lo:hi], p, q, mode, rotation, extent2)
        out[lo:hi] = moved + cq
        if maps is not None:
            maps[lo:hi] = _soa_to_matrices(lin)

    threads = default_threads() if threads is None else max(1, int(threads))
    if threads > 1 and len(x) > 4096:
        # Equal blocks, their count a multiple of the threads, so every core stays busy.
        blocks = threads * -(-len(x) // (threads * chunk_size))
        chunk_size = max(4096, -(-len(x) // blocks))
        starts = range(0, len(x), chunk_size)
    # One block (a small input) runs on this thread: BLAS is held to one thread only to
    # keep parallel blocks from oversubscribing the cores, and finding BLAS (threadpoolctl
    # scans every loaded library: ~0.2-0.7 s with pxr loaded) is not worth it for one.
    run_blocks(run, starts, threads, limit_blas=not compiled and len(starts) > 1)
    return (out, maps) if return_transforms else out


def rigid(points, weights, sources, targets, return_transforms=False, chunk_size=CHUNK,
          rotation=best_rotation, threads=None, solver=None):
    """Rigid MLS.

    points : (n, 3) float, positions to deform
    weights : (n, k) float >= 0, any positive row scale (softmax output as is)
    sources : (k, 3) float, control points at rest
    targets : (k, 3) float, where the control points go
    return_transforms : also return the per-point rotation (n, 3, 3)
    chunk_size : points per block (bounded memory); threads : blocks solved in parallel
        (default: one per core; results do not depend on it)
    solver : "auto" (the compiled kernel on large inputs when numba is there), "numpy",
        "compiled" (where numba is there), or None: the process default ``use_kernel``
    returns : (n, 3) float64 deformed points [, (n, 3, 3) rotations]
    """
    return _solve(points, weights, sources, targets, "rigid", return_transforms, chunk_size,
                  rotation, threads, solver)


def similarity(points, weights, sources, targets, return_transforms=False, chunk_size=CHUNK,
               rotation=best_rotation, threads=None, solver=None):
    """Similarity MLS (rotation + uniform scale); same arguments as :func:`rigid`.

    The optional second result is the per-point linear map s·R (n, 3, 3).
    """
    return _solve(points, weights, sources, targets, "similarity", return_transforms,
                  chunk_size, rotation, threads, solver)


def affine(points, weights, sources, targets, return_transforms=False, chunk_size=CHUNK,
           threads=None):
    """Affine MLS; same arguments as :func:`rigid`.

    Needs the weighted control points to span 3-D at each point; where they do not
    (k < 4, coplanar control points) the map is the identity in the missing directions
    (a tiny ridge keeps it finite). The optional second result is the linear map (n, 3, 3).
    """
    return _solve(points, weights, sources, targets, "affine", return_transforms, chunk_size,
                  None, threads)


def deform(points, weights, sources, targets, mode="rigid", return_transforms=False,
           chunk_size=CHUNK, threads=None, solver=None):
    """Dispatch to :func:`rigid`, :func:`similarity` or :func:`affine` by ``mode``."""
    if mode not in MODES:
        raise ValueError(f"unknown MLS mode {mode!r} (one of {', '.join(MODES)})")
    if mode == "affine":  # no compiled kernel: numpy always
        return affine(points, weights, sources, targets, return_transforms=return_transforms,
                      chunk_size=chunk_size, threads=threads)
    fn = rigid if mode == "rigid" else similarity
    return fn(points, weights, sources, targets, return_transforms=return_transforms,
              chunk_size=chunk_size, threads=threads, solver=solver)


class PointMaps:
    """The per-point linear maps of one MLS solve, solved only for the points asked for.

    ``maps(index)`` -> (m, 3, 3): for each point ``index`` names, the map that
    :func:`deform` with ``return_transforms`` gives it (the solver is fixed to the one such
    a call uses for all n points; each point's solve depends on that point alone). A mesh
    whose normals are refitted from its faces needs the maps only where the refit is
    undefined (a few points, often none), so its solve skips them: 72 bytes a point.

    points : (n, 3); weights : (n, k) (kept, not copied); sources, targets : (k, 3)
    mode, threads, solver : as for :func:`deform`
    """

    def __init__(self, points, weights, sources, targets, mode="rigid", threads=None,
                 solver=None):
        if mode not in MODES:
            raise ValueError(f"unknown MLS mode {mode!r} (one of {', '.join(MODES)})")
        self.points, self.weights, _, _ = _check(points, weights, sources, targets)
        self.sources, self.targets = sources, targets
        self.mode, self.threads = mode, threads
        compiled = mode != "affine" and _kernel_for(len(self.points), solver)
        self.solver = "compiled" if compiled else "numpy"

    def __len__(self):
        return len(self.points)

    def __call__(self, index):
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        if not len(index):
            return np.zeros((0, 3, 3))
        _, maps = deform(self.points[index], self.weights[index], self.sources, self.targets,
                         mode=self.mode, return_transforms=True, threads=self.threads,
                         solver=self.solver)
        return maps


class PreparedMLS:
    """MLS of fixed points and weights, posed many times: the work that depends on the
    points, weights and sources alone (each point's dominant control point, the source
    moments, x - p*) is done once here; ``deform(targets)`` solves only what the targets
    change (the target moments and the per-point 3×3 algebra). Same results as
    :func:`deform` up to float rounding: both run the same block code.

    points : (n, 3); weights : (n, k) >= 0; sources : (k, 3); mode : see :func:`deform`
    With the compiled kernel in use for n points, ``deform`` calls :func:`deform` instead
    (the kernel does the whole solve in one pass). Memory: ~(k + 25)·n float64.
    """

    def __init__(self, points, weights, sources, mode="rigid", chunk_size=CHUNK, threads=None):
        if mode not in MODES:
            raise ValueError(f"unknown MLS mode {mode!r} (one of {', '.join(MODES)})")
        x, w, p, _ = _check(points, weights, sources, sources)
        self.mode, self.n = mode, len(x)
        self.threads = default_threads() if threads is None else max(1, int(threads))
        self._args = (x, w, p, chunk_size)
        self._compiled = mode != "affine" and _kernel_for(len(x))
        self.cp = p.mean(axis=0)
        self.p = p - self.cp
        if self.threads > 1 and len(x) > 4096:  # equal blocks, a multiple of the threads
            blocks = self.threads * -(-len(x) // (self.threads * chunk_size))
            chunk_size = max(4096, -(-len(x) // blocks))
        self.starts = list(range(0, len(x), chunk_size))
        self.chunk = chunk_size
        self.blocks = [] if self._compiled else run_blocks(
            lambda lo: _rest_block(x[lo:lo + chunk_size] - self.cp, w[lo:lo + chunk_size],
                                   self.p, mode),
            self.starts, self.threads)

    def deform(self, targets, out=None):
        """Deformed points (n, 3) float64 for targets (k, 3); written into ``out`` if given."""
        x, w, p0, _ = self._args
        q = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
        if q.shape != p0.shape:
            raise ValueError(f"targets {q.shape} must match sources {p0.shape}")
        out = np.empty((self.n, 3)) if out is None else out
        if self._compiled:
            out[:] = deform(x, w, p0, q, mode=self.mode, threads=self.threads)
            return out
        cq = q.mean(axis=0)
        q = q - cq
        table = _pose_table(self.p, q)
        extent2 = _extent2(self.p, q)
        rotation = None if self.mode == "affine" else best_rotation

        def run(i):
            lo = self.starts[i]
            moved, _ = _pose_block(self.blocks[i], table, q, self.mode, rotation, extent2)
            np.add(moved, cq, out=out[lo:lo + len(moved)])

        run_blocks(run, range(len(self.starts)), self.threads)
        return out


def transform_normals(normals, linear_maps):
    """Normals (n, 3) under per-point linear maps (n, 3, 3): normalise(L⁻ᵀ n).

    For rotations this is R n. Zero normals stay zero.
    """
    n = np.asarray(normals, dtype=np.float64)
    lin = np.asarray(linear_maps, dtype=np.float64)
    cof = np.empty_like(lin)  # cofactor matrix = det(L) L⁻ᵀ
    cof[:, 0] = np.cross(lin[:, 1], lin[:, 2])
    cof[:, 1] = np.cross(lin[:, 2], lin[:, 0])
    cof[:, 2] = np.cross(lin[:, 0], lin[:, 1])
    det = np.einsum("ni,ni->n", lin[:, 0], cof[:, 0])
    out = np.einsum("nij,nj->ni", cof, n) * np.sign(det)[:, None]
    length = np.linalg.norm(out, axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(length > 0, out / length, 0.0)
