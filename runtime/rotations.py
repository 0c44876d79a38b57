"""The best rotation of rigid MLS, per point, in closed form (Horn's quaternion form).

The rotation maximising tr(R S) for a 3×3 moment matrix S is the unit eigenvector of the
largest eigenvalue of a 4×4 symmetric matrix K built from S. That eigenvalue is
σ1 + σ2 + sign(det S)·σ3, computed in closed form from the invariants of SᵀS (accurate
even when S is nearly rank 1); the eigenvector is a column of the adjugate of (K - λI).
The rare points where the top eigenvalue is (nearly) repeated - a single dominant control
point, collinear control points - go to ``numpy.linalg.eigh`` and take the optimal
rotation closest to the identity. A unit quaternion is always a proper rotation, so no
reflection can come out. Everything works on per-component ("SoA") arrays; the solvers
are :mod:`.mls` (numpy) and :mod:`.mls_kernel` (compiled).
"""

import numpy as np


def quaternion_to_matrix(q):
    """Unit quaternions (n, 4) as (w, x, y, z) -> rotation matrices (n, 3, 3)."""
    return _soa_to_matrices(_quaternion_to_soa(*np.asarray(q, dtype=np.float64).T))


def _quaternion_to_soa(w, x, y, z):
    """Unit quaternion components (n,) each -> rotation entries (9, n), row-major."""
    return np.stack(_quaternion_entries(w, x, y, z))


# The arithmetic both solvers share, written once: the numpy path calls these on arrays
# (n,), the compiled kernel (:mod:`.mls_kernel`) on floats, inlined by numba. They use only
# + - * /, so each result is the same float either way. numba's disk cache is keyed on the
# kernel's file: after changing one of these, touch mls_kernel.py to recompile it.
def _quaternion_entries(w, x, y, z):
    """The rotation of the unit quaternion (w, x, y, z): its nine entries, row-major."""
    x2, y2, z2 = 2.0 * x, 2.0 * y, 2.0 * z  # products of these carry the factor 2
    xx, yy, zz = x * x2, y * y2, z * z2
    xy, xz, yz = x * y2, x * z2, y * z2
    wx, wy, wz = w * x2, w * y2, w * z2
    return (1.0 - (yy + zz), xy - wz, xz + wy,
            xy + wz, 1.0 - (xx + zz), yz - wx,
            xz - wy, yz + wx, 1.0 - (xx + yy))


def _gram_invariants(sxx, sxy, sxz, syx, syy, syz, szx, szy, szz):
    """For B = SᵀS: (mean, dev2, det_dev): its mean eigenvalue tr(B)/3, and the squared
    Frobenius norm and the determinant of its deviator B - mean·I (the terms of the
    trigonometric solution of B's characteristic cubic)."""
    b00 = sxx * sxx + syx * syx + szx * szx
    b11 = sxy * sxy + syy * syy + szy * szy
    b22 = sxz * sxz + syz * syz + szz * szz
    b01 = sxx * sxy + syx * syy + szx * szy
    b02 = sxx * sxz + syx * syz + szx * szz
    b12 = sxy * sxz + syy * syz + szy * szz
    mean = (b00 + b11 + b22) / 3.0
    d00, d11, d22 = b00 - mean, b11 - mean, b22 - mean
    dev2 = d00 * d00 + d11 * d11 + d22 * d22 + 2.0 * (b01 * b01 + b02 * b02 + b12 * b12)
    det_dev = (d00 * (d11 * d22 - b12 * b12) - b01 * (b01 * d22 - b12 * b02)
               + b02 * (b01 * b12 - d11 * b02))
    return mean, dev2, det_dev


def _cofactors(m00, m01, m02, m10, m11, m12, m20, m21, m22):
    """The cofactors (c00, c01, c02, c10, ..., c22) of the 3×3 matrix with rows (m00, m01,
    m02), (m10, ...), (m20, ...): c_ij is (-1)^(i+j) times the minor without row i and
    column j. The adjugate is their transpose, and det = m00·c00 + m01·c01 + m02·c02."""
    return (m11 * m22 - m12 * m21, m12 * m20 - m10 * m22, m10 * m21 - m11 * m20,
            m02 * m21 - m01 * m22, m00 * m22 - m02 * m20, m01 * m20 - m00 * m21,
            m01 * m12 - m02 * m11, m02 * m10 - m00 * m12, m00 * m11 - m01 * m10)


def _minor_invariants(sxx, sxy, sxz, cofactors):
    """(e2, det S) from the first row of S and its :func:`_cofactors`: e2 is the sum of the
    squared 2×2 minors of S (= σ1²σ2² + σ1²σ3² + σ2²σ3², by Cauchy-Binet, with no
    cancellation)."""
    c00, c01, c02, c10, c11, c12, c20, c21, c22 = cofactors
    e2 = (c22 * c22 + c21 * c21 + c20 * c20 + c12 * c12 + c11 * c11 + c10 * c10
          + c02 * c02 + c01 * c01 + c00 * c00)
    return e2, sxx * c00 + sxy * c01 + sxz * c02


def _horn_entries(sxx, sxy, sxz, syx, syy, syz, szx, szy, szz):
    """The upper triangle of Horn's matrix K for S: (k00, k01, k02, k03, k11, k12, k13,
    k22, k23, k33)."""
    k01, k02, k03 = syz - szy, szx - sxz, sxy - syx
    k12, k13, k23 = sxy + syx, szx + sxz, syz + szy
    return (sxx + syy + szz, k01, k02, k03, sxx - syy - szz, k12, k13, syy - sxx - szz, k23,
            szz - sxx - syy)


def _two_row_minors(x0, x1, x2, x3, y0, y1, y2, y3):
    """The 2×2 minors of the 2×4 matrix with rows x and y, for the column pairs (0, 1),
    (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)."""
    return (x0 * y1 - x1 * y0, x0 * y2 - x2 * y0, x0 * y3 - x3 * y0,
            x1 * y2 - x2 * y1, x1 * y3 - x3 * y1, x2 * y3 - x3 * y2)


def _adjugate_column0(a01, a11, a12, a13, lower):
    """Column 0 of the adjugate of a symmetric 4×4 matrix A, from its row 1 and the minors
    of its rows 2 and 3 (``lower``, see :func:`_two_row_minors`); for A = K - λI with λ an
    eigenvalue of K, a multiple of its eigenvector."""
    c0, c1, c2, c3, c4, c5 = lower
    return (a11 * c5 - a12 * c4 + a13 * c3, -a01 * c5 + a12 * c2 - a13 * c1,
            a01 * c4 - a11 * c2 + a13 * c0, -a01 * c3 + a11 * c1 - a12 * c0)


def _soa_to_matrices(f):
    """(9, n) row-major entries -> (n, 3, 3)."""
    return np.ascontiguousarray(f.T).reshape(-1, 3, 3)


def _matrices_to_soa(m):
    """(n, 3, 3) -> (9, n) contiguous copy (never a view of the input)."""
    return np.asarray(m, dtype=np.float64).reshape(-1, 9).T.copy()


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


def _quaternion_eigh(k):
    """Fallback: top eigenvector of K (m, 4, 4) by eigh; on a (near) repeated top
    eigenvalue, the unit quaternion of the top eigenspace closest to the identity."""
    vals, vecs = np.linalg.eigh(k)
    scale = np.maximum(np.abs(vals).max(axis=1), 1e-300)
    top = vals >= (vals[:, -1] - 1e-9 * scale)[:, None]  # (m, 4) members of the top space
    # Project the identity quaternion e0 onto the top eigenspace. Where e0 is orthogonal
    # to it (every optimum is a half turn, e.g. a rank-1 S with a negative entry) all
    # members are equally far from the identity: take the projection of the first of
    # e1, e2, e3 (half turns about x, y, z) that is not orthogonal to it, so the choice
    # depends on the space, not on round-off in eigh's basis of it (control-point order).
    q = np.zeros((len(k), 4))
    todo = np.ones(len(k), dtype=bool)
    for axis, threshold in ((0, 1e-6), (1, 1e-3), (2, 1e-3), (3, 1e-3)):
        coeff = vecs[:, axis, :] * top  # (m, 4): <e_axis, v_j> for top j
        proj = np.einsum("mij,mj->mi", vecs, coeff)
        take = todo & (np.linalg.norm(proj, axis=1) >= threshold)
        q[take] = proj[take]
        todo &= ~take
    q[todo] = vecs[todo, :, -1]  # unreachable for a non-empty top space; kept for safety
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q


def _sym4_minors(a00, a01, a02, a03, a11, a12, a13, a22, a23, a33):
    """2×2 minors of a symmetric 4×4 matrix given by its upper triangle (arrays (n,)): of
    its rows 0 and 1 (s0, ..., s5), then of its rows 2 and 3 (c0, ..., c5)."""
    return (_two_row_minors(a00, a01, a02, a03, a01, a11, a12, a13)
            + _two_row_minors(a02, a12, a22, a23, a03, a13, a23, a33))


def _adjugate_columns(upper, minors, cols):
    """Columns ``cols`` (n,) of the adjugate of a symmetric 4×4 (upper triangle + minors)."""
    a00, a01, a02, a03, a11, a12, a13, a22, a23, a33 = upper
    s0, s1, s2, s3, s4, s5, c0, c1, c2, c3, c4, c5 = minors
    adj = np.stack([
        np.stack([a11 * c5 - a12 * c4 + a13 * c3, -a01 * c5 + a02 * c4 - a03 * c3,
                  a13 * s5 - a23 * s4 + a33 * s3, -a12 * s5 + a22 * s4 - a23 * s3]),
        np.stack([-a01 * c5 + a12 * c2 - a13 * c1, a00 * c5 - a02 * c2 + a03 * c1,
                  -a03 * s5 + a23 * s2 - a33 * s1, a02 * s5 - a22 * s2 + a23 * s1]),
        np.stack([a01 * c4 - a11 * c2 + a13 * c0, -a00 * c4 + a01 * c2 - a03 * c0,
                  a03 * s4 - a13 * s2 + a33 * s0, -a02 * s4 + a12 * s2 - a23 * s0]),
        np.stack([-a01 * c3 + a11 * c1 - a12 * c0, a00 * c3 - a01 * c1 + a02 * c0,
                  -a03 * s3 + a13 * s1 - a23 * s0, a02 * s3 - a12 * s1 + a22 * s0]),
    ])  # adj[i, j] = entry (i, j)
    return adj[:, cols, np.arange(len(cols))]


def _top_eigenvalue(f, e2, det_s, nonzero):
    """Largest eigenvalue of Horn's matrix for normalised S (rows of ``f``, ||S||_F = 1).

    It is σ1 + σ2 + sign(det S)·σ3. σ1² is the largest eigenvalue of SᵀS (trigonometric
    solution of its cubic: well conditioned). σ2 ± σ3 would lose half their digits that
    way when S is nearly rank 1 (two dominant control points), exactly where the
    eigenvector needs the eigenvalue most precisely, so they come from the invariants
    instead: σ2²σ3² = det(S)²/σ1² and σ2² + σ3² = (e2 - σ2²σ3²)/σ1², where e2 and det S
    come from :func:`_minor_invariants`.
    """
    mean, dev2, det_dev = _gram_invariants(*f)
    spread = np.sqrt(dev2 / 6.0)
    safe = np.where(spread > 1e-300, spread, 1.0)
    det_b = det_dev / (safe * safe * safe)
    mu1 = mean + 2.0 * spread * np.cos(np.arccos(np.clip(det_b / 2.0, -1.0, 1.0)) / 3.0)
    mu1 = np.where(nonzero, np.maximum(mu1, 1e-300), 1.0)
    prod23 = det_s * det_s / mu1  # σ2² σ3²
    sum_sq23 = np.maximum((e2 - prod23) / mu1, 0.0)  # σ2² + σ3²
    cross = 2.0 * np.sqrt(prod23)
    tail = np.sqrt(np.maximum(np.where(det_s < 0, sum_sq23 - cross, sum_sq23 + cross), 0.0))
    return (np.sqrt(mu1) + tail) * nonzero


def _rotation_soa(f, tiny=0.0):
    """Best rotations for covariances given as (9, n) row-major entries -> (9, n).

    tiny : scalar or (n,); a covariance whose norm is at or below it counts as zero
    (round-off, not geometry) and gives the identity. The input is not modified.
    """
    n = f.shape[1]
    # The rotation does not depend on the scale of S: normalise it (S can be ~1e-30 at
    # low temperatures, where the dominant control point's own term drops out).
    norm = np.sqrt(np.einsum("in,in->n", f, f))
    nonzero = norm > tiny
    f = f * np.where(nonzero, 1.0 / np.where(nonzero, norm, 1.0), 0.0)
    k00, k01, k02, k03, k11, k12, k13, k22, k23, k33 = _horn_entries(*f)
    e2, det_s = _minor_invariants(f[0], f[1], f[2], _cofactors(*f))
    lam = _top_eigenvalue(f, e2, det_s, nonzero)
    # The adjugate of K - λI is c·v vᵀ: every column is parallel to the eigenvector v.
    # Column 0 (c·v0·v) needs only the minors of the lower two rows and is well
    # conditioned unless v0 = cos(θ/2) is small (turns near 180°) or the top eigenvalue
    # is (nearly) repeated; those few points take the general path below.
    a00, a11, a22, a33 = k00 - lam, k11 - lam, k22 - lam, k33 - lam
    lower = _two_row_minors(k02, k12, a22, k23, k03, k13, k23, a33)
    q = np.stack(_adjugate_column0(k01, a11, k12, k13, lower))
    d0 = q[0]
    qn2 = np.einsum("in,in->n", q, q)
    # d0² / |column|² = v0² / |v|²; |d0| = |c| v0² measures the eigenvalue gaps.
    other = np.flatnonzero(~((16.0 * d0 * d0 >= qn2) & (np.abs(d0) > 1e-6)))
    bad = np.zeros(n, dtype=bool)
    if len(other):
        upper = tuple(u[other] for u in (a00, k01, k02, k03, a11, k12, k13, a22, k23, a33))
        minors = _sym4_minors(*upper)
        s0, s1, s2, s3, s4, s5, o0, o1, o2, o3, o4, o5 = minors
        a00o, k01o, k02o, k03o, a11o, k12o, k13o, a22o, k23o, a33o = upper
        diag = np.abs(np.stack([a11o * o5 - k12o * o4 + k13o * o3,
                                a00o * o5 - k02o * o2 + k03o * o1,
                                k03o * s4 - k13o * s2 + a33o * s0,
                                k02o * s3 - k12o * s1 + a22o * s0]))
        q[:, other] = _adjugate_columns(upper, minors, np.argmax(diag, axis=0))
        bad[other] = ~(diag.max(axis=0) > 1e-6)  # ||S|| = 1: 1e-6 is relative
        qn2[other] = np.einsum("in,in->n", q[:, other], q[:, other])
    qn = np.sqrt(qn2)
    bad |= ~np.isfinite(qn)
    q /= np.where(bad, 1.0, qn)
    if bad.any():
        q[:, bad] = _quaternion_eigh(_horn_matrix(_soa_to_matrices(f[:, bad]))).T
    return _quaternion_to_soa(*q)


def best_rotation(s):
    """Rotation R (n, 3, 3), det +1, maximising tr(R S) for each S (n, 3, 3).

    Equivalently R minimises Σ ŵ |R p̂ - q̂|² for S = Σ ŵ p̂ q̂ᵀ. Closed form on
    contiguous per-component arrays: the top eigenvalue of Horn's matrix from the
    singular-value invariants, an adjugate column for the eigenvector, eigh fallback for
    (near-)degenerate points. The input is never modified.
    """
    return _soa_to_matrices(_rotation_soa(_matrices_to_soa(s)))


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
