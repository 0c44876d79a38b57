"""The compiled MLS kernel returns what the numpy path returns, edge cases included."""

import numpy as np
import pytest
from conftest import random_rotation
from neuralmls.runtime import mls, mls_kernel
from neuralmls.runtime.rig import softmax

if mls_kernel.kernel() is None:
    pytest.skip(mls_kernel.status(), allow_module_level=True)


def both(monkeypatch, *args, **kwargs):
    monkeypatch.setattr(mls, "use_kernel", False)
    ref = mls.deform(*args, return_transforms=True, **kwargs)
    monkeypatch.setattr(mls, "use_kernel", True)
    got = mls.deform(*args, return_transforms=True, **kwargs)
    return ref, got


def agree(ref, got, tol=1e-9):
    (ro, rm), (go, gm) = ref, got
    scale = max(1.0, float(np.abs(ro).max()))
    assert np.abs(go - ro).max() <= tol * scale
    assert np.abs(gm - rm).max() <= tol * max(1.0, float(np.abs(rm).max()))


def scene(rng, n=4000, k=10, temperature=0.3):
    p = rng.normal(size=(k, 3))
    x = rng.normal(size=(n, 3)) * 1.5
    d = np.linalg.norm(x[:, None] - p[None], axis=2)
    w = softmax(-d, temperature)
    q = p + rng.normal(scale=0.3, size=p.shape)
    return x, w, p, q


@pytest.mark.parametrize("mode", ["rigid", "similarity"])
@pytest.mark.parametrize("temperature", [0.02, 0.3, 5.0])
def test_random_scenes(rng, monkeypatch, mode, temperature):
    x, w, p, q = scene(rng, temperature=temperature)
    # Low T: at points whose weights are one-hot to 1e-7, S is rank 1 to 1e-7 and the
    # rotation about its axis is ill conditioned; both paths are ~1e-5 from an SVD there.
    tol = 1e-4 if temperature < 0.1 else 1e-9
    agree(*both(monkeypatch, x, w, p, q, mode=mode), tol=tol)
    maps = both(monkeypatch, x, w, p, q, mode=mode)[1][1]
    if mode == "rigid":
        assert np.allclose(np.linalg.det(maps), 1.0, atol=1e-9)


@pytest.mark.parametrize("case", ["identity", "global_rotation", "half_turn", "k1", "k2",
                                  "collinear", "coplanar", "one_hot", "far_away", "float64_w"])
def test_edge_cases(rng, monkeypatch, case):
    x, w, p, q = scene(rng, n=3000)
    if case == "identity":
        q = p.copy()
    elif case == "global_rotation":
        r = random_rotation(rng)
        q = p @ r.T + rng.normal(size=3)
    elif case == "half_turn":  # 180° turns: the adjugate column 0 vanishes -> numpy path
        q = p * np.array([-1.0, -1.0, 1.0])
    elif case == "k1":
        x, w, p, q = scene(rng, n=3000, k=1)
    elif case == "k2":
        x, w, p, q = scene(rng, n=3000, k=2)
    elif case == "collinear":
        p = np.outer(np.linspace(-1, 1, 10), [1.0, 2.0, -0.5])
        q = p + rng.normal(scale=0.1, size=p.shape)
    elif case == "coplanar":
        p[:, 2] = 0.0
        q = p + rng.normal(scale=0.1, size=p.shape)
    elif case == "one_hot":
        w = np.eye(10, dtype=np.float32)[rng.integers(0, 10, len(x))]
    elif case == "far_away":
        x = x * 1e3
    elif case == "float64_w":
        w = w.astype(np.float64)
    for mode in ("rigid", "similarity"):
        ref, got = both(monkeypatch, x, w, p, q, mode=mode)
        agree(ref, got, tol=1e-7)
    if case == "global_rotation":
        np.testing.assert_allclose(got[0], x @ r.T + (q - p @ r.T)[0], atol=1e-8)


def test_bad_weights_raise_the_same_error(rng, monkeypatch):
    x, w, p, q = scene(rng, n=200)
    for bad in (-1.0, 0.0):
        ww = np.array(w, dtype=np.float64)
        ww[17] = bad
        for use in (False, True):
            monkeypatch.setattr(mls, "use_kernel", use)
            with pytest.raises(ValueError, match="weights must be >= 0"):
                mls.rigid(x, ww, p, q)


def test_auto_uses_the_kernel_for_large_inputs_only(monkeypatch):
    monkeypatch.setattr(mls, "use_kernel", "auto")
    assert mls.backend(10).startswith("numpy (fewer than")
    assert mls.backend(10 ** 6).startswith("compiled (numba")
    monkeypatch.setattr(mls, "use_kernel", False)
    assert mls.backend() == "numpy (use_kernel is False)"


def test_threads_and_chunks(rng, monkeypatch):
    x, w, p, q = scene(rng, n=20000)
    monkeypatch.setattr(mls, "use_kernel", True)
    a = mls.rigid(x, w, p, q, threads=1)
    b = mls.rigid(x, w, p, q, threads=2, chunk_size=1000)
    assert np.array_equal(a, b)


def test_a_failing_compiler_falls_back_to_numpy(rng, monkeypatch):
    monkeypatch.setattr(mls_kernel, "_compiled", None)
    monkeypatch.setattr(mls_kernel, "_compile_error", None)

    def broken(fn):
        raise RuntimeError("LLVM exploded")

    monkeypatch.setattr(mls_kernel, "_warm_up", broken)
    monkeypatch.setattr(mls, "use_kernel", True)
    assert mls_kernel.kernel() is None
    assert "LLVM exploded" in mls.backend()
    x, w, p, q = scene(rng, n=500)
    out = mls.rigid(x, w, p, q)  # the numpy path answers
    monkeypatch.setattr(mls, "use_kernel", False)
    np.testing.assert_array_equal(out, mls.rigid(x, w, p, q))


def test_disabled_by_environment(monkeypatch):
    monkeypatch.setattr(mls_kernel, "_compiled", None)
    monkeypatch.setattr(mls_kernel, "_compile_error", None)
    monkeypatch.setenv("NEURALMLS_NO_NUMBA", "1")
    assert mls_kernel.kernel() is None and "NEURALMLS_NO_NUMBA" in mls_kernel.status()
