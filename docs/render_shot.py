"""Render docs/shot_frames.png: three frames of a shot deformed through the whole
USD-animated workflow (docs/shots.md), rendered by Blender.

    .venv/bin/python docs/render_shot.py [RIG] [-o docs/shot_frames.png]

1. ``neuralmls controls`` writes the rig's control prims for the bundled teapot stage;
2. Blender (``.venv-blender``, ``make blender``) imports them, keys the spout tip and the
   lid knob over frames 1-24 and exports USD with animation;
3. ``neuralmls deform --controls`` deforms the stage at every frame of Blender's file;
4. Blender imports the deformed shot and renders frames 1, 12 and 24 (Workbench).
Without RIG it trains the demo's rig on the bundled teapot stage.
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLENDER = ROOT / ".venv-blender" / "bin" / "python"
SCRIPT = ROOT / "tests" / "blender_shots.py"
FRAMES = (1, 24)
SHOWN = (1, 12, 24)
MOVES = {"spout_tip": [0.0, -0.06, 0.14], "lid_knob": [0.0, 0.0, 0.07]}  # Blender world, Z up


def _neuralmls(*args):
    subprocess.run([str(Path(sys.executable).with_name("neuralmls")), *map(str, args)], check=True)


def _blender(mode, *args, spec, folder):
    spec_path = Path(folder) / f"{mode}.spec.json"
    spec_path.write_text(json.dumps(spec))
    subprocess.run([str(BLENDER), str(SCRIPT), mode, *map(str, args), str(spec_path)],
                   check=True, capture_output=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rig", nargs="?")
    ap.add_argument("-o", "--output", default=str(ROOT / "docs" / "shot_frames.png"))
    args = ap.parse_args()
    from neuralmls.runtime import Rig
    from neuralmls.service import demo_paths, demo_stage
    stage = demo_stage()
    with tempfile.TemporaryDirectory() as tmp:
        rig_path = args.rig
        if rig_path is None:
            rig_path = Path(tmp) / "teapot.rig"
            _neuralmls("train", stage, "-c", demo_paths()[1], "-o", rig_path, "-q")
        names = Rig.load(rig_path, cache=False).names
        controls, keyed = Path(tmp) / "controls.usda", Path(tmp) / "blender_anim.usda"
        _neuralmls("controls", rig_path, "-o", controls, "--stage", stage, "-q")
        spec = {"frames": list(FRAMES), "names": names, "moves": MOVES,
                "render_frames": list(SHOWN), "size": [420, 380]}
        _blender("key", controls, keyed, Path(tmp) / "keys.json", spec=spec, folder=tmp)
        shot = Path(tmp) / "shot.usda"
        _neuralmls("deform", rig_path, stage, "--controls", keyed, "-o", shot, "-q")
        _blender("render", shot, Path(args.output).resolve(), spec=spec, folder=tmp)
    for f in SHOWN:  # the per-frame pictures Blender wrote beside the strip
        Path(f"{Path(args.output).resolve()}.frame{f}.png").unlink(missing_ok=True)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
