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

from conftest import USD

ROOT = Path(__file__).resolve().parents[1]
BLENDER_PYTHON = Path(os.environ.get("NEURALMLS_BLENDER_PYTHON",
                                     ROOT / ".venv-blender" / "bin" / "python"))
DRIVER = ROOT / "tests" / "blender" / "drive_addon.py"
NEURALMLS = Path(sys.executable).parent / "neuralmls"  # the project's CLI, for Train
SEDAN = USD / "mini_car_kit" / "assets" / "vehicles" / "sedan" / "asset" / "sedanFullAsset.usda"
SEDAN_CPS = ROOT / "tests" / "data" / "sedan_control_points.json"
# Relative to the bounding-box diagonal. Blender's process runs other numpy and onnxruntime
# builds; the two agree to float rounding everywhere but at a vertex a few 1e-6 from a
# control point, where the blend lock makes the weights one-hot to within ~1e-9: there the
# rotation of rigid MLS is set by rounding-level weights, and any rotation moves such a
# point by at most 2 |x - c_i| (measured: 1.3e-6 of the diagonal at the teapot's spout tip,
# 3e-6 from its control point).
TOL = 2e-6

pytestmark = pytest.mark.skipif(
    not BLENDER_PYTHON.exists(),
    reason=f"Blender's Python not found at {BLENDER_PYTHON} (needs python3.11: `make blender`, "
           "or set NEURALMLS_BLENDER_PYTHON)")


@pytest.fixture(scope="module")
def stage_rig(tmp_path_factory):
    """A rig trained on the sedan USD stage (space "world", 5 meshes)."""
    from conftest import _train
    if not SEDAN.exists():
        pytest.skip(f"shared USD data not found at {SEDAN} (set NEURALMLS_SHARED_DATA)")
    out = tmp_path_factory.mktemp("stage") / "sedan.rig"
    _train(SEDAN, SEDAN_CPS, out, max_steps=60)
    return out


@pytest.fixture(scope="module")
def blender(tmp_path_factory, teapot_rig, teapot_paths, stage_rig):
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
                           str(teapot_paths[0]), str(out), str(teapot_paths[1]), str(NEURALMLS),
                           str(SEDAN), str(stage_rig)],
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
    assert result["timer_after_disable"] is False
    assert result["object_property_after_disable"] is False


def _stage_world_points(path):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    out = []
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(0), dtype=np.float64)
            pts = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(), dtype=np.float64)
            out.append(pts @ m[:3, :3] + m[3, :3])  # USD: row vectors
    return np.concatenate(out)


def _match(a, b, ref):
    """Index i per row of ``a`` with b[i] the same point (within 1e-6 of the diagonal);
    a deformation is a function of the rest position, so coincident points are alike."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    idx = d.argmin(axis=1)
    assert d[np.arange(len(a)), idx].max() <= 1e-6 * _diag(ref)
    return idx


def test_a_stage_rig_deforms_every_mesh_of_the_stage_in_world_space(blender, stage_rig, tmp_path):
    """The sedan stage imported into Blender (Y-up turned Z-up by the importer): its five
    meshes are bound together; moving empties deforms them as the rig deforms the stage's
    world-space points, and the saved pose is reproduced by `neuralmls deform` on the USD."""
    pytest.importorskip("pxr")
    from neuralmls.runtime import Rig

    result, arrays, out, _ = blender
    rig = Rig.load(stage_rig)
    assert result["stage_bind"] == ["FINISHED"] and len(result["stage_meshes"]) == 5
    assert result["stage_members"] == sorted(result["stage_meshes"])
    assert result["stage_empties"] == sorted(rig.names)
    to_stage = np.linalg.inv(arrays["stage_conversion"])
    rest = arrays["stage_rest_world"] @ to_stage[:3, :3].T + to_stage[:3, 3]
    moved = arrays["stage_moved_world"] @ to_stage[:3, :3].T + to_stage[:3, 3]
    stage_rest = _stage_world_points(SEDAN)
    assert len(rest) == len(stage_rest)
    order = _match(rest, stage_rest, stage_rest)  # the rig's space is the stage's world
    _match(stage_rest, rest, stage_rest)  # (both ways: the stage has coincident points)
    _close(arrays["stage_bound_world"], arrays["stage_rest_world"], rest)
    doc = json.loads((out / "stage_pose.json").read_text())
    targets = doc["deformations"][0]["targets"]
    np.testing.assert_allclose(targets["roof"], np.add(rig.control_points[rig.names.index("roof")],
                                                       (0, 40, 0)), atol=1e-4)
    assert np.abs(moved - rest).max() > 1.0
    _close(moved, rig.deform(rest, targets), rest)
    cli_out = tmp_path / "sedan_posed.usda"
    proc = subprocess.run([sys.executable, "-m", "neuralmls.cli", "deform", str(stage_rig),
                           str(SEDAN), "-d", str(out / "stage_pose.json"), "-o", str(cli_out), "-q"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    _close(_stage_world_points(cli_out)[order], moved, rest)
    assert result["stage_shape_keys"] == ["Basis", "NeuralMLS frame 12"]


def test_train_runs_the_cli_in_the_background_and_binds_its_rig(blender, teapot_paths):
    from neuralmls.runtime import Rig

    result, _, out, _ = blender
    assert "no neuralmls executable set" in result["train_without_executable"]
    assert result["train"] == ["FINISHED"] and result["train_timer_registered"]
    assert result["train_state_after_operator"] == "running"
    steps = [p for p in result["train_progress"] if p[1] == 25]
    assert steps and steps[-1] == [25, 25] and len({s for s, _ in steps}) > 1
    assert result["train_final_state"] == "done"
    assert result["train_message"] == f"trained and bound {out / 'trained.rig'}"
    assert result["train_bound"] == [True, str(out / "trained.rig")]
    assert result["train_empties"] == sorted(Rig.load(out / "trained.rig").names)
    assert result["train_cancel"] == ["FINISHED"]
    assert result["train_cancel_message"] == "training cancelled"
    assert result["train_cancelled_output_exists"] is False
    msg = result["train_error_message"]
    assert msg.startswith("neuralmls: error: ") and "missing.json" in msg and "\n" not in msg
