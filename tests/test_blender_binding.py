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
    """The teapot's vertices plus points jittered around them: enough to probe engines."""
    from neuralmls.runtime import open_asset as load_asset

    verts = np.asarray(load_asset(teapot_paths[0]).points, dtype=np.float64)
    rng = np.random.default_rng(3)
    extra = verts[rng.integers(0, len(verts), 9000)] + rng.normal(0, 0.004, (9000, 3))
    return np.concatenate([verts, extra])


def test_bind_probes_both_engines_and_keeps_the_faster(binding_module, teapot_rig, dense_points):
    b = binding_module.Binding.bind(teapot_rig, dense_points)
    assert b.rig.engine in ("piecewise", "onnxruntime")
    assert b.engine_note.startswith(b.rig.engine + " (probe of 4096 points: onnxruntime ")
    times = b.engine_timings
    assert set(times) == {"onnxruntime", "piecewise"} and min(times.values()) > 0
    assert b.rig.engine == min(times, key=times.get)


def test_small_meshes_use_onnxruntime_unprobed(binding_module, teapot_rig, dense_points):
    b = binding_module.Binding.bind(teapot_rig, dense_points[:1000])
    assert b.rig.engine == "onnxruntime" and "too few to probe" in b.engine_note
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
