"""Property-based tests (hypothesis) of the solvers and weights, and short fuzz runs of the
JSON and OBJ readers: they either parse or raise their documented error, nothing else."""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from neuralmls.runtime.control_points import parse_control_points
from neuralmls.runtime.errors import AssetError, ControlPointError
from neuralmls.runtime import mls
from neuralmls.runtime.formats.obj.document import parse_obj

# derandomize: CI runs exactly the examples that were run here (no flaky new seeds).
FAST = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
coord = st.floats(-100, 100, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def mls_problem(draw):
    k = draw(st.integers(1, 9))
    n = draw(st.integers(1, 40))
    p = draw(arrays(np.float64, (k, 3), elements=coord))
    q = draw(arrays(np.float64, (k, 3), elements=coord))
    x = draw(arrays(np.float64, (n, 3), elements=coord))
    w = draw(arrays(np.float64, (n, k), elements=st.floats(0, 1e3, allow_nan=False, width=64)))
    w[:, 0] += 1e-6  # a positive total at every point
    return x, w, p, q


@FAST
@given(mls_problem(), st.sampled_from(mls.MODES))
def test_solvers_finite_deterministic_and_order_invariant(solver, problem, mode):
    x, w, p, q = problem
    out, maps = mls.deform(x, w, p, q, mode=mode, return_transforms=True)
    assert np.isfinite(out).all() and np.isfinite(maps).all()
    again = mls.deform(x, w, p, q, mode=mode)
    np.testing.assert_array_equal(out, again)
    perm = np.random.default_rng(0).permutation(len(p))
    permuted = mls.deform(x, w[:, perm], p[perm], q[perm], mode=mode)
    scale = 1.0 + np.abs(np.vstack([x, p, q])).max()
    # Order invariance wherever the problem is well posed: the weighted control points
    # must span enough dimensions for the mode (an ill-posed affine fit, e.g. all weight
    # on collinear points, has no unique answer for round-off to agree on).
    wn = w / w.sum(axis=1, keepdims=True)
    centred = p[None] - (wn @ p)[:, None]
    second = np.einsum("nk,nki,nkj->nij", wn, centred, centred)
    eig = np.linalg.eigvalsh(second)
    posed = eig[:, 0] > 1e-6 * (eig[:, -1] + 1e-300) if mode == "affine" else \
        np.ones(len(x), bool)
    np.testing.assert_allclose(permuted[posed], out[posed], atol=1e-5 * scale)
    if mode == "rigid":
        np.testing.assert_allclose(np.linalg.det(maps), 1.0, atol=1e-8)


@FAST
@given(arrays(np.float64, (50, 3, 3),
              elements=st.floats(-1e6, 1e6, allow_nan=False, width=64)))
def test_best_rotation_is_a_rotation_and_optimal(s):
    r = mls.best_rotation(s)
    assert np.isfinite(r).all()
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-8)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-8)
    ref = mls.best_rotation_svd(s)
    score, best = np.einsum("nij,nji->n", r, s), np.einsum("nij,nji->n", ref, s)
    norm = np.linalg.norm(s, axis=(1, 2))
    assert np.all(score >= best - 1e-9 * (norm + 1))


@pytest.fixture(scope="module")
def rig(teapot_rig):
    from neuralmls.runtime import Rig
    return Rig.load(teapot_rig, cache=None)


@settings(max_examples=30, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(arrays(np.float64, st.tuples(st.integers(1, 30), st.just(3)),
              elements=st.floats(-5, 5, allow_nan=False, width=64)),
       st.floats(0.01, 100))
def test_weights_finite_normalised_and_pointwise(rig, x, t):
    w = rig.weights(x, temperature=t)
    assert w.shape == (len(x), rig.k) and np.isfinite(w).all() and (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-5)
    perm = np.random.default_rng(1).permutation(len(x))
    np.testing.assert_allclose(rig.weights(x[perm], temperature=t), w[perm], atol=1e-6)
    np.testing.assert_array_equal(rig.weights(x, temperature=t), w)


json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=False, allow_infinity=False) | st.integers()
    | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(
        st.sampled_from(["name", "position", "control_points", "deformations", "offsets",
                         "targets", "asset", "x"]), children, max_size=4),
    max_leaves=20)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(json_values)
def test_fuzz_control_point_json(data):
    try:
        cpf = parse_control_points(data, path="fuzz.json")
    except ControlPointError as exc:
        assert str(exc).startswith("fuzz.json") and "\n" not in str(exc)
    else:
        assert cpf.k >= 1 and np.isfinite(cpf.positions).all()


obj_line = st.one_of(
    st.builds(lambda a, b, c: f"v {a} {b} {c}", coord, coord, coord),
    st.builds(lambda a, b, c: f"vn {a} {b} {c}", coord, coord, coord),
    st.builds(lambda a, b: f"vt {a} {b}", coord, coord),
    st.builds(lambda xs: "f " + " ".join(xs),
              st.lists(st.sampled_from(["1", "2", "3", "-1", "0", "9", "1/1", "2//1", "1/1/1",
                                        "x", "3/", "/"]), max_size=5)),
    st.sampled_from(["# c", "g grp", "usemtl m", "mtllib m.mtl", "s 1", "o obj", "", "v", "v 1",
                     "f", "l 1 2", "v nan 0 0", "v 1e309 0 0"]),
    st.text(max_size=12),
)


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(obj_line, max_size=12), st.sampled_from(["\n", "\r\n"]))
def test_fuzz_obj_reader(tmp_path, lines, newline):
    path = tmp_path / "fuzz.obj"
    path.write_bytes(newline.join(lines).encode("utf-8", errors="replace"))
    try:
        doc = parse_obj(path)
    except AssetError as exc:
        assert str(exc).startswith(str(path)) and "\n" not in str(exc)
    else:
        assert len(doc.positions) >= 1 and np.isfinite(doc.positions).all()
        text = doc.render(doc.positions)
        original = path.read_bytes().decode("utf-8")
        keep = [i for i in range(len(doc.lines)) if i not in set(doc.v_line) | set(doc.vn_line)]
        rendered = text.split("\n")
        assert [rendered[i] for i in keep] == [original.split("\n")[i] for i in keep]
        (tmp_path / "again.obj").write_text(text, newline="")
        np.testing.assert_allclose(parse_obj(tmp_path / "again.obj").positions, doc.positions,
                                   rtol=1e-8, atol=1e-12)


@settings(max_examples=100, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300))
def test_fuzz_obj_reader_bytes(tmp_path, raw):
    path = tmp_path / "bytes.obj"
    path.write_bytes(raw)
    try:
        parse_obj(path)
    except AssetError:
        pass


def test_json_file_reader_rejects_constants(tmp_path):
    from neuralmls.runtime.control_points import load_control_points
    for text in ('{"control_points": [{"name": "a", "position": [Infinity, 0, 0]}]}',
                 '{"control_points": [{"name": "a", "position": [-Infinity, 0, 0]}]}'):
        (tmp_path / "c.json").write_text(text)
        with pytest.raises(ControlPointError, match="non-finite"):
            load_control_points(tmp_path / "c.json")
    assert json.loads("[1]") == [1]


@st.composite
def relu_mlp(draw):
    """A random ReLU MLP 3 -> h0 -> h1 -> k (float32), its normalisation, and points."""
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    h0, h1, k = draw(st.integers(1, 48)), draw(st.integers(1, 48)), draw(st.integers(1, 6))
    layers = []
    for d_in, d_out in ((3, h0), (h0, h1), (h1, k)):
        layers.append(((rng.normal(size=(d_out, d_in)) / np.sqrt(d_in)).astype(np.float32),
                       (rng.normal(size=d_out) * draw(st.sampled_from([0.0, 0.3, 2.0])))
                       .astype(np.float32)))
    n = draw(st.integers(1, 3000))
    spread = draw(st.sampled_from([0.0, 1e-3, 1.0, 30.0]))
    x = rng.normal(size=(n, 3)) * spread + rng.normal(size=3)
    if draw(st.booleans()):
        x[: n // 2] = x[0]  # repeated points
    return rng.normal(size=3).astype(np.float32), np.float32(rng.uniform(0.2, 3)), layers, x


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(relu_mlp(), st.sampled_from([8, 64, 2048]))
def test_piecewise_engine_equals_the_dense_network(mlp, leaf):
    from neuralmls.runtime.piecewise import PiecewiseMLP
    center, inv_scale, layers, x = mlp
    pw = PiecewiseMLP(center, inv_scale, layers, leaf=leaf)
    h = (x.astype(np.float32) - center) * inv_scale  # the graph's own float32 rounding
    h = h.astype(np.float64)
    for i, (w, b) in enumerate(layers):
        h = h @ w.T.astype(np.float64) + b
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    got = pw.logits(x)
    scale = 1.0 + np.abs(h).max()
    assert got.shape == h.shape and np.abs(got - h).max() <= 1e-4 * scale
