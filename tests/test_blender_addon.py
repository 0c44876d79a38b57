"""The Blender add-on, headless in real Blender (bpy 5.0 in .venv-blender).

The extension zip is built, installed with Blender's own extension machinery, bound to
the teapot and driven by tests/blender/drive_addon.py; its results are checked here
against Rig.deform and the `neuralmls deform` CLI in the project's environment.
Skipped (with the reason) where the Blender Python is missing: `make blender` makes it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PYTHON = Path(os.environ.get("NEURALMLS_BLENDER_PYTHON",
                                     ROOT / ".venv-blender" / "bin" / "python"))
DRIVER = ROOT / "tests" / "blender" / "drive_addon.py"
TOL = 1e-6  # relative to the bounding-box diagonal

pytestmark = pytest.mark.skipif(
    not BLENDER_PYTHON.exists(),
    reason=f"Blender's Python not found at {BLENDER_PYTHON} (needs python3.11: `make blender`, "
           "or set NEURALMLS_BLENDER_PYTHON)")


@pytest.fixture(scope="module")
def blender(tmp_path_factory, teapot_rig, teapot_paths):
    """(result dict, arrays, output folder, Blender's stdout) of one driven session."""
    sys.path.insert(0, str(ROOT / "blender_addon"))
    try:
        from build_extension import build
    finally:
        sys.path.pop(0)
    tmp = tmp_path_factory.mktemp("blender")
    try:
        zip_path = build(tmp / "dist", ROOT / "build" / "blender_wheels")
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"could not fetch the wheels to bundle ({exc})")
    out = tmp / "out"
    out.mkdir()
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp / "blender_home"))
    env.pop("PYTHONPATH", None)
    proc = subprocess.run([str(BLENDER_PYTHON), str(DRIVER), "--", str(zip_path), str(teapot_rig),
                           str(teapot_paths[0]), str(out)],
                          capture_output=True, text=True, env=env, timeout=900, cwd=tmp)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads((out / "result.json").read_text())
    arrays = dict(np.load(out / "arrays.npz"))
    return result, arrays, out, proc.stdout + proc.stderr


def _diag(points):
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def _close(a, b, ref):
    err = float(np.abs(np.asarray(a) - np.asarray(b)).max()) / _diag(ref)
    assert err <= TOL, f"max |difference| = {err:.3g} of the bbox diagonal"


def _targets(path, name=None):
    doc = json.loads(Path(path).read_text())
    entries = doc["deformations"]
    entry = entries[0] if name is None else next(d for d in entries if d["name"] == name)
    return entry["targets"]


def _cli_deform(rig, asset, spec, out):
    proc = subprocess.run([sys.executable, "-m", "neuralmls.cli", "deform", str(rig), str(asset),
                           "-d", spec, "-o", str(out), "-q"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return np.array([[float(v) for v in line.split()[1:4]]
                     for line in out.read_text().splitlines() if line.startswith("v ")])


def test_installed_extension_binds_one_empty_per_control_point(blender, teapot_rig):
    from neuralmls.runtime import Rig

    result, arrays, _, _ = blender
    rig = Rig.load(teapot_rig)
    assert result["install"] == ["FINISHED"] and result["addon_enabled"]
    assert len(result["handlers_registered"]) == 2
    assert result["bind"] == ["FINISHED"]
    assert result["empties"] == sorted(rig.names)
    assert result["empty_collections"] == ["NeuralMLS model"]
    order = [rig.names.index(n) for n in result["empties"]]
    np.testing.assert_allclose(arrays["empty_rest"], rig.control_points[order], atol=1e-6)
    # binding alone leaves the mesh at rest; moving the object carries the empties along
    _close(arrays["bound"], arrays["imported"], arrays["imported"])
    moved = np.array([result["targets_moved"][n] for n in result["empties"]])
    np.testing.assert_allclose(arrays["empty_world_after_object_move"], moved + [1.0, 2.0, 3.0],
                               atol=1e-5)
    assert result["engine_note"].startswith("onnxruntime")
    # the runtime came from the bundled wheel and pulled in nothing heavy
    assert "extensions" in result["runtime_file"] and str(ROOT) not in result["runtime_file"]
    assert result["heavy_modules"] == []


def test_live_mesh_matches_rig_deform(blender, teapot_rig):
    from neuralmls.runtime import Rig

    result, arrays, out, _ = blender
    rig = Rig.load(teapot_rig)
    rest = arrays["imported"]
    targets = _targets(out / "pose.json")
    assert arrays["moved"].shape == rest.shape and np.abs(arrays["moved"] - rest).max() > 0.01
    _close(arrays["moved"], rig.deform(rest, targets), rest)
    _close(arrays["moved_t05"], rig.deform(rest, targets, temperature=0.5), rest)
    _close(arrays["moved_t05_similarity"],
           rig.deform(rest, targets, temperature=0.5, mode="similarity"), rest)
    # repeated updates start from the kept rest pose: nothing accumulates
    np.testing.assert_array_equal(arrays["moved_again"], arrays["moved"])
    np.testing.assert_array_equal(arrays["after_object_move"], arrays["moved"])


def test_saved_pose_is_reproduced_by_the_cli(blender, teapot_rig, teapot_paths, tmp_path):
    _, arrays, out, _ = blender
    doc = json.loads((out / "pose.json").read_text())
    assert doc["blender"]["mode"] == "rigid" and len(doc["deformations"]) == 1
    cli = _cli_deform(teapot_rig, teapot_paths[0], str(out / "pose.json"), tmp_path / "pose.obj")
    _close(cli, arrays["moved"], arrays["imported"])


def test_two_keyed_frames_are_both_saved_and_reproduced(blender, teapot_rig, teapot_paths,
                                                       tmp_path):
    _, arrays, out, _ = blender
    doc = json.loads((out / "anim.json").read_text())
    assert [(d["name"], d["time"]) for d in doc["deformations"]] == [("frame_0001", 1),
                                                                     ("frame_0012", 12)]
    assert not np.allclose(arrays["frame1"], arrays["frame12"])
    np.testing.assert_array_equal(arrays["frame12_again"], arrays["frame12"])
    np.testing.assert_array_equal(arrays["frame1"], arrays["moved"])
    for frame in (1, 12):
        cli = _cli_deform(teapot_rig, teapot_paths[0], f"{out / 'anim.json'}:frame_{frame:04d}",
                          tmp_path / f"f{frame}.obj")
        _close(cli, arrays[f"frame{frame}"], arrays["imported"])


def test_load_reset_and_apply_as_shape_key(blender):
    result, arrays, _, _ = blender
    _close(arrays["reset"], arrays["imported"], arrays["imported"])
    np.testing.assert_array_equal(arrays["loaded"], arrays["moved"])
    assert result["shape_keys"] == ["Basis", "NeuralMLS frame 12"]
    np.testing.assert_array_equal(arrays["key_Basis"], arrays["imported"])
    np.testing.assert_array_equal(arrays["key_NeuralMLS_frame_12"], arrays["moved"])
    assert result["live_after_apply"] is False


def test_mesh_that_is_not_the_rigs_asset_gets_a_warning(blender):
    result, _, _, log = blender
    assert result["sphere_bind"] == ["FINISHED"]
    assert "mesh 'Sphere' does not match the rig's source asset" in log


def test_disabling_the_addon_leaves_no_handlers(blender):
    result, _, _, _ = blender
    assert result["handlers_after_disable"] == []
    assert result["object_property_after_disable"] is False
