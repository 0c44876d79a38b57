"""The shot round trip through a real DCC: Blender 5.0 (``bpy`` as a module, headless).

1. ``neuralmls controls`` writes the rig's control prims; Blender imports them as a user
   would (empties, Y-up converted to its Z-up), keys two of them over a few frames and
   exports USD with animation (its own layout: ``/root/...``, Z-up, metres, its custom
   properties);
2. ``neuralmls deform --controls`` reads Blender's file;
3. Blender imports the deformed shot and plays it: at each frame its mesh equals
   ``Rig.deform`` at the targets Blender showed for that frame, within 1e-6 of the
   bounding-box diagonal.
Skips with the reason when the Blender virtualenv is missing (``make blender``).
"""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pxr")
from pxr import Usd, UsdGeom  # noqa: E402
from test_blender_client import _blender_python  # noqa: E402

from neuralmls.cli import main  # noqa: E402
from neuralmls.runtime import Rig  # noqa: E402

SCRIPT = Path(__file__).with_name("blender_shots.py")
FRAMES = (1, 6)
MOVES = {"spout_tip": [0.0, -0.05, 0.08], "lid_knob": [0.0, 0.0, 0.03]}  # Blender world, Z up


def _blender(python, mode, *args, spec):
    spec_path = Path(args[-1]).with_suffix(".spec.json")
    spec_path.write_text(json.dumps(spec))
    proc = subprocess.run([str(python), str(SCRIPT), mode, *map(str, args), str(spec_path)],
                          capture_output=True, text=True, timeout=300, cwd="/")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]


def _z_up_to_y_up(points):
    """Blender's world (Z up) back to a Y-up stage's: (x, y, z) -> (x, z, -y)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)


def test_blender_keys_the_controls_and_plays_the_deformed_shot(tmp_path, teapot_rig):
    python = _blender_python()
    from neuralmls.service import demo_stage
    shot = demo_stage()
    rig = Rig.load(teapot_rig, cache=False)
    controls = tmp_path / "controls.usda"
    assert main(["controls", str(teapot_rig), "-o", str(controls), "--stage", str(shot),
                 "-q"]) == 0
    spec = {"frames": list(FRAMES), "names": rig.names, "moves": MOVES}
    keyed, keys = tmp_path / "blender_anim.usda", tmp_path / "keys.json"
    _blender(python, "key", controls, keyed, keys, spec=spec)
    exported = Usd.Stage.Open(str(keyed))
    assert UsdGeom.GetStageUpAxis(exported) == "Z"  # Blender's own axes, not ours
    assert "neuralmls" not in exported.GetRootLayer().customLayerData
    out = tmp_path / "deformed.usda"
    assert main(["deform", str(teapot_rig), str(shot), "--controls", str(keyed), "-o",
                 str(out), "-q"]) == 0
    played = tmp_path / "played.json"
    _blender(python, "read", out, played, spec=spec)
    targets = json.loads(keys.read_text())["positions"]
    frames = json.loads(played.read_text())["frames"]
    source = Usd.Stage.Open(str(shot))
    rest = np.array(UsdGeom.Mesh(source.GetPrimAtPath("/Teapot/Body")).GetPointsAttr().Get(),
                    dtype=np.float64)
    diagonal = float(np.linalg.norm(np.ptp(rest, axis=0)))
    assert sorted(map(int, frames)) == list(range(FRAMES[0], FRAMES[1] + 1))
    moved = []
    for f, meshes in frames.items():
        q = _z_up_to_y_up(targets[f])
        (mesh,) = meshes.values()
        got = _z_up_to_y_up(mesh)
        want = rig.deform(rest, q)
        assert got.shape == rest.shape
        assert np.abs(got - want).max() <= 1e-6 * diagonal, f
        moved.append(float(np.abs(got - rest).max()))
    assert moved[0] < 1e-6 * diagonal < 0.1 * diagonal < moved[-1]  # rest first, then moved
