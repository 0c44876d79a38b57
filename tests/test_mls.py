"""The MLS solvers: exactness, invariances and proper rotations."""

import numpy as np
import pytest
from conftest import random_rotation
from neuralmls.runtime import mls
from neuralmls.runtime.rig import softmax


@pytest.fixture(autouse=True)
def backend(solver):
    """Every test here runs on both solvers (see conftest.solver)."""
    return solver


def _setup(rng, n=500, k=10):
    p = rng.normal(size=(k, 3))
    x = rng.normal(size=(n, 3)) * 1.5
    w = rng.random((n, k)) ** 4 + 1e-6
    return x, w, p


@pytest.mark.parametrize("mode", mls.MODES)
def test_identity_targets_give_identity(rng, mode):
    x, w, p = _setup(rng)
    out = mls.deform(x, w, p, p, mode=mode)
    np.testing.assert_allclose(out, x, atol=1e-9)


@pytest.mark.parametrize("mode", mls.MODES)
def test_global_rigid_motion_is_reproduced_exactly(rng, mode):
    x, w, p = _setup(rng)
    r = random_rotation(rng)
    t = rng.normal(size=3) * 5
    q = p @ r.T + t
    out, maps = mls.deform(x, w, p, q, mode=mode, return_transforms=True)
    tol = 1e-6 if mode == "affine" else 1e-8  # affine: exact up to its 1e-10 ridge
    np.testing.assert_allclose(out, x @ r.T + t, atol=tol)
    np.testing.assert_allclose(maps, np.broadcast_to(r, maps.shape), atol=tol)


@pytest.mark.parametrize("mode", ["similarity", "affine"])
def test_global_similarity_is_reproduced(rng, mode):
    x, w, p = _setup(rng)
    r, s, t = random_rotation(rng), 2.5, rng.normal(size=3)
    q = s * p @ r.T + t
    tol = 1e-6 if mode == "affine" else 1e-8  # affine: exact up to its 1e-10 ridge
    np.testing.assert_allclose(mls.deform(x, w, p, q, mode=mode), s * x @ r.T + t, atol=tol)


def test_global_affine_is_reproduced_by_affine(rng):
    x, w, p = _setup(rng)
    a = rng.normal(size=(3, 3)) + 2 * np.eye(3)
    t = rng.normal(size=3)
    np.testing.assert_allclose(mls.affine(x, w, p, p @ a.T + t), x @ a.T + t, atol=1e-7)


@pytest.mark.parametrize("mode", mls.MODES)
def test_scaling_weights_changes_nothing_proposition_1(rng, mode):
    x, w, p = _setup(rng)
    q = p + rng.normal(size=p.shape) * 0.3
    scaled = w * (rng.random((len(w), 1)) * 100 + 0.01)
    np.testing.assert_allclose(mls.deform(x, scaled, p, q, mode=mode),
                               mls.deform(x, w, p, q, mode=mode), atol=1e-9)


def test_rigid_never_reflects_on_random_configurations(rng):
    for _ in range(20):
        x, w, p = _setup(rng, n=2000, k=int(rng.integers(2, 12)))
        q = rng.normal(size=p.shape) * 2  # arbitrary targets: many S with det < 0
        _, rot = mls.rigid(x, w, p, q, return_transforms=True)
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
        np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2),
                                   np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)


def test_fast_rotation_matches_svd_reference(rng):
    s = rng.normal(size=(20000, 3, 3))
    s[::7] *= 1e-6  # small scales
    s[::11, :, 2] = 0.0  # rank-2 (coplanar) covariances
    s[::13] = np.einsum("ni,nj->nij", rng.normal(size=(len(s[::13]), 3)),
                        rng.normal(size=(len(s[::13]), 3)))  # rank 1: ambiguous, compare score
    fast, ref = mls.best_rotation(s), mls.best_rotation_svd(s)
    score_fast = np.einsum("nij,nji->n", fast, s)
    score_ref = np.einsum("nij,nji->n", ref, s)
    scale = np.linalg.norm(s, axis=(1, 2))
    np.testing.assert_allclose(score_fast, score_ref, atol=1e-9 * scale.max(), rtol=1e-9)
    unique = np.ones(len(s), bool)
    unique[::13] = False
    unique[::11] = False  # rank 2 is still unique, but skip the ill-conditioned mix
    np.testing.assert_allclose(fast[unique], ref[unique], atol=1e-7)
    np.testing.assert_allclose(np.linalg.det(fast), 1.0, atol=1e-9)


def test_degenerate_covariance_picks_rotation_closest_to_identity():
    s = np.zeros((2, 3, 3))
    s[1] = np.outer([1.0, 0, 0], [1.0, 0, 0])  # one direction, already aligned
    np.testing.assert_allclose(mls.best_rotation(s), np.broadcast_to(np.eye(3), (2, 3, 3)),
                               atol=1e-12)


def test_half_turn_ties_do_not_depend_on_control_point_order():
    """Rank-1 S with a negative entry: every optimum is a half turn, all equally far from
    the identity. The choice must depend on S, not on round-off from the points' order
    (hypothesis found this one: a permutation flipped y and z)."""
    x = np.zeros((2, 3))
    w = np.ones((2, 7))
    w[:, 0] += 1e-6
    p = np.full((7, 3), -18.691427)
    p[0, 0] = 0.0
    q = np.zeros((7, 3))
    q[0, 0], q[4, 0] = 1.0, 7.0
    out, rot = mls.rigid(x, w, p, q, return_transforms=True)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    for seed in range(6):
        perm = np.random.default_rng(seed).permutation(7)
        np.testing.assert_allclose(mls.rigid(x, w[:, perm], p[perm], q[perm]), out, atol=1e-6)


def test_half_turn_ties_are_stable_under_round_off():
    """S = diag(-1, 0, 0) up to 1e-15 noise: the optimal half turns form a circle; the
    pick must not follow the noise (it did: eigh's basis of the tied space)."""
    rng = np.random.default_rng(1)
    s = np.zeros((20, 3, 3))
    s[:, 0, 0] = -1.0
    s += 1e-15 * rng.standard_normal(s.shape)
    r = mls.best_rotation(s)
    np.testing.assert_allclose(r, np.broadcast_to(np.diag([-1.0, 1.0, -1.0]), r.shape), atol=1e-9)


def test_single_control_point_is_a_translation(rng):
    x = rng.normal(size=(100, 3))
    p = np.array([[0.0, 0, 0]])
    q = np.array([[1.0, 2, 3]])
    w = np.ones((100, 1))
    np.testing.assert_allclose(mls.rigid(x, w, p, q), x + q, atol=1e-12)


def test_chunking_does_not_change_results(rng):
    x, w, p = _setup(rng, n=1000)
    q = p + rng.normal(size=p.shape)
    for mode in mls.MODES:
        np.testing.assert_allclose(mls.deform(x, w, p, q, mode=mode, chunk_size=37),
                                   mls.deform(x, w, p, q, mode=mode), atol=1e-12)


def test_control_points_interpolated_with_one_hot_weights(rng):
    p = rng.normal(size=(6, 3))
    q = p + rng.normal(size=p.shape)
    w = np.eye(6) + 1e-12
    np.testing.assert_allclose(mls.rigid(p, w, p, q), q, atol=1e-6)


def test_transform_normals_rotation_and_affine(rng):
    r = np.stack([random_rotation(rng) for _ in range(50)])
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(mls.transform_normals(n, r), np.einsum("nij,nj->ni", r, n),
                               atol=1e-12)
    # Under an affine map the transformed normal stays perpendicular to mapped tangents.
    a = rng.normal(size=(50, 3, 3)) + 3 * np.eye(3)
    tangent = np.cross(n, rng.normal(size=(50, 3)))
    n2 = mls.transform_normals(n, a)
    t2 = np.einsum("nij,nj->ni", a, tangent)
    np.testing.assert_allclose(np.einsum("ni,ni->n", n2, t2), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n2, axis=1), 1.0)


def test_bad_shapes_rejected(rng):
    x, w, p = _setup(rng)
    with pytest.raises(ValueError):
        mls.rigid(x, w[:, :3], p, p)
    with pytest.raises(ValueError):
        mls.rigid(x, w, p, p[:3])
    with pytest.raises(ValueError):
        mls.deform(x, w, p, p, mode="bogus")
    with pytest.raises(ValueError):
        mls.rigid(x, np.zeros_like(w), p, p)


def test_softmax_temperature_limits(rng):
    logits = rng.normal(size=(1000, 8)).astype(np.float32) * 3
    sharp = softmax(logits, 1e-3)
    assert (sharp.max(axis=1) > 0.999).mean() > 0.99
    np.testing.assert_array_equal(sharp.argmax(axis=1), logits.argmax(axis=1))
    smooth = softmax(logits, 1e4)
    np.testing.assert_allclose(smooth, 1 / 8, atol=1e-3)
    np.testing.assert_allclose(softmax(logits, 1.0).sum(axis=1), 1.0, atol=1e-6)


def test_nearly_one_hot_weights_keep_their_rotation(rng):
    """At low temperature one weight is 1 - 1e-30: the rotation must come from the tiny
    weights exactly as the limit says, not from round-off."""
    p = rng.normal(size=(6, 3))
    q = p @ random_rotation(rng).T + rng.normal(size=p.shape) * 0.2
    u = rng.random(6)
    u[2] = 0.0
    for eps in (1e-8, 1e-20, 1e-35):
        w = (u * eps)[None].copy()
        w[0, 2] = 1.0
        _, rot = mls.rigid(p[2:3], w, p, q, return_transforms=True)
        limit = np.einsum("j,ja,jb->ab", u, p - p[2], q - q[2])
        np.testing.assert_allclose(rot[0], mls.best_rotation_svd(limit[None])[0], atol=1e-7)


def test_threads_and_inputs_untouched(rng):
    x, w, p = _setup(rng, n=20000)
    q = p + rng.normal(size=p.shape)
    w32 = w.astype(np.float32)
    w_copy, x_copy = w32.copy(), x.copy()
    one = mls.rigid(x, w32, p, q, threads=1)
    many = mls.rigid(x, w32, p, q, threads=4, chunk_size=1000)
    np.testing.assert_allclose(one, many, atol=1e-12)
    np.testing.assert_array_equal(w32, w_copy)
    np.testing.assert_array_equal(x, x_copy)
    s = rng.normal(size=(1, 3, 3))  # a single matrix: reshapes of it are views
    s_copy = s.copy()
    mls.best_rotation(s)
    np.testing.assert_array_equal(s, s_copy)


@pytest.mark.parametrize("mode", ["rigid", "similarity", "affine"])
def test_point_maps_are_the_full_solves_maps_at_the_points_asked(rng, mode):
    """mls.PointMaps solves only the points asked for (a mesh's normal fallback) and
    gives each the map the full solve with return_transforms gives it."""
    x, w, p = _setup(rng, n=3000)
    q = p + rng.normal(scale=0.3, size=p.shape)
    _, full = mls.deform(x, w, p, q, mode=mode, return_transforms=True)
    maps = mls.PointMaps(x, w, p, q, mode=mode)
    assert len(maps) == len(x)
    index = np.array([2999, 0, 17, 17, 1500])
    np.testing.assert_allclose(maps(index), full[index], rtol=0, atol=1e-12)
    assert maps(np.zeros(0, dtype=np.int64)).shape == (0, 3, 3)
    with pytest.raises(ValueError):
        mls.PointMaps(x, w, p, q, mode="projective")
