"""Training follows the paper; the ONNX export matches torch; rigs are verified on load."""


import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from conftest import rewrite_rig, shape_dir
from neuralmls.exporters import OPSET, build_weight_graph, export_rig
from neuralmls.exporters.rig_export import check_parity, parity_points
from neuralmls.runtime import Rig
from neuralmls.runtime import open_asset as load_asset
from neuralmls.training import TrainConfig, train_weightnet

from neuralmls.runtime.control_points import load_control_points
from neuralmls.runtime.errors import RigError
from neuralmls.runtime.rig_format import FORMAT_VERSION, read_rig


@pytest.fixture(scope="module")
def chair():
    folder = shape_dir("chair_a")
    cpf = load_control_points(folder / "control_points.json")
    return folder, cpf, load_asset(folder / "model.obj").points


def test_every_control_point_classified_as_itself(chair):
    _, cpf, rest = chair
    result = train_weightnet(cpf.positions, rest, TrainConfig(objective="paper"))
    with torch.no_grad():
        w = result.model.weights(torch.as_tensor(cpf.positions, dtype=torch.float32)).numpy()
    np.testing.assert_array_equal(w.argmax(axis=1), np.arange(cpf.k))
    assert min(result.confidence) >= 0.99
    assert result.stopped_early and result.steps < 2000
    assert result.loss_curve[0][1] > result.loss_curve[-1][1]


def test_architecture_is_the_papers(chair):
    _, cpf, rest = chair
    model = train_weightnet(cpf.positions, rest, TrainConfig(max_steps=1)).model
    shapes = [tuple(layer.weight.shape) for layer in model.layers]
    assert shapes == [(1024, 3), (1024, 1024), (cpf.k, 1024)]


def test_training_is_deterministic(chair):
    _, cpf, rest = chair
    a = train_weightnet(cpf.positions, rest, TrainConfig(seed=3, max_steps=50))
    b = train_weightnet(cpf.positions, rest, TrainConfig(seed=3, max_steps=50))
    c = train_weightnet(cpf.positions, rest, TrainConfig(seed=4, max_steps=50))
    x = torch.as_tensor(rest[:500], dtype=torch.float32)
    with torch.no_grad():
        wa, wb, wc = (r.model.weights(x).numpy() for r in (a, b, c))
    np.testing.assert_array_equal(wa, wb)
    assert np.abs(wa - wc).max() > 1e-3
    assert build_weight_graph(a.model).SerializeToString() == \
        build_weight_graph(b.model).SerializeToString()


def test_normalisation_is_the_bounding_box(chair):
    _, cpf, rest = chair
    model = train_weightnet(cpf.positions, rest, TrainConfig(max_steps=0)).model
    both = np.vstack([rest, cpf.positions])
    u = model.encode(torch.as_tensor(both, dtype=torch.float32)).numpy()
    assert np.isclose(np.abs(u).max(), 1.0, atol=1e-5)
    np.testing.assert_allclose((u.max(0) + u.min(0)) / 2, 0, atol=1e-5)


def test_graph_checks_and_parity_on_vertices_and_random_points(chair, tmp_path):
    _, cpf, rest = chair
    result = train_weightnet(cpf.positions, rest, TrainConfig(max_steps=300, objective="paper"))
    proto = build_weight_graph(result.model)
    onnx.checker.check_model(proto, full_check=True)
    assert [o.version for o in proto.opset_import] == [OPSET]
    pts = parity_points(rest, cpf.positions)
    assert len(pts) >= len(rest) + 4096
    parity = check_parity(result.model, proto.SerializeToString(), pts, [0.3, 1.0, 5.0])
    assert parity.error <= 1e-5 and parity.max_abs <= 1e-5 and parity.points == len(pts)
    report = export_rig(result, tmp_path / "c.rig", cpf.names, cpf.positions, rest,
                        temperature=0.5)
    assert report.parity_max_abs <= 1e-5
    # dynamic N through the runtime, and asset-space input (normalisation in the graph)
    rig = Rig.load(tmp_path / "c.rig", cache=None)
    for n in (1, 7, 5000):
        x = pts[:n]
        with torch.no_grad():
            ref = result.model.weights(torch.as_tensor(x), 0.5).numpy()
        np.testing.assert_allclose(rig.weights(x, temperature=0.5), ref, atol=1e-5)


def test_fourier_features_option(chair, tmp_path):
    _, cpf, rest = chair
    cfg = TrainConfig(fourier_frequencies=16, fourier_sigma=2.0, max_steps=400,
                      objective="paper")
    result = train_weightnet(cpf.positions, rest, cfg)
    assert result.model.layers[0].weight.shape == (1024, 32)
    report = export_rig(result, tmp_path / "f.rig", cpf.names, cpf.positions, rest)
    assert report.manifest["model"]["encoding"] == {"type": "fourier", "sigma": 2.0,
                                                    "frequencies": 16}
    rig = Rig.load(tmp_path / "f.rig", cache=None)
    w = rig.weights(cpf.positions)
    np.testing.assert_array_equal(w.argmax(axis=1), np.arange(cpf.k))


def test_manifest_is_self_describing(trained_rig):
    manifest, model_bytes = read_rig(trained_rig("chair_a"))
    assert manifest["format_version"] == FORMAT_VERSION
    assert len(manifest["control_points"]["names"]) == 10
    tr = manifest["training"]
    lock = manifest["defaults"].pop("lock")
    assert lock["form"] == "blend" and tr["lock_rule"] and tr["lock"] == 0.5
    assert len(lock["radius"]) == 10 and min(lock["radius"]) > 0
    assert manifest["defaults"] == {"temperature": tr["temperature"], "mode": "rigid"}
    assert tr["objective"] == "surface" and 0.1 <= tr["temperature"] <= 10
    assert tr["lr"] == 3e-4 and len(tr["confidence"]) == 10 and tr["loss_curve"]
    assert manifest["asset"]["vertex_count"] == 922 and len(manifest["asset"]["points_sha256"]) == 64
    assert manifest["model"]["parity_max_abs"] <= 1e-5


def test_tampered_model_bytes_rejected(teapot_rig, tmp_path):
    def flip(b):
        b = bytearray(b)
        b[len(b) // 2] ^= 0x01
        return bytes(b)
    bad = rewrite_rig(teapot_rig, tmp_path / "bad.rig", model=flip)
    with pytest.raises(RigError, match="checksum mismatch"):
        Rig.load(bad)


def test_future_format_version_rejected(teapot_rig, tmp_path):
    bad = rewrite_rig(teapot_rig, tmp_path / "future.rig",
                   manifest=lambda m: {**m, "format_version": FORMAT_VERSION + 1})
    with pytest.raises(RigError, match="newer than this runtime"):
        Rig.load(bad)


def test_truncated_rig_rejected(teapot_rig, tmp_path):
    data = teapot_rig.read_bytes()
    (tmp_path / "cut.rig").write_bytes(data[: len(data) // 3])
    with pytest.raises(RigError):
        Rig.load(tmp_path / "cut.rig")


def test_wrong_signature_rejected(teapot_rig, tmp_path):
    from onnx import TensorProto, helper
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 3])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 3])])
    other = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    other.ir_version = 8
    import hashlib
    raw = other.SerializeToString()
    bad = rewrite_rig(teapot_rig, tmp_path / "sig.rig", model=lambda b: raw,
                   manifest=lambda m: {**m, "model": {**m["model"],
                                                      "sha256": hashlib.sha256(raw).hexdigest()}})
    with pytest.raises(RigError, match="not a graph this project exports"):
        Rig.load(bad)


def test_temperature_limits_on_a_trained_rig(teapot_rig, rng):
    rig = Rig.load(teapot_rig)
    lo, hi = rig.control_points.min(0), rig.control_points.max(0)
    x = rng.uniform(lo, hi, size=(3000, 3))
    sharp = rig.weights(x, temperature=1e-3)
    assert np.median(sharp.max(axis=1)) > 0.999
    smooth = rig.weights(x, temperature=1e4)
    d = np.linalg.norm(x[:, None] - rig.control_points[None], axis=2)
    outside = (d >= rig.lock_radius[None]).all(axis=1)
    assert outside.sum() > 2000
    np.testing.assert_allclose(smooth[outside], 1.0 / rig.k, atol=2e-3)
    # inside a lock its control point is lifted by at most its deficit at the default T
    assert (smooth.max(axis=1) <= 1.0 / rig.k + rig.weight_lock.deficit.max() + 2e-3).all()
    mid = rig.weights(x, temperature=1.0)
    np.testing.assert_allclose(mid.sum(axis=1), 1.0, atol=1e-5)
    assert mid.dtype == np.float32 and mid.shape == (3000, rig.k)
    # sharper at lower temperature, everywhere on average
    assert sharp.max(1).mean() > mid.max(1).mean() > smooth.max(1).mean()


def _large_logit_result(k=52, max_logit=157.0, seed=5):
    """An untrained k-point WeightNet whose last layer is scaled so logits reach
    ``max_logit`` (what a long training on many control points ends with)."""
    rng = np.random.default_rng(seed)
    cps = rng.uniform(-30, 30, (k, 3))
    rest = rng.uniform(-30, 30, (20_000, 3))
    # no lock: the rig's weights at the control points are then the graph's own softmax
    result = train_weightnet(cps, rest, TrainConfig(max_steps=0, lock=0.0))
    with torch.no_grad():
        logits = result.model(torch.as_tensor(parity_points(rest, cps))).numpy()
        f = max_logit / np.abs(logits).max()
        result.model.layers[2].weight.mul_(f)
        result.model.layers[2].bias.mul_(f)
    return result, cps, rest


def test_large_logit_rig_with_52_control_points_exports(tmp_path):
    result, cps, rest = _large_logit_result()
    names = [f"c{i}" for i in range(len(cps))]
    report = export_rig(result, tmp_path / "big.rig", names, cps, rest, temperature=0.5)
    # float32 softmax of logits near 157 moves weights by more than 1e-5 against torch's:
    # the old absolute check refused this rig; the scaled one does not
    assert report.parity_max_abs > 1e-5
    assert report.parity_error <= 1e-5
    manifest = report.manifest["model"]
    assert manifest["parity_error"] == report.parity_error
    rig = Rig.load(tmp_path / "big.rig", cache=None)
    with torch.no_grad():
        ref = result.model.weights(torch.as_tensor(cps, dtype=torch.float32), 0.5).numpy()
    np.testing.assert_allclose(rig.weights(cps, temperature=0.5), ref, atol=1e-4)


def test_parity_check_evaluates_a_bounded_number_of_points():
    from neuralmls.exporters.rig_export import PARITY_ASSET_POINTS, PARITY_RANDOM_POINTS
    rng = np.random.default_rng(0)
    rest = rng.normal(size=(400_000, 3))
    cps = rest[:52]
    pts = parity_points(rest, cps)
    assert len(pts) == PARITY_ASSET_POINTS + 52 + PARITY_RANDOM_POINTS <= 20_000
    # the probes still cover the whole asset's box, grown by 25 %
    assert (pts.min(0) < rest.min(0)).all() and (pts.max(0) > rest.max(0)).all()
    small = parity_points(rest[:500], cps)
    assert len(small) == 500 + 52 + PARITY_RANDOM_POINTS


def _perturbed(build, layer):
    """build_weight_graph, then one weight of ``layer`` moved by 0.01 (the hidden unit
    with the largest activation, so the change reaches the logits)."""
    from onnx import numpy_helper

    def wrong(model, **kw):
        proto = build(model, **kw)
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(model.center)[None] + np.zeros((1, 3)),
                                dtype=torch.float32)
            h = torch.relu(model.layers[0](model.encode(x)))
            if layer == "W2":
                h = torch.relu(model.layers[1](h))
        unit = int(h.numpy()[0].argmax())
        for init in proto.graph.initializer:
            if init.name == layer:
                a = numpy_helper.to_array(init).copy()
                a[0, unit] += 0.01
                init.CopyFrom(numpy_helper.from_array(a, layer))
        return proto
    return wrong


@pytest.mark.parametrize("layer", ["W1", "W2"])
def test_one_perturbed_weight_in_the_graph_is_rejected(layer, tmp_path, capsys, monkeypatch,
                                                       teapot_paths):
    from conftest import tree_hashes

    from neuralmls.cli import main
    from neuralmls.exporters import rig_export
    monkeypatch.setattr(rig_export, "build_weight_graph",
                        _perturbed(rig_export.build_weight_graph, layer))
    before = tree_hashes(tmp_path)
    code = main(["train", str(teapot_paths[0]), "-c", str(teapot_paths[1]),
                 "-o", str(tmp_path / "t.rig"), "--steps", "20", "--quiet"])
    out, err = capsys.readouterr()
    assert code == 7, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("neuralmls: error: ")
    assert "disagrees with torch" in lines[0] and "rig not written" in lines[0]
    assert tree_hashes(tmp_path) == before and not (tmp_path / "t.rig").exists()


@pytest.mark.parametrize("threads", [0, 3])
def test_training_runs_on_one_thread_unless_asked_and_restores_torch(threads, monkeypatch,
                                                                     tmp_path, teapot_paths):
    """Busy-waiting OpenMP threads made a 52-point training 8-10x slower on a shared
    2-core machine: the optimisation uses one thread by default, and torch's own setting
    is left as it was."""
    from neuralmls import training
    from neuralmls.service import train_rig
    seen = []
    real = training.train_weightnet

    def recording(*args, **kw):
        seen.append(torch.get_num_threads())
        return real(*args, **kw)
    monkeypatch.setattr(training, "train_weightnet", recording)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        train_rig(teapot_paths[0], teapot_paths[1], tmp_path / "t.rig",
                  TrainConfig(max_steps=5, threads=threads))
        assert seen == [threads or 1]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


# ------------------------------------------------- the temperature rule, said (issue 26)
def _train_line(capsys, tmp_path, teapot_paths, *extra):
    import json as _json

    from neuralmls.cli import main
    out_rig = tmp_path / f"t{len(list(tmp_path.iterdir()))}.rig"
    code = main(["train", str(teapot_paths[0]), "-c", str(teapot_paths[1]), "-o", str(out_rig),
                 *extra])
    out, err = capsys.readouterr()
    assert code == 0, err
    line, = [ln for ln in out.splitlines() if ln.startswith("trained ")]
    return line, Rig.load(out_rig).manifest["training"], _json


def _min_confidence(line):
    import re
    return float(re.search(r"min confidence ([0-9.]+) at T = ", line).group(1))


def test_train_summary_says_which_temperature_rule_applied(capsys, tmp_path, teapot_paths):
    """The summary names the rule and what it chose; the min confidence it prints is the
    one at that temperature, never below the rule's without saying why."""
    from neuralmls.training import DEFAULT_CONFIDENCE
    c = DEFAULT_CONFIDENCE["surface"]
    line, record, _ = _train_line(capsys, tmp_path, teapot_paths, "--steps", "20")
    t = record["temperature"]
    assert (f"temperature {t:g} (rule: largest T in [0.1, 10] with self-weight >= {c:g}; "
            f"min confidence ") in line and f" at T = {t:g})" in line
    assert _min_confidence(line) >= c and record["default_min_confidence"] >= c
    assert record["temperature_rule"] == f"largest T in [0.1, 10] with self-weight >= {c:g}"
    assert record["temperature_rule_met"] is True and record["temperature_given"] is False

    line, record, _ = _train_line(capsys, tmp_path, teapot_paths, "--steps", "20", "-t", "1")
    assert "temperature 1 (given with -t; min confidence " in line and record["temperature_given"]

    line, record, _ = _train_line(capsys, tmp_path, teapot_paths, "--steps", "0")
    assert _min_confidence(line) < c and record["temperature_rule_met"] is False
    assert (f"temperature 0.1 (rule: largest T in [0.1, 10] with self-weight >= {c:g}: not met "
            "even at T = 0.1, the lowest allowed") in line

    line, record, _ = _train_line(capsys, tmp_path, teapot_paths, "--objective", "paper",
                                  "--steps", "3")
    assert _min_confidence(line) < 0.99 and "0.99 not reached in 3 steps" in line


def test_confidence_default_is_one_number_in_one_place(capsys):
    """DEFAULT_CONFIDENCE is what TrainConfig uses, what train --help says and what the
    docs say (docs/cli.md's synopsis, docs/how-it-works.md; no other number next to
    --confidence in README or any page of docs/)."""
    import re

    from conftest import ROOT
    from neuralmls.cli import main
    from neuralmls.training import DEFAULT_CONFIDENCE
    from neuralmls.training.temperature_rule import defaults_text
    for objective, value in DEFAULT_CONFIDENCE.items():
        assert TrainConfig(objective=objective).target_confidence == value
    assert main(["train", "--help"]) == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert defaults_text() in help_text
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    text = "\n".join(p.read_text() for p in pages)
    flat = " ".join(text.split())
    assert defaults_text() in " ".join(ROOT.joinpath("docs", "how-it-works.md").read_text().split())
    assert "[--confidence C]" in ROOT.joinpath("docs", "cli.md").read_text()
    for match in re.finditer(r"(?<!min )confidence\W{0,6}(0\.\d+)", flat):  # a stale copy
        assert float(match.group(1)) in DEFAULT_CONFIDENCE.values(), match.group(0)
    assert not re.search(r"--confidence \d", text)


# ------------------------------------------- control points far from the surface (issue 26)
def _surface_ratio(asset_path, cp_path):
    from neuralmls.service import load_surface
    from neuralmls.training.surface import surface_distances
    asset, cpf = load_surface(asset_path), load_control_points(cp_path)
    diagonal = np.linalg.norm(np.ptp(asset.points, axis=0))
    ratio = surface_distances(cpf.positions, asset.points, asset.triangles()) / diagonal
    return asset, cpf, ratio


def test_no_shared_shape_has_control_points_far_from_its_surface(teapot_paths):
    """The threshold is calibrated on real placements: every shared shape (and the shared
    USD teapot and sedan) stays under half of it (measured max 4.2 %, shapenet_chair_2)."""
    from conftest import ROOT, SHAPES, USD
    from neuralmls.service import FAR_FROM_SURFACE, far_control_points
    cases = [(d / "model.obj", d / "control_points.json") for d in sorted(SHAPES.iterdir())
             if (d / "control_points.json").exists()]
    if not cases:
        pytest.skip(f"shared shapes not found at {SHAPES}")
    cases += [tuple(teapot_paths), (USD / "teapot" / "Teapot.usd", teapot_paths[1]),
              (USD / "mini_car_kit/assets/vehicles/sedan/asset/sedanFullAsset.usda",
               ROOT / "tests/data/sedan_control_points.json")]
    worst = 0.0
    for asset_path, cp_path in cases:
        if not asset_path.exists():
            continue
        asset, cpf, ratio = _surface_ratio(asset_path, cp_path)
        assert far_control_points(cpf.names, cpf.positions, asset.points, asset.triangles()) == []
        worst = max(worst, float(ratio.max()))
    assert 0.03 < worst < FAR_FROM_SURFACE / 2


def test_control_points_in_another_unit_warn(teapot_paths):
    from neuralmls.service import far_control_points, load_surface
    asset, cpf = load_surface(teapot_paths[0]), load_control_points(teapot_paths[1])
    assert far_control_points(cpf.names, cpf.positions, asset.points, asset.triangles()) == []
    warning, = far_control_points(cpf.names, cpf.positions * 100, asset.points,
                                  asset.triangles())  # centimetres on a metre asset
    assert warning.startswith(f"{len(cpf.names)} control point(s) lie far from the asset's "
                              "surface (more than 10% of its bounding-box diagonal: ")
    assert ", ".join(f"'{n}'" for n in sorted(cpf.names)) in warning
