"""The piecewise weight engine: same logits as onnxruntime, fallbacks, and its ONNX reader."""

import numpy as np
import pytest

from neuralmls.runtime.errors import RigError, UsageError
from neuralmls.runtime.rig_format import read_rig
from neuralmls.runtime import Rig
from neuralmls.runtime.onnx_reader import OnnxReadError, read_graph
from neuralmls.runtime.piecewise import NotPiecewise, PiecewiseMLP, parse_mlp, z_order_boxes

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402


def close(a, b, scale=None):
    scale = max(1.0, float(np.abs(b).max())) if scale is None else scale
    return float(np.abs(a - b).max()) <= 1e-4 * scale


@pytest.fixture(scope="module")
def teapot(teapot_rig):
    manifest, model = read_rig(teapot_rig)
    return manifest, model, Rig(manifest, model, cache=None, engine="onnxruntime")


def test_reader_matches_onnx(teapot):
    _, model, _ = teapot
    nodes, inits = read_graph(model)
    proto = onnx.load_from_string(model)
    assert [n.op_type for n in nodes] == [n.op_type for n in proto.graph.node]
    assert [n.inputs for n in nodes] == [list(n.input) for n in proto.graph.node]
    ref = {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}
    assert set(inits) == set(ref)
    for name, arr in ref.items():
        assert inits[name].shape == arr.shape and np.array_equal(inits[name], arr)
    gemm = [n for n in nodes if n.op_type == "Gemm"]
    assert all(n.attributes == {"transB": 1} for n in gemm)


@pytest.mark.parametrize("cut", [1, 7, 100, -3])
def test_reader_rejects_truncated_bytes(teapot, cut):
    _, model, _ = teapot
    with pytest.raises(OnnxReadError):
        read_graph(model[:cut] if cut > 0 else model[:cut] + b"\xff\xff")


def test_reader_rejects_garbage():
    with pytest.raises(OnnxReadError):
        read_graph(b"\x3a\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01")
    with pytest.raises(OnnxReadError):
        read_graph(b"")  # no graph


@pytest.mark.parametrize("n, leaf", [(10_000, 300), (1, 300), (5, 2), (1000, 1), (4096, 4096)])
def test_z_order_boxes_partition(rng, n, leaf):
    u = rng.normal(size=(n, 3)).astype(np.float32)
    order, rows, starts = z_order_boxes(u, leaf)
    assert np.array_equal(np.sort(order), np.arange(len(u)))
    assert np.array_equal(rows, u[order])
    sizes = np.diff(np.append(starts, len(u)))
    assert sizes.max() <= leaf and sizes.min() > 0 and starts[0] == 0


def test_z_order_boxes_are_compact(rng):
    """Boxes follow space: on a sphere's surface each box spans a small part of it, and
    coincident points (one grid cell) still split into boxes of <= leaf."""
    v = rng.normal(size=(200_000, 3))
    u = (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)
    order, rows, starts = z_order_boxes(u, 512)
    lo = np.minimum.reduceat(rows, starts, axis=0)
    hi = np.maximum.reduceat(rows, starts, axis=0)
    diag = np.linalg.norm(hi - lo, axis=1)
    assert len(starts) < 2 * len(u) / 512
    # a square patch of 512 of the points has a diagonal of ~0.27 (the sphere's is 2)
    assert np.median(diag) < 0.35 and np.quantile(diag, 0.99) < 0.5
    same = np.zeros((1000, 3), dtype=np.float32)
    _, _, starts = z_order_boxes(same, 64)
    assert np.diff(np.append(starts, 1000)).max() <= 64


def test_same_logits_as_onnxruntime_on_assets(teapot, teapot_paths, rng):
    _, model, ort_rig = teapot
    from neuralmls.runtime.formats.obj.document import parse_obj
    pts = parse_obj(teapot_paths[0]).positions
    # dense surface samples (many small boxes) plus points well outside the shape
    lo, hi = pts.min(0), pts.max(0)
    far = rng.uniform(lo - 2 * (hi - lo), hi + 2 * (hi - lo), size=(3000, 3))
    for x in (pts, far, np.concatenate([pts] * 3) + rng.normal(scale=1e-3, size=(3 * len(pts), 3))):
        ref = ort_rig.logits(x)
        for leaf in (32, 256, 2048):
            pw = PiecewiseMLP.from_model(model, leaf=leaf)
            assert close(pw.logits(x), ref)


def test_second_layer_units_are_dropped_or_folded_exactly(teapot, teapot_paths, rng):
    """On a surface, most second-layer units keep one sign over a box: only the others run."""
    _, model, ort_rig = teapot
    from neuralmls.runtime.formats.obj.document import parse_obj
    pts = parse_obj(teapot_paths[0]).positions
    x = np.concatenate([pts] * 32) + rng.normal(scale=1e-3, size=(32 * len(pts), 3))  # dense
    pw = PiecewiseMLP.from_model(model, leaf=256)
    assert close(pw.logits(x), ort_rig.logits(x))
    assert pw.fold and 0 < pw.stats["second_layer_units"] < 0.3 * 1024 * pw.stats["boxes"]


def test_sparse_and_dense_boxes_agree(teapot, rng):
    _, model, ort_rig = teapot
    x = rng.uniform(-0.3, 0.3, size=(6000, 3))
    ref = ort_rig.logits(x)
    sparse = PiecewiseMLP.from_model(model, leaf=64, dense_fraction=1.01)
    dense = PiecewiseMLP.from_model(model, leaf=64, dense_fraction=0.0)
    a, b = sparse.logits(x), dense.logits(x)
    assert sparse.stats["dense_boxes"] == 0 and dense.stats["dense_boxes"] == dense.stats["boxes"]
    assert sparse.stats["crossing_units"] < 0.5 * 1024 * sparse.stats["boxes"]  # work was skipped
    assert close(a, ref) and close(b, ref)


def test_threads_and_spans_do_not_change_results(teapot, rng, monkeypatch):
    _, model, _ = teapot
    x = rng.uniform(-0.4, 0.4, size=(9000, 3))
    pw = PiecewiseMLP.from_model(model, leaf=128)
    one = pw.logits(x, threads=1)
    assert np.array_equal(one, pw.logits(x, threads=2))
    import neuralmls.runtime.piecewise as piecewise
    monkeypatch.setattr(piecewise, "SPAN", 2500)  # several k-d trees, bounded memory
    assert close(pw.logits(x), one, 1.0)
    assert pw.logits(np.zeros((0, 3))).shape == (0, pw.k)


def test_rig_engines(teapot, rng):
    manifest, model, ort_rig = teapot
    auto = Rig(manifest, model, cache=None)
    assert auto.engine == "piecewise" and auto.engine_note == "piecewise"
    x = rng.uniform(-0.4, 0.4, size=(5000, 3))  # above PIECEWISE_MIN_POINTS
    assert close(auto.logits(x), ort_rig.logits(x)) and auto.engines.verified
    assert auto.engine == "piecewise"  # the self-check passed
    w_auto, w_ort = auto.weights(x, 0.3), ort_rig.weights(x, 0.3)
    assert float(np.abs(w_auto - w_ort).max()) < 1e-4
    targets = auto.control_points + rng.normal(scale=0.02, size=auto.control_points.shape)
    d = np.abs(auto.deform(x, targets) - ort_rig.deform(x, targets)).max()
    assert d < 1e-4 * np.ptp(x)
    assert ort_rig.engine == "onnxruntime" and "requested" in ort_rig.engine_note
    with pytest.raises(UsageError, match="unknown engine"):
        Rig(manifest, model, engine="fast")


def test_self_check_failure_falls_back(teapot, rng):
    manifest, model, ort_rig = teapot
    rig = Rig(manifest, model, cache=None)
    mlp = rig.engine_named("piecewise").mlp
    mlp.w1_t = mlp.w1_t * 1.01  # a wrongly read parameter
    x = rng.uniform(-0.4, 0.4, size=(5000, 3))
    assert close(rig.logits(x), ort_rig.logits(x))  # onnxruntime answered
    assert rig.engine == "onnxruntime" and "self-check failed" in rig.engine_note
    strict = Rig(manifest, model, cache=None, engine="piecewise")
    strict_mlp = strict.engine_named("piecewise").mlp
    strict_mlp.b1 = strict_mlp.b1 + 0.5
    with pytest.raises(RigError, match="self-check failed"):
        strict.logits(x[:10])


@pytest.mark.parametrize("shape", ["chair_a", "airplane_a"])
def test_shared_shapes(trained_rig, shape, rng):
    from neuralmls.runtime.formats.obj.document import parse_obj

    from conftest import shape_dir
    manifest, model = read_rig(trained_rig(shape))
    pts = parse_obj(shape_dir(shape) / "model.obj").positions
    pts = np.concatenate([pts, pts + rng.normal(scale=0.01 * np.ptp(pts), size=pts.shape)])
    ref = Rig(manifest, model, cache=None, engine="onnxruntime").logits(pts)
    assert close(Rig(manifest, model, cache=None, engine="piecewise").logits(pts), ref)


def test_fourier_and_quantised_rigs_use_onnxruntime(trained_rig, tmp_path, rng):
    from neuralmls.cli import main
    chair = trained_rig("chair_a")
    q = tmp_path / "q.rig"
    assert main(["quantize", str(chair), "-o", str(q), "-q"]) == 0
    manifest, model = read_rig(q)
    rig = Rig(manifest, model)
    assert rig.engine == "onnxruntime" and "not applicable" in rig.engine_note
    with pytest.raises(RigError, match="piecewise engine cannot evaluate"):
        Rig(manifest, model, engine="piecewise")
    x = rng.uniform(-0.4, 0.4, size=(5000, 3))
    assert rig.weights(x).shape == (5000, rig.k)


def test_fourier_graph_is_not_piecewise(tmp_path):
    pytest.importorskip("torch")
    from neuralmls.training import TrainConfig
    from neuralmls.service import demo_paths, train_rig
    out = tmp_path / "f.rig"
    train_rig(*demo_paths(), out, TrainConfig(fourier_frequencies=8, max_steps=20))
    manifest, model = read_rig(out)
    with pytest.raises(NotPiecewise, match="Mul|Sub|Gemm|normalisation"):
        parse_mlp(model)
    assert Rig(manifest, model).engine == "onnxruntime"


def _mlp_graph(sizes, rng, trans_b=1, extra_attr=None):
    """ONNX graph (points - c) * s -> Gemm/Relu chain -> logits, for hidden sizes ``sizes``."""
    inits = [numpy_helper.from_array(np.array([[0.1, -0.2, 0.3]], np.float32), "c"),
             numpy_helper.from_array(np.array(1.7, np.float32), "s")]
    nodes = [helper.make_node("Sub", ["points", "c"], ["d"]),
             helper.make_node("Mul", ["d", "s"], ["x0"])]
    dims = [3] + list(sizes)
    src = "x0"
    for i in range(len(dims) - 1):
        w = (rng.normal(size=(dims[i + 1], dims[i])) / np.sqrt(dims[i])).astype(np.float32)
        if not trans_b:
            w = w.T.copy()
        inits += [numpy_helper.from_array(w, f"W{i}"),
                  numpy_helper.from_array(rng.normal(size=dims[i + 1]).astype(np.float32) * 0.3,
                                          f"b{i}")]
        last = i == len(dims) - 2
        out = "logits" if last else f"z{i}"
        attrs = {"transB": trans_b, **(extra_attr or {})}
        nodes.append(helper.make_node("Gemm", [src, f"W{i}", f"b{i}"], [out], **attrs))
        if not last:
            nodes.append(helper.make_node("Relu", [out], [f"h{i}"]))
            src = f"h{i}"
    nodes.append(helper.make_node("Softmax", ["logits"], ["weights"], axis=1))
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("points", TensorProto.FLOAT, ["N", 3])],
        [helper.make_tensor_value_info("weights", TensorProto.FLOAT, ["N", dims[-1]]),
         helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", dims[-1]])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


@pytest.mark.parametrize("sizes", [(64, 64, 5), (48, 96, 32, 7)])
def test_other_depths_and_widths(sizes, rng):
    import onnxruntime as ort
    model = _mlp_graph(sizes, rng)
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    x = rng.uniform(-1.5, 1.5, size=(4000, 3)).astype(np.float32)
    ref = session.run(["logits"], {"points": x})[0]
    pw = PiecewiseMLP.from_model(model, leaf=64)
    assert pw.k == sizes[-1]
    assert close(pw.logits(x), ref)


@pytest.mark.parametrize("variant", [{"trans_b": 0}, {"extra_attr": {"alpha": 2.0}}])
def test_unread_gemm_forms_are_refused(variant, rng):
    with pytest.raises(NotPiecewise, match="attributes"):
        parse_mlp(_mlp_graph((16, 16, 3), rng, **variant))
