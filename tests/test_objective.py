"""The surface objective: samples, graph distances, loss terms, determinism, rig record."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from neuralmls.training import TrainConfig, train_weightnet
from neuralmls.training.surface import (
    graph_distances,
    knn_graph,
    sample_surface,
    target_weights,
)
from neuralmls.training.trainer import SurfaceTerms

SMALL = dict(hidden=64, samples=256, batch=64)


def _box():
    """An open box surface (5 faces of the unit cube) as points + triangles."""
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4)]
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, np.array(tris, dtype=np.int64)


def test_samples_are_area_weighted_and_on_the_triangles():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 2, 0]], float)
    tris = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 3
    s = sample_surface(v, tris, count=7000, seed=1)
    assert s.shape == (7000, 3) and np.all(s[:, 2] == 0)
    big = s[:, 0] >= 10
    assert abs(big.mean() - 3 / 3.5) < 0.02
    small = s[~big]
    assert np.all(small[:, 0] + small[:, 1] <= 1 + 1e-9) and np.all(small >= -1e-12)


def test_point_clouds_give_their_own_points():
    pts = np.random.default_rng(0).normal(size=(5000, 3))
    s = sample_surface(pts, None, count=300, seed=0)
    assert s.shape == (300, 3)
    assert {tuple(p) for p in s} <= {tuple(p) for p in pts}
    np.testing.assert_array_equal(sample_surface(pts[:10], np.zeros((0, 3), int), 300), pts[:10])


def test_graph_distance_goes_around_a_gap_not_across_it():
    # a U: two long arms 0.2 apart joined at the bottom; a straight edge across the gap is
    # longer than the sample spacing, so the graph path runs down one arm and up the other
    t = np.linspace(0, 1, 101)
    left = np.stack([np.zeros_like(t), t, np.zeros_like(t)], 1)
    right = left + [0.2, 0, 0]
    bottom = np.stack([np.linspace(0, 0.2, 21)[1:-1], np.zeros(19), np.zeros(19)], 1)
    pts = torch.as_tensor(np.vstack([left, bottom, right]), dtype=torch.float32)
    index, length = knn_graph(pts, neighbours=2)
    d = graph_distances(pts, index, length, torch.tensor([[0.0, 1.0, 0.0]]), seeds=1)
    tip_right = len(pts) - 1  # (0.2, 1, 0)
    assert float(d[tip_right, 0]) == pytest.approx(2.2, rel=0.02)
    w = target_weights(torch.cdist(pts, torch.tensor([[0.0, 1.0, 0], [0.2, 1.0, 0]])), 0.01)
    np.testing.assert_allclose(w.sum(dim=1).numpy(), 1.0, rtol=1e-6)


def test_exponential_targets_are_a_softmax_of_the_graph_distance():
    """kernel="exponential": w_i ∝ exp(-d_i / h), rows summing to 1, so the log-ratio of two
    control points' targets is linear in their distance difference (the logits the network
    fits); the inverse-distance kernel stays the default."""
    d = torch.tensor([[0.0, 1.0, 3.0], [2.0, 2.0, 0.5], [10.0, 0.0, 10.0]])
    w = target_weights(d, 0.5, kernel="exponential")
    np.testing.assert_allclose(w.sum(dim=1).numpy(), 1.0, rtol=1e-6)
    np.testing.assert_allclose(torch.log(w[:, 0] / w[:, 1]).numpy(),
                               ((d[:, 1] - d[:, 0]) / 0.5).numpy(), rtol=1e-5, atol=1e-5)
    inverse = target_weights(d, 0.5)
    expected = 1.0 / (d ** 2 + 0.25)
    torch.testing.assert_close(inverse, expected / expected.sum(dim=1, keepdim=True))
    with pytest.raises(ValueError, match="kernel"):
        target_weights(d, 0.5, kernel="gaussian")


def test_the_kernel_setting_chooses_the_fitted_targets():
    v, tris = _box()
    cps = np.array([[0, 0, 0], [1, 1, 1], [1, 0, 0.5]], dtype=np.float64)
    assert TrainConfig().kernel == "inverse"
    cfg = TrainConfig(seed=0, kernel="exponential", **SMALL)
    terms = SurfaceTerms(cps, v, tris, cfg, scale=0.5)
    dist = graph_distances(terms.samples, terms.index, terms.length,
                           torch.as_tensor(cps, dtype=torch.float32))
    torch.testing.assert_close(terms.target, torch.softmax(-dist / (0.3 * 0.5), dim=1))
    inverse = SurfaceTerms(cps, v, tris, TrainConfig(seed=0, **SMALL), scale=0.5).target
    expected = 1.0 / (dist ** 2 + 0.15 ** 2)
    torch.testing.assert_close(inverse, expected / expected.sum(dim=1, keepdim=True))


def test_an_unknown_target_kernel_is_a_usage_error():
    from neuralmls.training import ConfigError
    with pytest.raises(ConfigError, match="kernel"):
        TrainConfig(kernel="gaussian").validate()


def test_islands_of_the_graph_count_as_far():
    pts = torch.tensor([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5, 0, 0], [5.1, 0, 0]])
    index, length = knn_graph(pts, neighbours=1)
    d = graph_distances(pts, index, length, torch.tensor([[0.0, 0, 0]]), seeds=1)
    assert torch.isfinite(d).all()
    assert float(d[3, 0]) > 5.0 and float(d[3, 0]) > float(d[2, 0])


def test_the_fit_term_falls_during_training():
    v, tris = _box()
    cps = np.array([[0, 0, 0], [1, 1, 1], [1, 0, 0.5]], dtype=np.float64)
    cfg = TrainConfig(seed=0, max_steps=0, **SMALL)
    terms = SurfaceTerms(cps, v, tris, cfg)
    rows = torch.arange(len(terms.samples))
    untrained = train_weightnet(cps, v, cfg, triangles=tris).model
    trained = train_weightnet(cps, v, TrainConfig(seed=0, max_steps=150, **SMALL),
                              triangles=tris).model
    with torch.no_grad():
        before = float(terms.loss(untrained, rows, cfg))
        after = float(terms.loss(trained, rows, cfg))
    assert after < 0.5 * before


def test_one_forward_pass_gives_the_control_point_and_surface_terms():
    """The training step's loss: cross-entropy at the control points plus the surface
    terms, all from one batch through the network."""
    v, tris = _box()
    cps = np.array([[0, 0, 0], [1, 1, 1], [1, 0, 0.5]], dtype=np.float64)
    for smooth in (0.0, 2.0):
        cfg = TrainConfig(seed=0, smooth_weight=smooth, **SMALL)
        terms = SurfaceTerms(cps, v, tris, cfg)
        model = train_weightnet(cps, v, TrainConfig(seed=0, max_steps=5, **SMALL),
                                triangles=tris).model
        x = torch.as_tensor(cps, dtype=torch.float32)
        rows = torch.arange(0, len(terms.samples), 3)
        with torch.no_grad():
            both = float(terms.loss(model, rows, cfg, control_points=x))
            ce = float(torch.nn.functional.cross_entropy(model(x), torch.arange(3)))
            alone = float(terms.loss(model, rows, cfg))
        assert both == pytest.approx(ce + alone, rel=1e-5)


def test_the_smoothness_term_falls_when_it_is_trained():
    v, tris = _box()
    cps = np.array([[0, 0, 0], [1, 1, 1]], dtype=np.float64)
    measure = TrainConfig(seed=0, fit_weight=0.0, smooth_weight=1.0, **SMALL)
    terms = SurfaceTerms(cps, v, tris, measure)
    rows = torch.arange(len(terms.samples))
    energy = {}
    for weight in (0.0, 30.0):
        cfg = TrainConfig(seed=0, max_steps=100, fit_weight=0.0, smooth_weight=weight, **SMALL)
        model = train_weightnet(cps, v, cfg, triangles=tris).model
        with torch.no_grad():
            energy[weight] = float(terms.loss(model, rows, measure))
    assert energy[30.0] < 0.8 * energy[0.0]


@pytest.mark.parametrize("k", [1, 2])
def test_one_and_two_control_points_train(k):
    v, tris = _box()
    cps = np.array([[0, 0, 0], [1, 1, 1]], dtype=np.float64)[:k]
    result = train_weightnet(cps, v, TrainConfig(seed=0, max_steps=30, **SMALL), triangles=tris)
    assert result.steps == 30 and np.isfinite(result.final_loss)
    with torch.no_grad():
        w = result.model.weights(torch.as_tensor(v, dtype=torch.float32)).numpy()
    assert w.shape == (8, k) and np.isfinite(w).all()
    if k == 2:
        assert w[0, 0] > 0.5 and w[7, 1] > 0.5


def test_a_point_cloud_trains_on_its_points():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(400, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)  # a sphere of points
    cps = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0]])
    result = train_weightnet(cps, pts, TrainConfig(seed=0, max_steps=300, **SMALL))
    with torch.no_grad():
        w = result.model.weights(torch.as_tensor(pts, dtype=torch.float32)).numpy()
    nearest = np.linalg.norm(pts[:, None] - cps[None], axis=2).argmin(axis=1)
    assert (w.argmax(axis=1) == nearest).mean() > 0.9


def test_surface_training_is_deterministic_per_seed():
    v, tris = _box()
    cps = np.array([[0, 0, 0], [1, 1, 1], [1, 0, 0.5]], dtype=np.float64)
    runs = [train_weightnet(cps, v, TrainConfig(seed=s, max_steps=20, **SMALL), triangles=tris)
            for s in (5, 5, 6)]
    x = torch.as_tensor(sample_surface(v, tris, 500, seed=9), dtype=torch.float32)
    with torch.no_grad():
        wa, wb, wc = (r.model.weights(x).numpy() for r in runs)
    np.testing.assert_array_equal(wa, wb)
    assert np.abs(wa - wc).max() > 1e-4


def test_paper_objective_is_the_control_point_cross_entropy():
    """--objective paper: the same seeded model as a plain CE loop that stops at 0.99."""
    v, _ = _box()
    cps = np.array([[0, 0, 0], [1, 1, 1], [1, 0, 0.5]], dtype=np.float64)
    result = train_weightnet(cps, v, TrainConfig(seed=2, objective="paper", hidden=64))
    assert result.stopped_early and min(result.confidence) >= 0.99
    assert result.config.max_steps == 2000

    from neuralmls.training import WeightNet, bbox_normalization
    torch.manual_seed(2)
    center, scale = bbox_normalization(np.vstack([v, cps]))
    model = WeightNet(3, center, scale, hidden=64, generator=torch.Generator().manual_seed(2))
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)
    x, labels = torch.as_tensor(cps, dtype=torch.float32), torch.arange(3)
    steps = 0
    while float(torch.softmax(model(x), 1).diagonal().min().detach()) < 0.99:
        loss = torch.nn.functional.cross_entropy(model(x), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps += 1
    assert result.steps == steps
    for a, b in zip(result.model.state_dict().values(), model.state_dict().values(),
                    strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_unknown_objective_is_a_usage_error():
    from neuralmls.training import ConfigError
    with pytest.raises(ConfigError, match="objective"):
        TrainConfig(objective="geodesic").validate()


def test_a_surface_rig_loads_and_records_its_objective(tmp_path, teapot_paths):
    from neuralmls.service import train_rig
    from neuralmls.runtime import Rig
    from neuralmls.runtime import open_asset as load_asset
    report = train_rig(teapot_paths[0], teapot_paths[1], tmp_path / "t.rig",
                       TrainConfig(max_steps=20))
    rig = Rig.load(report.path)
    record = rig.manifest["training"]
    assert record["objective"] == "surface"
    assert {"samples", "batch", "neighbours", "fit_weight", "smooth_weight"} <= set(record)
    assert record["kernel"] == "inverse" and record["softening"] == 0.3
    assert record["steps"] == 20
    assert rig.default_temperature == record["temperature"]
    from neuralmls.runtime.rig_format import manifest_summary
    assert "surface objective, 20 steps" in manifest_summary(rig.manifest)
    pts = load_asset(teapot_paths[0]).points
    w = rig.weights(pts, temperature=rig.default_temperature)
    assert w.shape == (len(pts), rig.k)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=1e-5)


def test_usd_stage_triangles_index_the_stage_points(tmp_path):
    """Every mesh of a stage gives its triangles, offset into the concatenated points, so
    area samples lie on the geometry (wrong offsets would join unrelated prims)."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from neuralmls.runtime.formats.usd import load_stage_points
    from neuralmls.runtime.formats.usd.stage import stage_triangles
    path = tmp_path / "two.usda"
    stage = Usd.Stage.CreateNew(str(path))
    quad = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    for name, shift, points, counts in (("a", 0.0, quad, [4]), ("b", 100.0, quad[:3], [3])):
        UsdGeom.Xform.Define(stage, f"/{name}").AddTranslateOp().Set((shift, 0, 0))
        mesh = UsdGeom.Mesh.Define(stage, f"/{name}/m")
        mesh.CreatePointsAttr(points)
        mesh.CreateFaceVertexCountsAttr(counts)
        mesh.CreateFaceVertexIndicesAttr(list(range(len(points))))
    UsdGeom.Points.Define(stage, "/cloud").CreatePointsAttr([(50, 50, 50)])
    stage.Save()
    geo = load_stage_points(path)
    tris = stage_triangles(geo)
    assert len(geo.points) == 8 and tris.shape == (3, 3)
    assert tris[:2].max() < 4 and sorted(tris[2]) == [4, 5, 6]
    s = sample_surface(geo.points, tris, count=2000, seed=0)
    nearest = np.linalg.norm(s[:, None] - geo.points[None], axis=2).min(axis=1)
    assert nearest.max() < 1.5  # on a unit square or triangle, never between prims
