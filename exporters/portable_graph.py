"""The nodes of the portable graphs: a rig's weights with its lock, and MLS without SVD.

Everything here mirrors the runtime's numpy, formula for formula, so that any ONNX host
computes what ``Rig.deform`` computes:

- weights (float32, like the runtime): softmax(logits / T), then the rig's lock
  (``runtime/lock.py``): the blend lock with the anchor logits L and the default
  temperature T_d as constants, or the singular lock of format-2 rigs;
- MLS (float64 inside, like ``runtime/mls.py``): moments taken relative to each point's
  dominant control point, the best rotation from Horn's 4×4 matrix K.

The rotation needs no SVD and no iteration over the points: with ||S||_F = 1, the
eigenvalues of K are a ± t1 and -a ± t2 with a = σ1 and t1, t2 = σ2 ± σ3 (signs by
det S), from the invariants of SᵀS as the runtime computes its top eigenvalue (σ1² by
the trigonometric cubic - acos in float32, then Newton steps in float64 - and σ2 ± σ3
from det S and the 2×2 minors; 2σ2σ3 is clamped to σ2² + σ3², which det S's round-off
would otherwise exceed for a rank-1 S). Then

    (K - λ3 I)(K - λ4 I) = g3 g4 · P12 (+ a v2 term that vanishes as λ2 -> λ1),

g_j = λ1 - λ_j, spans the top two eigenvectors; the top one is found exactly by
Rayleigh-Ritz in that plane (its column u1 of largest diagonal, u2 the largest of its
images of the quaternion units J_m u1, then the 2×2 problem), which stays accurate
where the top two eigenvalues nearly tie and the invariants lose digits. Where they
tie (the 2×2 gap <= 1e-9 of the spectrum, the runtime's threshold), or three tie
((K - λ4) / g4 projects then), the runtime's tie rule picks the projection of the
identity quaternion, or of e1, e2, e3 in turn where it vanishes (half turns). A unit
quaternion is always a proper rotation. About 720 elementwise nodes on [N, 1] columns.
"""

import numpy as np

from neuralmls.runtime.lock import deficits

from .graph_builder import GraphBuilder

F32, F64 = np.float32, np.float64
NEWTON_STEPS = 2       # float32 acos -> float64 top root of the cubic (quadratic convergence)
TIE = 1e-9             # relative gap below which the top eigenvalue counts as repeated
EXP_CLAMP = 80.0       # float32 exp(80) * 1024 control points stays finite
SINGULAR_FLOOR = 1e-30  # u at a control point: a finite lock term, replaced by one-hot after


# --------------------------------------------------------------------------- weights
def weights_nodes(b, points, logits, temperature, lock):
    """softmax(logits / T) with the rig's lock -> name of the [N, k] float32 weights.

    lock : None, or a dict with "form" ("blend" / "singular"), "control_points" (k, 3),
        "radius" (k,), and for the blend lock "anchor_logits" (k, k), "default_temperature"
    """
    b.dtype = np.dtype(F32)
    scaled = b.div(logits, temperature)
    if lock is None:
        return b.op("Softmax", [scaled], axis=1, hint="softmax")
    cps = np.asarray(lock["control_points"], dtype=F64)
    radius = np.asarray(lock["radius"], dtype=F64)
    k = len(radius)
    locked = radius > 0
    mask = b.const(locked.astype(F32)[None], hint="locked")
    ones = b.const(np.ones((k, 1), F32), hint="ones")
    xyz = b.columns(points, 3)
    d2 = b.total(*(b.square(b.sub(xyz[j], b.const(cps[None, :, j], F32))) for j in range(3)))
    u = b.div(d2, b.const(np.where(locked, radius * radius, 1.0)[None], F32, "radius2"))
    if lock["form"] == "singular":
        inside = b.square(b.op("Relu", [b.sub(1.0, u)]))
        term = b.mul(b.op("Log", [b.add(1.0, b.div(inside, b.maximum(u, SINGULAR_FLOOR)))]), mask)
        w0 = b.op("Softmax", [b.add(scaled, term)], axis=1, hint="softmax")
        exact = b.mul(b.cast(b.op("Equal", [u, 0.0]), F32), mask)
        hit = b.matmul(exact, ones)
        return b.add(b.mul(w0, b.sub(1.0, hit)), exact)
    # blend lock: w' = (1 - a) w + a_i e_i, a_i = λ_i(T) φ(u), φ(u) = max(0, 1 - u)²
    w0 = b.op("Softmax", [scaled], axis=1, hint="softmax")
    anchors = np.asarray(lock["anchor_logits"], dtype=F64)
    t_d = float(lock["default_temperature"])
    deficit = deficits(anchors, t_d)  # δ_i = 1 - s_i(T_d), as the runtime has it
    gaps = anchors - np.diagonal(anchors)[:, None]  # L_ij - L_ii
    e = b.mul(b.op("Exp", [b.minimum(b.div(b.const(gaps, F32, "anchor_gaps"), temperature),
                                      EXP_CLAMP)]),
              b.const(1.0 - np.eye(k), F32, "off_diagonal"))
    others = b.matmul(e, ones)  # [k, 1]: Σ_{j≠i} exp((L_ij - L_ii) / T)
    lack = b.div(others, b.add(1.0, others))  # 1 - s_i(T), without cancellation
    delta = b.const(deficit[:, None], F32, "deficit")
    full = b.either(b.less_equal(temperature, b.const(np.float32(t_d), F32, "t_default")),
                    b.less_equal(lack, delta))
    strength = b.where(full, 1.0, b.div(delta, lack))
    lam = b.mul(b.op("Transpose", [strength]), mask)  # [1, k]
    a = b.mul(b.square(b.op("Relu", [b.sub(1.0, u)])), lam)
    return b.add(b.mul(w0, b.sub(1.0, b.matmul(a, ones))), a)


# --------------------------------------------------------------------------- MLS
SYM = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3)]


def _sym(entries, a, c):
    return entries[(a, c) if a <= c else (c, a)]


def _shifted(b, kmat, lam):
    return {ij: (b.sub(v, lam) if ij[0] == ij[1] else v) for ij, v in kmat.items()}


def _sym_product(b, x, y):
    """x·y for commuting symmetric 4×4 matrices (so the product is symmetric)."""
    return {(a, c): b.total(*(b.mul(_sym(x, a, m), _sym(y, m, c)) for m in range(4)))
            for a, c in SYM}


def _column(m, i):
    return [_sym(m, a, i) for a in range(4)]


def _pick(b, cond, yes, no):
    return [b.where(cond, y, n) for y, n in zip(yes, no, strict=True)]


def _norm2(b, v):
    return b.total(*(b.square(c) for c in v))


def _unit(b, v):
    """v / |v| (0 where v = 0)."""
    n2 = _norm2(b, v)
    inv = b.where(b.greater(n2, 0.0), b.div(1.0, b.sqrt(b.maximum(n2, 1e-300))), 0.0)
    return [b.mul(c, inv) for c in v]


def _sym_matvec(b, m, v):
    return [b.dot([_sym(m, r, c) for c in range(4)], v) for r in range(4)]


def _tie_rule(b, columns, scale2):
    """The runtime's pick in a tied top eigenspace: the projection (columns of the
    projector, whose squared norms are ``scale2`` times those of ``columns``) of e0 if its
    norm is >= 1e-6, else of e1, e2 (>= 1e-3), else e3."""
    norms2 = [b.mul(_norm2(b, c), scale2) for c in columns]
    v = columns[3]
    for axis, threshold in ((2, 1e-3), (1, 1e-3), (0, 1e-6)):
        v = _pick(b, b.op("GreaterOrEqual", [norms2[axis], threshold * threshold]),
                  columns[axis], v)
    return v


def _top_singular(b, f, det_s, nonzero):
    """a = σ1 and t1 = σ2 + sign(det S) σ3, t2 = σ2 - sign(det S) σ3 of a normalised S
    (rows of ``f``), as runtime/mls.py's _top_eigenvalue computes them."""
    sxx, sxy, sxz, syx, syy, syz, szx, szy, szz = f
    b00 = b.dot([sxx, syx, szx], [sxx, syx, szx])
    b11 = b.dot([sxy, syy, szy], [sxy, syy, szy])
    b22 = b.dot([sxz, syz, szz], [sxz, syz, szz])
    b01 = b.dot([sxx, syx, szx], [sxy, syy, szy])
    b02 = b.dot([sxx, syx, szx], [sxz, syz, szz])
    b12 = b.dot([sxy, syy, szy], [sxz, syz, szz])
    mean = b.div(b.total(b00, b11, b22), 3.0)
    d00, d11, d22 = b.sub(b00, mean), b.sub(b11, mean), b.sub(b22, mean)
    spread = b.sqrt(b.div(b.add(b.dot([d00, d11, d22], [d00, d11, d22]),
                                b.mul(2.0, b.dot([b01, b02, b12], [b01, b02, b12]))), 6.0))
    safe = b.where(b.greater(spread, 1e-300), spread, 1.0)
    det_b = b.sub(b.mul(d00, b.sub(b.mul(d11, d22), b.square(b12))),
                  b.mul(b01, b.sub(b.mul(b01, d22), b.mul(b12, b02))))
    det_b = b.add(det_b, b.mul(b02, b.sub(b.mul(b01, b12), b.mul(d11, b02))))
    det_b = b.div(det_b, b.mul(b.square(safe), safe))
    h = b.maximum(b.minimum(b.div(det_b, 2.0), 1.0), -1.0)
    theta = b.cast(b.op("Acos", [b.cast(h, F32)]), F64)
    y = b.mul(2.0, b.op("Cos", [b.div(theta, 3.0)]))
    for _ in range(NEWTON_STEPS):  # y³ - 3y = 2h at its top root (simple unless y = 1)
        p = b.sub(b.mul(y, b.sub(b.square(y), 3.0)), b.mul(2.0, h))
        slope = b.mul(3.0, b.sub(b.square(y), 1.0))
        y = b.sub(y, b.where(b.greater(slope, 0.1), b.div(p, b.maximum(slope, 0.1)), 0.0))
    mu1 = b.add(mean, b.mul(spread, y))
    mu1 = b.where(nonzero, b.maximum(mu1, 1e-300), 1.0)
    pairs = [((sxx, syy), (sxy, syx)), ((sxx, syz), (sxz, syx)), ((sxy, syz), (sxz, syy)),
             ((sxx, szy), (sxy, szx)), ((sxx, szz), (sxz, szx)), ((sxy, szz), (sxz, szy)),
             ((syx, szy), (syy, szx)), ((syx, szz), (syz, szx)), ((syy, szz), (syz, szy))]
    e2 = b.total(*(b.square(b.sub(b.mul(*p), b.mul(*q))) for p, q in pairs))
    prod23 = b.div(b.square(det_s), mu1)
    sum23 = b.maximum(b.div(b.sub(e2, prod23), mu1), 0.0)
    # 2 σ2 σ3 <= σ2² + σ3²: det S carries round-off of ~1e-16 that the square root
    # below would turn into ~1e-8 (a rank-1 S would look untied)
    cross = b.minimum(b.mul(2.0, b.sqrt(prod23)), sum23)
    negative = b.less(det_s, 0.0)
    low, high = b.sub(sum23, cross), b.add(sum23, cross)
    t1 = b.sqrt(b.maximum(b.where(negative, low, high), 0.0))
    t2 = b.sqrt(b.maximum(b.where(negative, high, low), 0.0))
    return b.sqrt(mu1), t1, t2


def rotation_nodes(b, s, tiny):
    """Best rotations (9 columns, row-major) for covariances S (9 columns); S with
    ||S|| <= tiny gives the identity."""
    norm = b.sqrt(_norm2(b, s))
    nonzero = b.greater(norm, tiny)
    inv = b.where(nonzero, b.div(1.0, b.maximum(norm, 1e-300)), 0.0)
    f = [b.mul(c, inv) for c in s]
    sxx, sxy, sxz, syx, syy, syz, szx, szy, szz = f
    kmat = {(0, 0): b.total(sxx, syy, szz), (1, 1): b.sub(b.sub(sxx, syy), szz),
            (2, 2): b.sub(b.sub(syy, sxx), szz), (3, 3): b.sub(b.sub(szz, sxx), syy),
            (0, 1): b.sub(syz, szy), (0, 2): b.sub(szx, sxz), (0, 3): b.sub(sxy, syx),
            (1, 2): b.add(sxy, syx), (1, 3): b.add(szx, sxz), (2, 3): b.add(syz, szy)}
    det_s = b.sub(b.mul(sxx, b.sub(b.mul(syy, szz), b.mul(syz, szy))),
                  b.mul(sxy, b.sub(b.mul(syx, szz), b.mul(syz, szx))))
    det_s = b.add(det_s, b.mul(sxz, b.sub(b.mul(syx, szy), b.mul(syy, szx))))
    a, t1, t2 = _top_singular(b, f, det_s, nonzero)
    lam3, lam4 = b.sub(t2, a), b.neg(b.add(a, t2))
    g3 = b.sub(b.add(b.mul(2.0, a), t1), t2)
    g4 = b.add(b.add(b.mul(2.0, a), t1), t2)
    tie = b.mul(TIE, b.maximum(b.add(a, t1), b.add(a, t2)))  # 1e-9 of max |λ|
    a4 = _shifted(b, kmat, lam4)
    q = _sym_product(b, _shifted(b, kmat, lam3), a4)  # (K - λ3)(K - λ4) = g3 g4 P12
    # Rayleigh-Ritz in the top plane P12: u1 = its column of largest diagonal, u2 the
    # largest of P12 J_m u1 (J_m: the quaternion units, J_m u1 ⟂ u1), then the 2×2 problem
    best, best_d = _column(q, 0), q[(0, 0)]
    for i in range(1, 4):
        better = b.greater(q[(i, i)], best_d)
        best = _pick(b, better, _column(q, i), best)
        best_d = b.maximum(best_d, q[(i, i)])
    u1 = _unit(b, best)
    w_, x_, y_, z_ = u1
    turns = [[b.neg(x_), w_, b.neg(z_), y_], [b.neg(y_), z_, w_, b.neg(x_)],
             [b.neg(z_), b.neg(y_), x_, w_]]
    images = [_sym_matvec(b, q, t) for t in turns]
    norms = [_norm2(b, c) for c in images]
    u2, best_n = images[0], norms[0]
    for c, n_ in zip(images[1:], norms[1:], strict=True):
        better = b.greater(n_, best_n)
        u2 = _pick(b, better, c, u2)
        best_n = b.maximum(best_n, n_)
    overlap = b.dot(u1, u2)
    u2 = _unit(b, [b.sub(c, b.mul(overlap, d)) for c, d in zip(u2, u1, strict=True)])
    ku1, ku2 = _sym_matvec(b, kmat, u1), _sym_matvec(b, kmat, u2)
    m11, m12, m22 = b.dot(u1, ku1), b.dot(u1, ku2), b.dot(u2, ku2)
    half = b.div(b.sub(m11, m22), 2.0)
    radius = b.sqrt(b.add(b.square(half), b.square(m12)))
    upper = b.op("GreaterOrEqual", [half, 0.0])
    c1 = b.where(upper, b.add(half, radius), m12)
    c2 = b.where(upper, m12, b.sub(radius, half))
    v = [b.add(b.mul(c1, p), b.mul(c2, r)) for p, r in zip(u1, u2, strict=True)]
    # tied top eigenvalue: the runtime's tie rule on the projector onto the tied space,
    # (K - λ3)(K - λ4) / (g3 g4) for two, (K - λ4) / g4 for three
    triple = b.less_equal(g3, tie)
    projector = {ij: b.where(triple, a4[ij], q[ij]) for ij in SYM}
    scale2 = b.div(1.0, b.maximum(b.square(b.where(triple, g4, b.mul(g3, g4))), 1e-300))
    tied = _tie_rule(b, [_column(projector, i) for i in range(4)], scale2)
    v = _pick(b, b.either(triple, b.less_equal(b.mul(2.0, radius), tie)), tied, v)
    n2 = _norm2(b, v)
    usable = b.both(nonzero, b.greater(n2, 0.0))
    scale = b.where(usable, b.div(1.0, b.sqrt(b.maximum(n2, 1e-300))), 0.0)
    w, x, y, z = [b.mul(c, scale) for c in v]
    w = b.where(usable, w, 1.0)
    return _quaternion_matrix(b, w, x, y, z)


def _quaternion_matrix(b, w, x, y, z):
    """Unit quaternion columns -> rotation entries (9 columns), runtime/mls.py's formula."""
    x2, y2, z2 = b.mul(2.0, x), b.mul(2.0, y), b.mul(2.0, z)
    xx, yy, zz = b.mul(x, x2), b.mul(y, y2), b.mul(z, z2)
    xy, xz, yz = b.mul(x, y2), b.mul(x, z2), b.mul(y, z2)
    wx, wy, wz = b.mul(w, x2), b.mul(w, y2), b.mul(w, z2)
    return [b.sub(1.0, b.add(yy, zz)), b.sub(xy, wz), b.add(xz, wy),
            b.add(xy, wz), b.sub(1.0, b.add(xx, zz)), b.sub(yz, wx),
            b.sub(xz, wy), b.add(yz, wx), b.sub(1.0, b.add(xx, yy))]


def _affine_linear(b, s, a, tiny):
    """runtime/mls.py's affine branch: lin = (I + (A + λI)⁻¹ (S - A))ᵀ, scale-free."""
    trace = b.total(a[0], a[4], a[8])
    significant = b.greater(trace, tiny)
    inv_trace = b.where(significant, b.div(1.0, b.where(significant, trace, 1.0)), 0.0)
    m = [b.mul(c, inv_trace) for c in a]
    ridge = b.where(b.greater(b.total(m[0], m[4], m[8]), 0.0), 1e-10, 1.0)
    m00, m11, m22 = b.add(m[0], ridge), b.add(m[4], ridge), b.add(m[8], ridge)
    m01, m02, m12 = m[1], m[2], m[5]
    i00 = b.sub(b.mul(m11, m22), b.square(m12))
    i01 = b.sub(b.mul(m02, m12), b.mul(m01, m22))
    i02 = b.sub(b.mul(m01, m12), b.mul(m02, m11))
    i11 = b.sub(b.mul(m00, m22), b.square(m02))
    i12 = b.sub(b.mul(m01, m02), b.mul(m00, m12))
    i22 = b.sub(b.mul(m00, m11), b.square(m01))
    det = b.dot([m00, m01, m02], [i00, i01, i02])
    ai = [b.div(c, det) for c in (i00, i01, i02, i01, i11, i12, i02, i12, i22)]
    d = [b.mul(b.sub(sc, ac), inv_trace) for sc, ac in zip(s, a, strict=True)]
    lin = []
    for i in range(3):
        for j in range(3):
            acc = b.dot([ai[3 * j + m_] for m_ in range(3)], [d[3 * m_ + i] for m_ in range(3)])
            lin.append(b.add(acc, 1.0) if i == j else acc)
    return lin


def _outer(b, u, v):
    return [b.mul(u[i], v[j]) for i in range(3) for j in range(3)]


def _rest_table(pc, mode):
    """(k, m) per-control-point rows whose weighted sums are the source moments."""
    k = len(pc)
    table = [pc]
    if mode == "similarity":
        table.append(np.einsum("ij,ij->i", pc, pc)[:, None])
    elif mode == "affine":
        table.append((pc[:, :, None] * pc[:, None, :]).reshape(k, 9))
    table.append(np.ones((k, 1)))
    return np.hstack(table)


def mls_rest_nodes(b, points, weights, control_points, mode):
    """The part of MLS that depends on the rest points and their weights only -> a dict
    of names: ``rest`` ([N, k] float64, the weights without the dominant control point),
    ``onehot`` ([N, k] float64, the dominant one), ``terms`` (a list of [N, 1] float64
    columns: 1 / Σw, c, e, the dominant source p_r, w̄_p, d_p, e p_r, x - p_r - d_p and
    the mode's extra source moments, in this order)."""
    b.dtype = np.dtype(F64)
    p = np.asarray(control_points, dtype=F64).reshape(-1, 3)
    k = len(p)
    cp = p.mean(axis=0)
    pc = p - cp
    ones_k = b.const(np.ones((k, 1)), hint="ones")
    x = b.sub(b.cast(points, F64), b.const(cp[None], hint="cp"))
    w = b.cast(weights, F64)
    dominant = b.op("ArgMax", [weights], axis=1, keepdims=1)
    onehot = b.cast(b.op("Equal", [b.cast(dominant, F64), b.const(np.arange(k, dtype=F64)[None])]),
                    F64)
    w_dom_part = b.mul(w, onehot)
    w_dom = b.matmul(w_dom_part, ones_k)
    rest = b.sub(w, w_dom_part)  # W': the weights without the dominant one
    table = _rest_table(pc, mode)
    mom = b.columns(b.matmul(rest, b.const(table, hint="rest_table")), table.shape[1])
    inv = b.div(1.0, b.add(mom[-1], w_dom))
    c = b.mul(mom[-1], inv)
    e = b.sub(1.0, c)
    pr = b.columns(b.matmul(onehot, b.const(pc, hint="sources")), 3)
    wp = [b.mul(mom[j], inv) for j in range(3)]
    dp = [b.sub(wp[j], b.mul(c, pr[j])) for j in range(3)]
    epr = [b.mul(e, pr[j]) for j in range(3)]
    xc = b.columns(x, 3)
    rel = [b.sub(b.sub(xc[j], pr[j]), dp[j]) for j in range(3)]
    extra = mom[3:-1]  # similarity: Σw'|p̂|²; affine: Σw' p̂ p̂ᵀ (9)
    return {"rest": rest, "onehot": onehot,
            "terms": [inv, c, e, *pr, *wp, *dp, *epr, *rel, *extra]}


def rest_term_count(mode):
    """Columns of :func:`mls_rest_nodes`'s ``terms`` for ``mode``."""
    return 18 + {"similarity": 1, "affine": 9}.get(mode, 0)


def mls_pose_nodes(b, rest, targets, control_points, mode):
    """The part of MLS that depends on the targets: ``rest`` as :func:`mls_rest_nodes`
    returns it (names of [N, k] float64 ``rest`` and ``onehot``, and the [N, 1] float64
    ``terms``), [k, 3] float32 ``targets`` -> (deformed [N, 3] float32, linear [N, 3, 3]
    float32) names."""
    b.dtype = np.dtype(F64)
    p = np.asarray(control_points, dtype=F64).reshape(-1, 3)
    k = len(p)
    pc = p - p.mean(axis=0)
    t = rest["terms"]
    inv, c, e, pr, wp, dp, epr, rel, extra = (t[0], t[1], t[2], t[3:6], t[6:9], t[9:12],
                                              t[12:15], t[15:18], t[18:])
    onehot, w_rest = rest["onehot"], rest["rest"]
    # the targets' moments
    q = b.cast(targets, F64)
    cq = b.matmul(b.const(np.full((1, k), 1.0 / k), hint="mean"), q)
    qc = b.sub(q, cq)
    select = np.zeros((3, 9))
    select[np.tile(np.arange(3), 3), np.arange(9)] = 1.0
    pq = b.mul(b.const(np.repeat(pc, 3, axis=1), hint="sources_rep"),
               b.matmul(qc, b.const(select, hint="select")))
    wq = [b.mul(col, inv) for col in b.columns(b.matmul(w_rest, qc), 3)]
    mom_pq = [b.mul(col, inv) for col in b.columns(b.matmul(w_rest, pq), 9)]
    qr = b.columns(b.matmul(onehot, qc), 3)
    dq = [b.sub(wq[j], b.mul(c, qr[j])) for j in range(3)]
    s = [b.sub(b.sub(m_, u), v) for m_, u, v in zip(
        mom_pq, _outer(b, wp, [b.add(wq[j], b.mul(e, qr[j])) for j in range(3)]),
        _outer(b, epr, dq), strict=True)]
    p_extent = max(float(np.einsum("ij,ij->i", pc, pc).max()), 1e-300)
    q_extent = b.op("ReduceMax", [b.matmul(b.square(qc), b.const(np.ones((3, 1))))], keepdims=1)
    tiny = b.mul(b.mul(1e-12, c), b.maximum(q_extent, p_extent))
    if mode == "affine":
        a = [b.sub(b.sub(m_, u), v) for m_, u, v in zip(
            [b.mul(extra[i], inv) for i in range(9)],
            _outer(b, wp, [b.add(wp[j], epr[j]) for j in range(3)]), _outer(b, epr, dp),
            strict=True)]
        lin = _affine_linear(b, s, a, tiny)
    else:
        lin = rotation_nodes(b, s, tiny)
        if mode == "similarity":
            spread = b.sub(b.mul(extra[0], inv), b.mul(2.0, b.dot(pr, wp)))
            spread = b.sub(b.add(spread, b.mul(c, b.dot(pr, pr))), b.dot(dp, dp))
            geometric = b.cast(b.greater(b.sqrt(_norm2(b, s)), tiny), F64)
            tr = b.mul(b.dot(lin, [s[3 * j + i] for i in range(3) for j in range(3)]), geometric)
            significant = b.greater(spread, tiny)
            scale = b.where(significant, b.div(tr, b.where(significant, spread, 1.0)), 1.0)
            lin = [b.mul(v, scale) for v in lin]
    moved = [b.add(b.add(b.dot(lin[3 * i:3 * i + 3], rel), qr[i]), dq[i]) for i in range(3)]
    deformed = b.cast(b.add(b.concat(moved), cq), F32)
    linear = b.cast(b.op("Reshape", [b.concat(lin), b.const(np.array([-1, 3, 3]), np.int64,
                                                             "shape")]), F32)
    return deformed, linear


def mls_nodes(b, points, weights, targets, control_points, mode):
    """MLS of [N, 3] float32 ``points`` with [N, k] float32 ``weights`` for [k, 3] float32
    ``targets`` -> (deformed [N, 3] float32, linear [N, 3, 3] float32) names: the rest
    part then the pose part, in one graph."""
    rest = mls_rest_nodes(b, points, weights, control_points, mode)
    return mls_pose_nodes(b, rest, targets, control_points, mode)


__all__ = ["GraphBuilder", "mls_nodes", "mls_pose_nodes", "mls_rest_nodes", "rest_term_count",
           "rotation_nodes", "weights_nodes"]
