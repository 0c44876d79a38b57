"""The add-on's numeric core (blender_addon/binding.py) needs no bpy: checked here directly."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def binding_module():
    sys.path.insert(0, str(ROOT / "blender_addon"))
    try:
        import binding
    finally:
        sys.path.pop(0)
    return binding


@pytest.fixture(scope="module")
def dense_points(teapot_paths):
    """The teapot's vertices plus points jittered around them: enough (>= the runtime's
    MEASURE_MIN_POINTS) for the engines to be measured."""
    from neuralmls.runtime import open_asset as load_asset

    verts = np.asarray(load_asset(teapot_paths[0]).points, dtype=np.float64)
    rng = np.random.default_rng(3)
    extra = verts[rng.integers(0, len(verts), 34000)] + rng.normal(0, 0.004, (34000, 3))
    return np.concatenate([verts, extra])


def test_bind_measures_both_engines_and_keeps_the_faster(binding_module, teapot_rig,
                                                        dense_points):
    from neuralmls.runtime.engines import LEAF_CANDIDATES

    b = binding_module.Binding.bind(teapot_rig, dense_points)
    assert b.rig.engine in ("piecewise", "onnxruntime")
    assert b.engine_note.startswith(b.rig.engine + " (measured on 2048 points: piecewise ")
    rates = b.engine_timings
    assert rates["onnxruntime"] > 0 and rates["piecewise"] > 0
    assert rates["leaf"] in LEAF_CANDIDATES
    assert b.rig.engine == max(("onnxruntime", "piecewise"), key=rates.get)
    assert b.rig.engine_named("piecewise").mlp.leaf == rates["leaf"]


def test_small_meshes_use_onnxruntime_unmeasured(binding_module, teapot_rig, dense_points):
    b = binding_module.Binding.bind(teapot_rig, dense_points[:1000])
    assert b.engine_note.startswith("onnxruntime (for 1000 points")
    assert b.engine_timings == {}


def test_binding_deform_matches_rig_deform(binding_module, teapot_rig, dense_points):
    from neuralmls.runtime import Rig

    rig = Rig.load(teapot_rig)
    b = binding_module.Binding.bind(teapot_rig, dense_points)
    targets = rig.control_points + np.random.default_rng(0).normal(0, 0.03, rig.control_points.shape)
    diag = np.linalg.norm(np.ptp(dense_points, axis=0))
    for t, mode in ((1.0, "rigid"), (0.4, "similarity"), (0.4, "affine")):
        got = b.deform(targets, t, mode)
        want = rig.deform(dense_points, targets, temperature=t, mode=mode)
        assert np.abs(got - want).max() / diag <= 1e-6
    w = b.weights(0.4)
    assert b.weights(0.4) is w  # a repeated temperature is not recomputed
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-5)


def test_stage_conversion_finds_the_importers_axis_change(binding_module):
    """Blender imports a Y-up stage Z-up (x, y, z) -> (x, -z, y), maybe scaled: recovered
    from the rig's recorded bounds; points that fit no candidate keep the identity."""
    rng = np.random.default_rng(1)
    stage = rng.uniform([-1.0, 0.0, -2.5], [1.0, 1.7, 2.5], (500, 3))
    bounds = [stage.min(0).tolist(), stage.max(0).tolist()]
    y_up_to_z_up = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    for scale in (1.0, 0.01):
        world = scale * stage @ y_up_to_z_up.T
        c, err = binding_module.stage_conversion(world, bounds)
        np.testing.assert_allclose(c[:3, :3], scale * y_up_to_z_up, atol=1e-12)
        assert err < 1e-9
        np.testing.assert_allclose(binding_module.apply_matrix(np.linalg.inv(c), world), stage,
                                   atol=1e-9)
    c, err = binding_module.stage_conversion(stage + 5.0, bounds)  # moved: nothing fits
    np.testing.assert_array_equal(c, np.eye(4))
    assert err > 1.0


def test_write_obj_round_trips_float32_positions_and_faces(binding_module, tmp_path):
    from neuralmls.runtime.formats.obj.document import parse_obj

    pts = np.random.default_rng(2).normal(size=(6, 3)).astype(np.float32)
    sizes = np.array([3, 4, 3])
    corners = np.array([0, 1, 2, 1, 2, 3, 4, 3, 4, 5])
    binding_module.write_obj(tmp_path / "m.obj", pts, sizes, corners)
    doc = parse_obj(tmp_path / "m.obj")
    np.testing.assert_array_equal(doc.positions, pts.astype(np.float64))
    assert sorted(map(tuple, doc.triangles().tolist())) == sorted(
        [(0, 1, 2), (3, 4, 5), (1, 2, 3), (1, 3, 4)])


def test_symmetric_stage_gets_the_importers_own_turn(binding_module):
    """A car symmetric in x and z fits two turns by its bounds: Blender's Y-up -> Z-up wins."""
    bounds = [[-113.0, -55.0, -233.0], [113.0, 171.0, 233.0]]
    corners = np.array(bounds)
    world = corners @ binding_module.Y_UP_TO_Z_UP.T
    c, _ = binding_module.stage_conversion(world, bounds)
    np.testing.assert_array_equal(c[:3, :3], binding_module.Y_UP_TO_Z_UP)
