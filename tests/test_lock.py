"""The locks (runtime/lock.py). Blend lock (rig format 3, what training writes): each
control point reaches its target exactly at and below the rig's default temperature,
lifts its own weight by no more than its deficit there above it (no needles), nothing
changes beyond the lock radius, malformed locks are refused. Singular lock (format-2
rigs): the same weights as before. Rigs without a lock behave as before."""

import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import rewrite_rig
from neuralmls.cli import main
from neuralmls.runtime import Rig
from neuralmls.runtime.engines import PIECEWISE_MIN_POINTS
from neuralmls.runtime.lock import BlendLock, lock_terms, nearest_distances, self_weights
from neuralmls.runtime.rig import softmax
from neuralmls.runtime.weight_cache import WeightCache
from neuralmls.training.temperature_rule import DEFAULT_CONFIDENCE

ROOT = Path(__file__).resolve().parents[1]
TEMPERATURES = (0.05, 0.5, 1.0, 4.0, 50.0)


@pytest.fixture(scope="module")
def locked_rig(tmp_path_factory, teapot_paths):
    """A short surface-objective training of the teapot (the default objective: a lock)."""
    pytest.importorskip("torch")
    from neuralmls.service import train_rig
    from neuralmls.training import TrainConfig
    out = tmp_path_factory.mktemp("lock") / "t.rig"
    train_rig(teapot_paths[0], teapot_paths[1], out, TrainConfig(max_steps=30))
    return out


def _without_lock(src, dst):
    def drop(m):
        m["defaults"].pop("lock")
        return m
    return rewrite_rig(src, dst, drop)


def _singular(src, dst, fraction=0.05):
    """The rig as a format-2 rig with a singular lock (what training wrote before)."""
    def edit(m):
        cps = np.asarray(m["control_points"]["positions"])
        m["defaults"].pop("lock")
        m["defaults"]["lock_radius"] = list(fraction * nearest_distances(cps))
        m["format_version"] = 2
        return m
    return rewrite_rig(src, dst, edit)


def _probe(rig, n, seed=0):
    """n points: the control points, points inside their locks, and points around them."""
    rng = np.random.default_rng(seed)
    inner = rig.control_points[rng.integers(0, rig.k, n // 2)] + rng.normal(
        0, 1, (n // 2, 3)) * (0.5 * rig.lock_radius.min() / np.sqrt(3))
    lo, hi = rig.control_points.min(axis=0), rig.control_points.max(axis=0)
    outer = rng.uniform(lo, hi, (n - n // 2 - rig.k, 3))
    return np.concatenate([rig.control_points, inner, outer])


def test_surface_rigs_record_a_blend_lock_and_paper_rigs_none(locked_rig, tmp_path, teapot_paths):
    from neuralmls.service import train_rig
    from neuralmls.training import TrainConfig
    from neuralmls.training.trainer import lock_radii
    rig = Rig.load(locked_rig)
    cps = rig.control_points
    d = np.linalg.norm(cps[:, None] - cps[None], axis=2)
    np.fill_diagonal(d, np.inf)
    assert rig.manifest["format_version"] == 3
    assert rig.manifest["defaults"]["lock"]["form"] == "blend"
    assert isinstance(rig.weight_lock, BlendLock)
    np.testing.assert_allclose(rig.lock_radius, 0.5 * d.min(axis=1))
    assert rig.manifest["training"]["lock"] == 0.5
    assert rig.manifest["training"]["target_confidence"] == DEFAULT_CONFIDENCE["surface"]
    assert lock_radii(cps[:1], 0.5).tolist() == [0.0]
    paper = Rig.load(train_rig(teapot_paths[0], teapot_paths[1], tmp_path / "p.rig",
                               TrainConfig(objective="paper", max_steps=5)).path)
    assert "lock" not in paper.manifest["defaults"] and paper.lock_radius is None
    assert paper.weight_lock is None
    assert paper.manifest["training"]["target_confidence"] == 0.99


def test_control_points_are_exact_at_and_below_the_default_temperature(locked_rig):
    rig = Rig.load(locked_rig, cache=False)
    td = rig.default_temperature
    rng = np.random.default_rng(1)
    for t in (0.05, 0.5 * td, td):
        w = rig.weights(rig.control_points, temperature=t)
        np.testing.assert_array_equal(w, np.eye(rig.k, dtype=np.float32))
        targets = rig.control_points + rng.normal(0, 0.05, (rig.k, 3))
        moved = rig.deform(rig.control_points, targets, temperature=t)
        assert np.abs(moved - targets).max() <= 1e-12


def test_above_the_default_temperature_the_lift_is_the_deficit_at_it(locked_rig):
    """Above T_d each control point's own weight is the network's plus exactly its deficit
    at T_d (never more), so the targets are approached smoothly: the error grows with T."""
    rig = Rig.load(locked_rig, cache=False)
    td, lock = rig.default_temperature, rig.weight_lock
    anchors = rig.logits(rig.control_points)
    np.testing.assert_allclose(lock.anchor_logits, anchors, atol=1e-5)
    deficit = 1 - self_weights(anchors, td)
    assert (deficit > 0).all() and (deficit <= 1 - DEFAULT_CONFIDENCE["surface"] + 1e-6).all()
    rng = np.random.default_rng(2)
    targets = rig.control_points + rng.normal(0, 0.05, (rig.k, 3))
    errors = []
    for t in (td * 1.001, 2 * td, 4 * td, 10 * td):
        own = np.diagonal(rig.weights(rig.control_points, temperature=t))
        plain = self_weights(anchors, t)
        np.testing.assert_allclose(own, np.minimum(1.0, plain + deficit), atol=2e-6)
        errors.append(np.abs(rig.deform(rig.control_points, targets, temperature=t)
                             - targets).max())
    assert errors[0] < 1e-3 * np.abs(targets - rig.control_points).max() + 1e-6
    assert all(a < b for a, b in zip(errors[:-1], errors[1:], strict=True))
    # continuous in T at T_d: the strengths are 1 on both sides
    np.testing.assert_allclose(lock.strengths(td * (1 + 1e-9)), 1.0, atol=1e-6)
    assert (lock.strengths(td) == 1).all()


@pytest.mark.parametrize("engine", ["onnxruntime", "piecewise"])
def test_every_engine_and_the_weight_cache_apply_the_lock(locked_rig, tmp_path, engine):
    cache = WeightCache(directory=tmp_path / "cache")
    for attempt in range(2):  # the second load reads the logits from the cache on disk
        rig = Rig.load(locked_rig, cache=cache, engine=engine)
        pts = _probe(rig, PIECEWISE_MIN_POINTS + 100)
        w = rig.weights(pts, temperature=0.5 * rig.default_temperature)
        assert rig.engines.last == (engine if attempt == 0 else None)  # None: from the cache
        assert cache.hits == attempt
        np.testing.assert_array_equal(w[:rig.k], np.eye(rig.k, dtype=np.float32))


def test_nothing_changes_beyond_the_lock_radius_and_inside_it_is_a_convex_blend(locked_rig,
                                                                               tmp_path):
    rig = Rig.load(locked_rig, cache=False)
    plain = Rig.load(_without_lock(locked_rig, tmp_path / "plain.rig"), cache=False)
    pts = _probe(rig, 3000)
    d = np.linalg.norm(pts[:, None] - rig.control_points[None], axis=2)
    outside = (d >= rig.lock_radius[None]).all(axis=1)
    assert outside.sum() > 1000 and (~outside).sum() > 1000
    # no two balls overlap: each point is inside at most one
    assert ((d < rig.lock_radius[None]).sum(axis=1) <= 1).all()
    for t in (0.3, 1.0, 3.0):
        w, w0 = rig.weights(pts, t), plain.weights(pts, t)
        np.testing.assert_array_equal(w[outside], w0[outside])
        inside = np.flatnonzero(~outside)
        i = np.argmin(d[inside] / rig.lock_radius[None], axis=1)
        u = (d[inside, i] / rig.lock_radius[i]) ** 2
        a = rig.weight_lock.strengths(t)[i] * (1 - u) ** 2
        want = (1 - a)[:, None] * w0[inside]
        want[np.arange(len(inside)), i] += a
        np.testing.assert_allclose(w[inside], want, rtol=1e-5, atol=1e-6)
        assert (w >= 0).all()
        np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-5)


def test_format_2_rigs_keep_the_singular_lock(locked_rig, tmp_path):
    """A rig written before (format 2, defaults.lock_radius) gives the singular lock's
    weights, as the runtime computed them before: one-hot at every temperature."""
    old = Rig.load(_singular(locked_rig, tmp_path / "old.rig"), cache=False)
    plain = Rig.load(_without_lock(locked_rig, tmp_path / "plain.rig"), cache=False)
    assert old.weight_lock.form == "singular"
    for t in TEMPERATURES:
        np.testing.assert_array_equal(old.weights(old.control_points, t),
                                      np.eye(old.k, dtype=np.float32))
    pts = _probe(old, 3000)
    d = np.linalg.norm(pts[:, None] - old.control_points[None], axis=2)
    outside = (d >= old.lock_radius[None]).all(axis=1)
    for t in (0.3, 1.0, 3.0):
        w, w0 = old.weights(pts, t), plain.weights(pts, t)
        np.testing.assert_array_equal(w[outside], w0[outside])
        # inside: the network's unnormalised weight times 1 + rho, rho = (r/d - d/r)^2
        inside = np.flatnonzero(~outside & (d > 0).all(axis=1))
        i = np.argmin(d[inside] / old.lock_radius[None], axis=1)
        di, r = d[inside, i], old.lock_radius[i]
        factor = np.ones((len(inside), old.k))
        factor[np.arange(len(inside)), i] = 1 + (r / di - di / r) ** 2
        want = w0[inside] * factor
        np.testing.assert_allclose(w[inside], want / want.sum(axis=1, keepdims=True),
                                   rtol=2e-4, atol=1e-6)


def test_lock_terms_are_zero_at_the_radius_and_one_hot_at_the_centre():
    cps = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    pts = np.array([[0.1, 0, 0], [0.05, 0, 0], [1.0, 0, 0], [0, 0.0999, 0], [0.5, 0, 0]])
    rows, cols, values, exact_rows, exact_cols = lock_terms(pts, cps, np.array([0.1, 0.0]))
    assert exact_rows.tolist() == [] and exact_cols.tolist() == []  # [1, 0, 0]: no lock there
    assert rows.tolist() == [1, 3] and cols.tolist() == [0, 0]
    np.testing.assert_allclose(values[0], np.log1p((2 - 0.5) ** 2), rtol=1e-6)
    rows, cols, values, exact_rows, exact_cols = lock_terms(pts, cps, np.array([0.1, 0.2]))
    assert exact_rows.tolist() == [2] and exact_cols.tolist() == [1]
    logits = np.zeros((len(pts), 2), np.float32)
    w = softmax(logits, 1.0, (rows, cols, values, exact_rows, exact_cols))
    assert w[2].tolist() == [0.0, 1.0] and w[0].tolist() == [0.5, 0.5]


def test_blend_lock_profile_and_strengths_by_hand():
    """Two control points one apart, radius 0.5 each, logits that favour each at itself."""
    cps = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    anchors = np.array([[2.0, 0.0], [0.0, 2.0]])
    lock = BlendLock(cps, [0.5, 0.5], anchors, default_temperature=1.0)
    s1 = 1 / (1 + np.exp(-2.0))
    np.testing.assert_allclose(lock.deficit, 1 - s1)
    assert lock.strengths(0.5).tolist() == [1.0, 1.0]
    s4 = 1 / (1 + np.exp(-0.5))
    np.testing.assert_allclose(lock.strengths(4.0), (1 - s1) / (1 - s4))
    pts = np.array([[0.0, 0, 0], [0.25, 0, 0], [0.5, 0, 0], [0.75, 0, 0], [1.0, 0, 0]])
    w = np.full((5, 2), 0.5, np.float32)
    lock.apply(pts, w, 1.0)
    phi = (1 - 0.25) ** 2  # u = (d / r)² = 0.25 halfway to r
    np.testing.assert_allclose(w, [[1, 0], [0.5 + 0.5 * phi, 0.5 - 0.5 * phi], [0.5, 0.5],
                                   [0.5 - 0.5 * phi, 0.5 + 0.5 * phi], [0, 1]], rtol=1e-6)


@pytest.mark.parametrize("case", [
    "short", "negative", "string", "bool", "huge", "nested", "form", "not-object",
    "overlap", "both", "format-2"])
def test_a_malformed_lock_is_refused_in_one_line(locked_rig, tmp_path, capsys, case):
    def edit(m):
        k = len(m["control_points"]["names"])
        lock = m["defaults"]["lock"]
        radius = {"short": [0.01] * (k - 1), "negative": [0.01] * (k - 1) + [-0.01],
                  "string": ["0.01"] * k, "bool": [True] * k, "huge": [1e300] * k,
                  "nested": [[0.01]] * k, "overlap": [1.01 * r for r in lock["radius"]]}
        if case in radius:
            lock["radius"] = radius[case]
        elif case == "form":
            lock["form"] = "singular"
        elif case == "not-object":
            m["defaults"]["lock"] = [1, 2]
        elif case == "both":
            m["defaults"]["lock_radius"] = [0.0] * k
        else:
            m["format_version"] = 2
        return m
    _refused_in_one_line(rewrite_rig(locked_rig, tmp_path / "bad.rig", edit), capsys,
                         "defaults.lock")


def _refused_in_one_line(bad, capsys, field):
    """inspect refuses the rig with exit 5 and one line naming ``field``."""
    code = main(["inspect", str(bad)])
    out, err = capsys.readouterr()
    assert code == 5
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"neuralmls: error: {bad}: {field}")


@pytest.mark.parametrize("radius", [
    "short", "negative", "string", "bool", "huge", "nested"])
def test_a_malformed_singular_lock_is_refused_in_one_line(locked_rig, tmp_path, capsys, radius):
    def edit(m):
        k = len(m["control_points"]["names"])
        m["defaults"].pop("lock")
        m["defaults"]["lock_radius"] = {
            "short": [0.01] * (k - 1), "negative": [0.01] * (k - 1) + [-0.01],
            "string": ["0.01"] * k, "bool": [True] * k, "huge": [1e300] * k,
            "nested": [[0.01]] * k}[radius]
        return m
    _refused_in_one_line(rewrite_rig(locked_rig, tmp_path / "bad.rig", edit), capsys,
                         "defaults.lock_radius")


def test_rigs_without_a_lock_give_the_plain_softmax(locked_rig, tmp_path):
    plain = Rig.load(_without_lock(locked_rig, tmp_path / "old.rig"), cache=False)
    assert plain.lock_radius is None
    pts = _probe(Rig.load(locked_rig, cache=False), 2000)
    logits = plain.logits(pts)
    for t in (0.1, 1.0, 7.0):
        np.testing.assert_array_equal(plain.weights(pts, t), softmax(logits, t))


def test_the_blender_binding_gets_the_lock(locked_rig):
    sys.path.insert(0, str(ROOT / "blender_addon"))
    try:
        import binding
    finally:
        sys.path.pop(0)
    rig = Rig.load(locked_rig, cache=False)
    pts = _probe(rig, 1500)
    b = binding.Binding(rig, pts)
    for t in (0.5 * rig.default_temperature, 5.0):
        np.testing.assert_array_equal(b.weights(t), rig.weights(pts, t))
    np.testing.assert_array_equal(b.weights(0.5 * rig.default_temperature)[:rig.k],
                                  np.eye(rig.k, dtype=np.float32))
