"""Compiled rigid / similarity MLS, one point at a time (optional: needs numba, the 'fast' extra).

The same algorithm as :func:`neuralmls.runtime.mls._solve_block`, written as scalar code
per point so nothing is materialised between steps: moments relative to the dominant
control point, the normalised covariance, the top eigenvalue of Horn's matrix from the
singular-value invariants, its eigenvector from column 0 of the adjugate (the arithmetic
of these steps is :mod:`.rotations`' own, inlined: ``_HELPERS``). Points where
that column is ill conditioned (turns near 180°, a repeated top eigenvalue, a zero
covariance) are flagged and the caller solves them with the numpy path, which has the
general adjugate and ``eigh`` fallbacks - so both paths return the same results up to
float rounding, and edge cases have one implementation.

The kernel releases the GIL (``nogil``); the caller runs blocks on its own threads, so no
numba threading layer is involved. Compiled code is cached on disk (``cache=True``) after
the first use in an environment.
"""

import math
import os
import threading

import numpy as np

from .compiled import inline_helpers, start_background
from .rotations import (  # the arithmetic shared with the numpy path, inlined by numba
    _adjugate_column0, _cofactors, _gram_invariants, _horn_entries, _minor_invariants,
    _quaternion_entries, _two_row_minors)

numba = None


_HELPERS = ("_gram_invariants", "_cofactors", "_minor_invariants", "_horn_entries",
            "_two_row_minors", "_adjugate_column0", "_quaternion_entries")

BLOCK = 128  # points per stage: each stage's loop is free of long dependency chains


def _kernel(x, cp, cq, w, p, q, scaled, extent2, moved, lin, flagged):
    """x (m, 3) points, w (m, k) weights (float32 or float64), p/q (k, 3) control points
    centred on cp/cq (3,).

    Writes moved (m, 3), lin (m, 9) row-major linear maps (or nothing if lin has no
    rows), flagged (m,) True where the numpy path must solve the point. Returns the
    number flagged.

    Works in blocks, in three passes over each block (moments; top eigenvalue;
    eigenvector, rotation, result): one point's steps depend on each other, so a single
    pass per point leaves the CPU waiting on latencies; consecutive points of one pass
    are independent and overlap.
    """
    m, k = w.shape
    count = 0
    sv = np.empty((9, BLOCK))      # normalised covariance S / ||S||
    ctx = np.empty((12, BLOCK))    # r, ||S||, c, inv, dp (3), dq (3), spread (similarity), tiny
    lam_b = np.empty(BLOCK)
    ok = np.empty(BLOCK, dtype=np.bool_)
    for start in range(0, m, BLOCK):
        nb = min(BLOCK, m - start)
        # pass 1: dominant control point, moments of the others (see _solve_block), S
        for j in range(nb):
            n = start + j
            r = 0
            best = float(w[n, 0])
            for i in range(1, k):
                if w[n, i] > best:
                    best = float(w[n, i])
                    r = i
            ok[j] = best >= 0.0
            c = 0.0
            wp0 = wp1 = wp2 = wq0 = wq1 = wq2 = 0.0
            m00 = m01 = m02 = m10 = m11 = m12 = m20 = m21 = m22 = 0.0
            pp = 0.0
            for i in range(k):
                if i == r:
                    continue
                wi = float(w[n, i])
                if wi < 0.0:
                    ok[j] = False
                p0, p1, p2 = p[i, 0], p[i, 1], p[i, 2]
                q0, q1, q2 = q[i, 0], q[i, 1], q[i, 2]
                c += wi
                wp0 += wi * p0
                wp1 += wi * p1
                wp2 += wi * p2
                wq0 += wi * q0
                wq1 += wi * q1
                wq2 += wi * q2
                m00 += wi * (p0 * q0)
                m01 += wi * (p0 * q1)
                m02 += wi * (p0 * q2)
                m10 += wi * (p1 * q0)
                m11 += wi * (p1 * q1)
                m12 += wi * (p1 * q2)
                m20 += wi * (p2 * q0)
                m21 += wi * (p2 * q1)
                m22 += wi * (p2 * q2)
                pp += wi * (p0 * p0 + p1 * p1 + p2 * p2)
            total = best + c
            if not total > 0.0:
                ok[j] = False
                total = 1.0
            inv = 1.0 / total
            c *= inv
            wp0 *= inv
            wp1 *= inv
            wp2 *= inv
            wq0 *= inv
            wq1 *= inv
            wq2 *= inv
            pr0, pr1, pr2 = p[r, 0], p[r, 1], p[r, 2]
            qr0, qr1, qr2 = q[r, 0], q[r, 1], q[r, 2]
            dp0, dp1, dp2 = wp0 - c * pr0, wp1 - c * pr1, wp2 - c * pr2
            e = 1.0 - c
            ep0, ep1, ep2 = e * pr0, e * pr1, e * pr2
            dq0, dq1, dq2 = wq0 - c * qr0, wq1 - c * qr1, wq2 - c * qr2
            u0, u1, u2 = wq0 + e * qr0, wq1 + e * qr1, wq2 + e * qr2
            sv[0, j] = m00 * inv - wp0 * u0 - ep0 * dq0
            sv[1, j] = m01 * inv - wp0 * u1 - ep0 * dq1
            sv[2, j] = m02 * inv - wp0 * u2 - ep0 * dq2
            sv[3, j] = m10 * inv - wp1 * u0 - ep1 * dq0
            sv[4, j] = m11 * inv - wp1 * u1 - ep1 * dq1
            sv[5, j] = m12 * inv - wp1 * u2 - ep1 * dq2
            sv[6, j] = m20 * inv - wp2 * u0 - ep2 * dq0
            sv[7, j] = m21 * inv - wp2 * u1 - ep2 * dq1
            sv[8, j] = m22 * inv - wp2 * u2 - ep2 * dq2
            ctx[0, j] = r
            ctx[2, j] = c
            ctx[4, j], ctx[5, j], ctx[6, j] = dp0, dp1, dp2
            ctx[7, j], ctx[8, j], ctx[9, j] = dq0, dq1, dq2
            ctx[10, j] = (pp * inv - 2.0 * (pr0 * wp0 + pr1 * wp1 + pr2 * wp2)
                          + c * (pr0 * pr0 + pr1 * pr1 + pr2 * pr2)
                          - (dp0 * dp0 + dp1 * dp1 + dp2 * dp2))
            ctx[11, j] = 1e-12 * c * extent2
        # pass 2: normalise S, top eigenvalue of Horn's matrix (see _top_eigenvalue)
        for j in range(nb):
            norm = 0.0
            for t in range(9):
                norm += sv[t, j] * sv[t, j]
            norm = math.sqrt(norm)
            ctx[1, j] = norm
            if not norm > ctx[11, j]:
                ok[j] = False  # zero covariance: the identity, decided by the numpy path
                norm = 1.0
            f = 1.0 / norm
            for t in range(9):
                sv[t, j] *= f
            sxx, sxy, sxz = sv[0, j], sv[1, j], sv[2, j]
            syx, syy, syz = sv[3, j], sv[4, j], sv[5, j]
            szx, szy, szz = sv[6, j], sv[7, j], sv[8, j]
            mean, dev2, det_dev = _gram_invariants(sxx, sxy, sxz, syx, syy, syz, szx, szy, szz)
            spread = math.sqrt(dev2 / 6.0)
            safe = spread if spread > 1e-300 else 1.0
            det_b = det_dev / (safe * safe * safe)
            half = min(max(det_b / 2.0, -1.0), 1.0)
            mu1 = max(mean + 2.0 * spread * math.cos(math.acos(half) / 3.0), 1e-300)
            e2, det_s = _minor_invariants(
                sxx, sxy, sxz, _cofactors(sxx, sxy, sxz, syx, syy, syz, szx, szy, szz))
            prod23 = det_s * det_s / mu1
            sum_sq23 = max((e2 - prod23) / mu1, 0.0)
            cross = 2.0 * math.sqrt(prod23)
            t2 = sum_sq23 - cross if det_s < 0 else sum_sq23 + cross
            lam_b[j] = math.sqrt(mu1) + math.sqrt(max(t2, 0.0))
        # pass 3: eigenvector from column 0 of adj(K - λI) (see _rotation_soa), rotation, result
        for j in range(nb):
            n = start + j
            sxx, sxy, sxz = sv[0, j], sv[1, j], sv[2, j]
            syx, syy, syz = sv[3, j], sv[4, j], sv[5, j]
            szx, szy, szz = sv[6, j], sv[7, j], sv[8, j]
            lam = lam_b[j]
            _, k01, k02, k03, k11, k12, k13, k22, k23, k33 = _horn_entries(
                sxx, sxy, sxz, syx, syy, syz, szx, szy, szz)
            a11, a22, a33 = k11 - lam, k22 - lam, k33 - lam
            lower = _two_row_minors(k02, k12, a22, k23, k03, k13, k23, a33)
            v0, v1, v2, v3 = _adjugate_column0(k01, a11, k12, k13, lower)
            vn2 = v0 * v0 + v1 * v1 + v2 * v2 + v3 * v3
            if not (ok[j] and 16.0 * v0 * v0 >= vn2 and abs(v0) > 1e-6 and math.isfinite(vn2)):
                flagged[n] = True
                count += 1
                continue
            vn = 1.0 / math.sqrt(vn2)
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = _quaternion_entries(
                v0 * vn, v1 * vn, v2 * vn, v3 * vn)
            if scaled and ctx[10, j] > ctx[11, j]:
                # similarity: scale = tr(R S) / spread (S unnormalised), unit where spread ~ 0
                tr = ctx[1, j] * (r00 * sxx + r01 * syx + r02 * szx + r10 * sxy + r11 * syy
                                  + r12 * szy + r20 * sxz + r21 * syz + r22 * szz)
                scale = tr / ctx[10, j]
                r00 *= scale
                r01 *= scale
                r02 *= scale
                r10 *= scale
                r11 *= scale
                r12 *= scale
                r20 *= scale
                r21 *= scale
                r22 *= scale
            r = int(ctx[0, j])
            e0 = (x[n, 0] - cp[0]) - p[r, 0] - ctx[4, j]
            e1 = (x[n, 1] - cp[1]) - p[r, 1] - ctx[5, j]
            e2_ = (x[n, 2] - cp[2]) - p[r, 2] - ctx[6, j]
            moved[n, 0] = (r00 * e0 + r01 * e1 + r02 * e2_ + q[r, 0] + ctx[7, j]) + cq[0]
            moved[n, 1] = (r10 * e0 + r11 * e1 + r12 * e2_ + q[r, 1] + ctx[8, j]) + cq[1]
            moved[n, 2] = (r20 * e0 + r21 * e1 + r22 * e2_ + q[r, 2] + ctx[9, j]) + cq[2]
            if lin.shape[0]:
                lin[n, 0], lin[n, 1], lin[n, 2] = r00, r01, r02
                lin[n, 3], lin[n, 4], lin[n, 5] = r10, r11, r12
                lin[n, 6], lin[n, 7], lin[n, 8] = r20, r21, r22
    return count


_compiled = None
_compile_error = None
_lock = threading.Lock()  # a prefetching thread and the caller load once


def kernel():
    """The compiled kernel, or None (numba missing or compilation failed; see ``status()``).

    numba is imported and the kernel loaded (from its on-disk cache after the first
    compilation) on the first call: ~0.5-1 s once per process.
    """
    with _lock:
        return _load()


def prefetch():
    """Load the kernel in a background thread (numba's import and the cached code overlap
    other work, e.g. evaluating the weights); :func:`kernel` then waits for it."""
    if _compiled is None and _compile_error is None:
        start_background(kernel, "neuralmls-mls-kernel")


def _load():
    global _compiled, _compile_error, numba
    if _compiled is None and _compile_error is None:
        if os.environ.get("NEURALMLS_NO_NUMBA"):
            _compile_error = "numba disabled by NEURALMLS_NO_NUMBA"
            return None
        try:
            import numba as numba_module
        except ImportError as exc:
            _compile_error = f"numba not installed ({exc}); the 'fast' extra provides it"
            return None
        errors = []
        for cache in (True, False):  # no writable cache folder: compile per process instead
            try:
                inline_helpers(numba_module, globals(), _HELPERS)
                fn = numba_module.njit(nogil=True, cache=cache, error_model="numpy")(_kernel)
                _warm_up(fn)
            except Exception as exc:  # a numba/LLVM problem must never stop a deformation
                errors.append(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
                continue
            _compiled, numba = fn, numba_module
            break
        else:
            _compile_error = f"numba could not compile the kernel ({errors[-1][:200]})"
    return _compiled


SELF_TEST_TOLERANCE = 1e-9  # |error| of a unit-sized rotation: rounding is ~1e-16


def _warm_up(fn):
    """Compile (or load) both weight dtypes, writable and read-only (a rig's shared
    weights), now, on a tiny input, and check one result against the exact rotation
    within SELF_TEST_TOLERANCE (the kernel's arithmetic differs from numpy's solver, so
    the check is a stated tolerance, never bit equality: it holds on every CPU)."""
    x = np.array([[0.2, 0.1, 0.3]])
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # about z
    q = p @ turn.T
    zero = np.zeros(3)
    for dtype, writable in ((np.float64, True), (np.float32, True), (np.float32, False)):
        out, lin, flagged = np.empty((1, 3)), np.empty((1, 9)), np.zeros(1, dtype=np.bool_)
        w = np.array([[0.1, 0.2, 0.3, 0.4]], dtype=dtype)
        w.setflags(write=writable)
        fn(x, zero, zero, w, p, q, False, 1.0, out, lin, flagged)
        if flagged[0] or not np.abs(out - x @ turn.T).max() <= SELF_TEST_TOLERANCE:
            raise RuntimeError(f"kernel self-test failed: {out.tolist()}")


def status():
    """'compiled (numba X)' or why the numpy path is used."""
    if kernel() is not None:
        return f"compiled (numba {numba.__version__})"
    return _compile_error


def solve_block(x, cp, cq, w, p, q, similarity, extent2, out, lin=None):
    """Run the kernel on one block, writing ``out`` (m, 3) and ``lin`` (m, 9) if given.

    Returns the indices (into the block) of the flagged points, which the caller solves
    with the numpy path; their rows of ``out``/``lin`` are left unwritten.
    """
    m = len(x)
    flagged = np.zeros(m, dtype=np.bool_)
    if w.dtype != np.float32:
        w = np.asarray(w, dtype=np.float64)
    count = kernel()(np.ascontiguousarray(x, dtype=np.float64), cp, cq, np.ascontiguousarray(w),
                     p, q, bool(similarity), float(extent2), out,
                     _NO_MAPS if lin is None else lin, flagged)
    return np.flatnonzero(flagged) if count else np.zeros(0, dtype=np.intp)


_NO_MAPS = np.empty((0, 9))
