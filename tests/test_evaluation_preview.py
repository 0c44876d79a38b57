"""Paper metrics, baselines and headless pictures."""

import json

import numpy as np
import pytest

from neuralmls.cli import main

from conftest import shape_dir

igl = pytest.importorskip("igl")


def _sphere(n=20):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(m.vertices, float), np.asarray(m.faces)


def test_curvature_of_a_sphere_and_rigid_invariance():
    from neuralmls.evaluation import curvature_and_laplacian, distortion
    v, f = _sphere()
    h, lap = curvature_and_laplacian(v * 2.0, f)
    np.testing.assert_allclose(np.nanmedian(h), 0.5, rtol=0.02)  # H = 1/r
    rot = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    dh, dl, undefined = distortion(v, v @ rot.T + 3.0, f)
    assert dh < 1e-9 and dl < 1e-9 and undefined == 0
    dh, dl, _ = distortion(v, v * [1.0, 1.5, 1.0], f)
    assert dh > 0.05 and dl > 1e-3


def test_degenerate_faces_are_counted_not_averaged():
    from neuralmls.evaluation import distortion
    v, f = _sphere()
    v = np.vstack([v, [[5, 5, 5], [5, 5, 5], [5, 5, 5]]])
    n = len(v)
    f = np.vstack([f, [[n - 3, n - 2, n - 1]]])  # a zero-area triangle
    dh, dl, undefined = distortion(v, v * 1.1, f)
    assert np.isfinite(dh) and np.isfinite(dl) and undefined >= 3


def test_evaluate_chair_against_mls_and_arap(tmp_path, capsys):
    pytest.importorskip("torch")
    folder = shape_dir("chair_b")
    out = tmp_path / "report.md"
    rc = main(["evaluate", str(folder / "model.obj"), "-c", str(folder / "control_points.json"),
               "-o", str(out), "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    (row,) = report["results"]
    methods = {m["method"]: m for m in row["methods"]}
    assert set(methods) == {"NeuralMLS", "NeuralMLS (paper)", "MLS", "MLS (1/d)", "ARAP", "BBW"}
    for name in ("NeuralMLS", "NeuralMLS (paper)", "MLS"):
        m = methods[name]
        assert m["mean_abs_delta_mean_curvature"] > 0 and m["control_point_error"] < 0.2
    assert methods["ARAP"]["note"].startswith("skipped: not manifold")  # a ShapeNet soup
    assert methods["BBW"]["note"].startswith("skipped: not manifold")
    assert set(report["ratios"]) == {"NeuralMLS", "NeuralMLS (paper)", "MLS (1/d)"}
    text = out.read_text()
    assert "| chair_b | paper | NeuralMLS |" in text and "plain MLS" in text


def test_bbw_weights_interpolate_the_handles_and_partition_unity():
    from neuralmls.evaluation import bounded_biharmonic_weights, nearest_vertices
    v, f = _sphere()
    handles = np.unique(nearest_vertices(v, np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0]])))
    w = bounded_biharmonic_weights(v, f, handles, np.arange(len(handles)))
    assert w.shape == (len(v), len(handles))
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(w[handles], np.eye(len(handles)), atol=1e-6)
    assert (w >= 0).all() and 0.05 < w[:, 0].mean() < 0.95


def test_arap_runs_on_a_manifold_mesh(tmp_path):
    from neuralmls.evaluation import arap, is_manifold, nearest_vertices
    v, f = _sphere()
    assert is_manifold(f)
    handles = nearest_vertices(v, np.array([[0, 0, 1.0], [0, 0, -1.0]]))
    targets = v[handles] + [[0, 0, 0.3], [0, 0, 0.0]]
    out = arap(v, f, handles, targets)
    np.testing.assert_allclose(out[handles], targets, atol=1e-6)
    assert np.abs(out - v).max() > 0.05


PIL = pytest.importorskip("PIL.Image")


def _png(path):
    img = np.asarray(PIL.open(path).convert("RGB"), dtype=float)
    return img


@pytest.fixture(scope="module")
def preview_ok():
    from neuralmls.preview import preview_available
    if not preview_available():
        pytest.skip("pyvista/VTK not installed")


def test_preview_before_after(preview_ok, teapot_rig, teapot_paths, tmp_path):
    out = tmp_path / "cmp.png"
    rc = main(["preview", str(teapot_rig), str(teapot_paths[0]), "-d",
               f"{teapot_paths[1]}:long_spout", "-o", str(out), "--size", "640x320", "-q"])
    assert rc == 0
    img = _png(out)
    assert img.shape == (320, 640, 3)
    assert img.std() > 10  # not blank
    left, right = img[:, :320], img[:, 320:]
    assert np.abs(left - right).mean() > 1.0  # rest and deformed halves differ


def test_preview_weights_and_strip(preview_ok, teapot_rig, teapot_paths, tmp_path):
    w = tmp_path / "w.png"
    assert main(["preview", str(teapot_rig), str(teapot_paths[0]), "--weights", "spout_tip",
                 "--log", "-o", str(w), "--size", "400x300", "-q"]) == 0
    img = _png(w)
    assert img.shape == (300, 400, 3) and img.std() > 10
    s = tmp_path / "s.png"
    assert main(["preview", str(teapot_rig), str(teapot_paths[0]), "-d",
                 f"{teapot_paths[1]}:long_spout", "--temperatures", "0.1,1,10", "-o", str(s),
                 "-q"]) == 0
    strip = _png(s)
    assert strip.shape[1] == 3 * strip.shape[0]
    third = strip.shape[1] // 3
    assert np.abs(strip[:, :third] - strip[:, 2 * third:]).mean() > 0.5


def test_preview_errors(preview_ok, teapot_rig, teapot_paths, tmp_path, capsys):
    rc = main(["preview", str(teapot_rig), str(teapot_paths[0]), "--weights", "nope",
               "-o", str(tmp_path / "x.png")])
    assert rc == 2 and "unknown control point 'nope'" in capsys.readouterr().err
    rc = main(["preview", str(teapot_rig), str(teapot_paths[0]), "--weights", "spout_tip",
               "-o", str(tmp_path / "x.jpg")])
    assert rc == 2 and not (tmp_path / "x.jpg").exists()
    assert not (tmp_path / "x.png").exists()


def test_preview_strip_honours_size(preview_ok, teapot_rig, teapot_paths, tmp_path):
    """--size is the whole strip's size (its panels share the width), as for the other
    pictures."""
    s = tmp_path / "s.png"
    assert main(["preview", str(teapot_rig), str(teapot_paths[0]), "-d",
                 f"{teapot_paths[1]}:long_spout", "--temperatures", "0.25,1,4",
                 "--size", "1200x600", "-o", str(s), "-q"]) == 0
    strip = _png(s)
    assert strip.shape == (600, 1200, 3)
    assert np.abs(strip[:, :400] - strip[:, 800:]).mean() > 0.5  # three different panels
