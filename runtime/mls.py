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

Everything is a few GEMMs over all points plus a vectorised 3×3 solve: there is no
Python loop over points and no (N, k, 3, 3) temporary. The moments are taken relative
to each point's dominant control point r (points are grouped by r, one GEMM per
group): Σ ŵ (p - p_r)(q - q_r)ᵀ - (p* - p_r)(q* - q_r)ᵀ equals S exactly but has no
cancellation, which matters at low temperature where the weights are nearly one-hot
and S is tiny. The best rotation uses Horn's
quaternion form: the rotation is the unit eigenvector of the largest eigenvalue of a
4×4 symmetric matrix built from S. The eigenvalue comes from Newton's method on the
characteristic quartic (the QCP method), the eigenvector from the adjugate of
(K - λI); the rare points where the top eigenvalue is (nearly) repeated - e.g. a single
dominant control point, collinear control points - go to ``numpy.linalg.eigh`` and
take the optimal rotation closest to the identity. A unit quaternion is always a
proper rotation, so no reflection can come out.
"""

import numpy as np

CHUNK = 65536
MODES = ("rigid", "similarity", "affine")


def quaternion_to_matrix(q):
    """Unit quaternions (n, 4) as (w, x, y, z) -> rotation matrices (n, 3, 3)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((len(q), 3, 3), dtype=q.dtype)
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def _horn_matrix(s):
    """S (n, 3, 3) -> Horn's symmetric traceless 4×4 key matrix K (n, 4, 4)."""
    sxx, sxy, sxz = s[:, 0, 0], s[:, 0, 1], s[:, 0, 2]
    syx, syy, syz = s[:, 1, 0], s[:, 1, 1], s[:, 1, 2]
    szx, szy, szz = s[:, 2, 0], s[:, 2, 1], s[:, 2, 2]
    k = np.empty((len(s), 4, 4), dtype=s.dtype)
    k[:, 0, 0] = sxx + syy + szz
    k[:, 1, 1] = sxx - syy - szz
    k[:, 2, 2] = -sxx + syy - szz
    k[:, 3, 3] = -sxx - syy + szz
    k[:, 0, 1] = k[:, 1, 0] = syz - szy
    k[:, 0, 2] = k[:, 2, 0] = szx - sxz
    k[:, 0, 3] = k[:, 3, 0] = sxy - syx
    k[:, 1, 2] = k[:, 2, 1] = sxy + syx
    k[:, 1, 3] = k[:, 3, 1] = szx + sxz
    k[:, 2, 3] = k[:, 3, 2] = syz + szy
    return k


def _adjugate_diag_and_det(a):
    """For (n, 4, 4) matrices: the adjugate (n, 4, 4) and the determinant (n,)."""
    a00, a01, a02, a03 = a[:, 0, 0], a[:, 0, 1], a[:, 0, 2], a[:, 0, 3]
    a10, a11, a12, a13 = a[:, 1, 0], a[:, 1, 1], a[:, 1, 2], a[:, 1, 3]
    a20, a21, a22, a23 = a[:, 2, 0], a[:, 2, 1], a[:, 2, 2], a[:, 2, 3]
    a30, a31, a32, a33 = a[:, 3, 0], a[:, 3, 1], a[:, 3, 2], a[:, 3, 3]
    s0 = a00 * a11 - a10 * a01
    s1 = a00 * a12 - a10 * a02
    s2 = a00 * a13 - a10 * a03
    s3 = a01 * a12 - a11 * a02
    s4 = a01 * a13 - a11 * a03
    s5 = a02 * a13 - a12 * a03
    c5 = a22 * a33 - a32 * a23
    c4 = a21 * a33 - a31 * a23
    c3 = a21 * a32 - a31 * a22
    c2 = a20 * a33 - a30 * a23
    c1 = a20 * a32 - a30 * a22
    c0 = a20 * a31 - a30 * a21
    det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    b = np.empty_like(a)
    b[:, 0, 0] = a11 * c5 - a12 * c4 + a13 * c3
    b[:, 0, 1] = -a01 * c5 + a02 * c4 - a03 * c3
    b[:, 0, 2] = a31 * s5 - a32 * s4 + a33 * s3
    b[:, 0, 3] = -a21 * s5 + a22 * s4 - a23 * s3
    b[:, 1, 0] = -a10 * c5 + a12 * c2 - a13 * c1
    b[:, 1, 1] = a00 * c5 - a02 * c2 + a03 * c1
    b[:, 1, 2] = -a30 * s5 + a32 * s2 - a33 * s1
    b[:, 1, 3] = a20 * s5 - a22 * s2 + a23 * s1
    b[:, 2, 0] = a10 * c4 - a11 * c2 + a13 * c0
    b[:, 2, 1] = -a00 * c4 + a01 * c2 - a03 * c0
    b[:, 2, 2] = a30 * s4 - a31 * s2 + a33 * s0
    b[:, 2, 3] = -a20 * s4 + a21 * s2 - a23 * s0
    b[:, 3, 0] = -a10 * c3 + a11 * c1 - a12 * c0
    b[:, 3, 1] = a00 * c3 - a01 * c1 + a02 * c0
    b[:, 3, 2] = -a30 * s3 + a31 * s1 - a32 * s0
    b[:, 3, 3] = a20 * s3 - a21 * s1 + a22 * s0
    return b, det


def _det3(s):
    return (s[:, 0, 0] * (s[:, 1, 1] * s[:, 2, 2] - s[:, 1, 2] * s[:, 2, 1])
            - s[:, 0, 1] * (s[:, 1, 0] * s[:, 2, 2] - s[:, 1, 2] * s[:, 2, 0])
            + s[:, 0, 2] * (s[:, 1, 0] * s[:, 2, 1] - s[:, 1, 1] * s[:, 2, 0]))


def _quaternion_eigh(k):
    """Fallback: top eigenvector of K (m, 4, 4) by eigh; on a (near) repeated top
    eigenvalue, the unit quaternion of the top eigenspace closest to the identity."""
    vals, vecs = np.linalg.eigh(k)
    scale = np.maximum(np.abs(vals).max(axis=1), 1e-300)
    top = vals >= (vals[:, -1] - 1e-9 * scale)[:, None]  # (m, 4) members of the top space
    # Project the identity quaternion e0 onto the top eigenspace.
    coeff = vecs[:, 0, :] * top  # (m, 4): <e0, v_j> for top j
    q = np.einsum("mij,mj->mi", vecs, coeff)
    norm = np.linalg.norm(q, axis=1)
    weak = norm < 1e-6  # e0 orthogonal to the top space: any member is optimal
    q[weak] = vecs[weak, :, -1]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


def best_rotation(s, newton_iterations=50):
    """Rotation R (n, 3, 3), det +1, maximising tr(R S) for each S (n, 3, 3).

    Equivalently R minimises Σ ŵ |R p̂ - q̂|² for S = Σ ŵ p̂ q̂ᵀ. Vectorised QCP:
    Newton on the characteristic quartic of Horn's matrix for the top eigenvalue,
    adjugate for the eigenvector, eigh fallback for (near-)degenerate points.
    """
    s = np.asarray(s, dtype=np.float64)
    n = len(s)
    # The rotation does not depend on the scale of S: normalise it (S can be ~1e-30 at
    # low temperatures, where the dominant control point's own term drops out).
    norm = np.sqrt(np.einsum("nij,nij->n", s, s))
    s = s / np.where(norm > 0, norm, 1.0)[:, None, None]
    k = _horn_matrix(s)
    fro2 = np.einsum("nij,nij->n", s, s)
    c2 = -2.0 * fro2
    c1 = -8.0 * _det3(s)
    _, c0 = _adjugate_diag_and_det(k)
    # Upper bound for the top eigenvalue: σ1 + σ2 + σ3 <= sqrt(3) ||S||_F; Newton from
    # above converges monotonically to the largest root of the quartic.
    lam = np.sqrt(3.0 * fro2)
    tol = 1e-14 * np.maximum(lam, 1e-300)
    active = np.arange(n)
    for _ in range(newton_iterations):
        if not len(active):
            break
        x = lam[active]
        x2 = x * x
        p = (x2 + c2[active]) * x2 + c1[active] * x + c0[active]
        dp = 4.0 * x2 * x + 2.0 * c2[active] * x + c1[active]
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(dp > 0, p / dp, 0.0)
        lam[active] = x - step
        active = active[np.abs(step) > tol[active]]
    m = k - lam[:, None, None] * np.eye(4)
    adj, _ = _adjugate_diag_and_det(m)
    diag = np.abs(np.einsum("nii->ni", adj))
    j = np.argmax(diag, axis=1)
    q = np.take_along_axis(adj, j[:, None, None], axis=2)[:, :, 0]
    qn = np.linalg.norm(q, axis=1)
    scale3 = np.maximum(fro2, 1e-300) ** 1.5
    bad = ~(diag[np.arange(n), j] > 1e-6 * scale3) | ~np.isfinite(qn)
    bad[active] = True  # Newton did not converge there (never seen, but be safe)
    good = ~bad
    q[good] /= qn[good, None]
    if bad.any():
        q[bad] = _quaternion_eigh(k[bad])
    # Sign: both q and -q are the same rotation; nothing to fix.
    return quaternion_to_matrix(q)


def best_rotation_svd(s):
    """Reference: R = V diag(1, 1, det(V Uᵀ)) Uᵀ from the SVD S = U Σ Vᵀ, (n, 3, 3)."""
    u, _, vt = np.linalg.svd(np.asarray(s, dtype=np.float64))
    v = np.swapaxes(vt, 1, 2)
    ut = np.swapaxes(u, 1, 2)
    d = np.sign(np.linalg.det(v @ ut))
    d[d == 0] = 1.0
    v = v.copy()
    v[:, :, 2] *= d[:, None]
    return v @ ut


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


def _moments(wg, p, q, r, mode):
    """Weighted moments of a group of points sharing the dominant control point r.

    Everything is taken relative to (p_r, q_r): the dominant term then vanishes, so
    nothing cancels even when one weight is 1 - 1e-30 (low temperatures).
    Returns (dp, dq, S, A or None, spread or None) with p* = p_r + dp, q* = q_r + dq.
    """
    k = len(p)
    pr, qr = p - p[r], q - q[r]
    dp, dq = wg @ pr, wg @ qr
    s = (wg @ (pr[:, :, None] * qr[:, None, :]).reshape(k, 9)).reshape(-1, 3, 3)
    s -= dp[:, :, None] * dq[:, None, :]
    a = spread = None
    if mode == "affine":
        a = (wg @ (pr[:, :, None] * pr[:, None, :]).reshape(k, 9)).reshape(-1, 3, 3)
        a -= dp[:, :, None] * dp[:, None, :]
    elif mode == "similarity":
        spread = wg @ np.einsum("ij,ij->i", pr, pr) - np.einsum("ij,ij->i", dp, dp)
    return dp, dq, s, a, spread


def _linear_part(s, a, spread, mode, rotation):
    """Per-point linear map (m, 3, 3) from the moments."""
    if mode == "affine":
        ridge = 1e-12 * np.maximum(np.einsum("nii->n", a), 1e-300)
        a = a + ridge[:, None, None] * np.eye(3)
        return np.swapaxes(np.linalg.solve(a, s), 1, 2)  # Aᵀ, maps p̂ -> q̂
    lin = rotation(s)
    if mode == "similarity":
        tr = np.einsum("nij,nji->n", lin, s)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(spread > 1e-300, tr / spread, 1.0)
        lin = lin * scale[:, None, None]
    return lin


def _solve(points, weights, sources, targets, mode, return_transforms, chunk_size, rotation):
    x, w, p, q = _check(points, weights, sources, targets)
    out = np.empty_like(x)
    maps = np.empty((len(x), 3, 3)) if return_transforms else None
    for lo in range(0, len(x), chunk_size):
        hi = min(lo + chunk_size, len(x))
        wc = np.asarray(w[lo:hi], dtype=np.float64)
        total = wc.sum(axis=1, keepdims=True)
        if not np.all(total > 0) or not np.all(wc >= 0):
            raise ValueError("weights must be >= 0 with a positive total at every point")
        wc = wc / total
        dominant = np.argmax(wc, axis=1)
        order = np.argsort(dominant, kind="stable")
        bounds = np.searchsorted(dominant[order], np.arange(len(p) + 1))
        for r in range(len(p)):
            idx = order[bounds[r]:bounds[r + 1]]
            if not len(idx):
                continue
            dp, dq, s, a, spread = _moments(wc[idx], p, q, r, mode)
            lin = _linear_part(s, a, spread, mode, rotation)
            xc = x[lo + idx] - p[r] - dp
            out[lo + idx] = np.einsum("nij,nj->ni", lin, xc) + q[r] + dq
            if maps is not None:
                maps[lo + idx] = lin
    return (out, maps) if return_transforms else out


def rigid(points, weights, sources, targets, return_transforms=False, chunk_size=CHUNK,
          rotation=best_rotation):
    """Rigid MLS.

    points : (n, 3) float, positions to deform
    weights : (n, k) float >= 0, any positive row scale (softmax output as is)
    sources : (k, 3) float, control points at rest
    targets : (k, 3) float, where the control points go
    return_transforms : also return the per-point rotation (n, 3, 3)
    returns : (n, 3) float64 deformed points [, (n, 3, 3) rotations]
    """
    return _solve(points, weights, sources, targets, "rigid", return_transforms, chunk_size,
                  rotation)


def similarity(points, weights, sources, targets, return_transforms=False, chunk_size=CHUNK,
               rotation=best_rotation):
    """Similarity MLS (rotation + uniform scale); same arguments as :func:`rigid`.

    The optional second result is the per-point linear map s·R (n, 3, 3).
    """
    return _solve(points, weights, sources, targets, "similarity", return_transforms,
                  chunk_size, rotation)


def affine(points, weights, sources, targets, return_transforms=False, chunk_size=CHUNK):
    """Affine MLS; same arguments as :func:`rigid`.

    Needs the weighted control points to span 3-D at each point; where they do not
    (k < 4, coplanar control points) a tiny ridge term gives the least-change map in
    the missing directions. The optional second result is the linear map Aᵀ (n, 3, 3).
    """
    return _solve(points, weights, sources, targets, "affine", return_transforms, chunk_size,
                  None)


def deform(points, weights, sources, targets, mode="rigid", return_transforms=False,
           chunk_size=CHUNK):
    """Dispatch to :func:`rigid`, :func:`similarity` or :func:`affine` by ``mode``."""
    if mode not in MODES:
        raise ValueError(f"unknown MLS mode {mode!r} (one of {', '.join(MODES)})")
    fn = {"rigid": rigid, "similarity": similarity, "affine": affine}[mode]
    return fn(points, weights, sources, targets, return_transforms=return_transforms,
              chunk_size=chunk_size)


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
