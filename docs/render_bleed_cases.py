"""Render EVALUATION.md's bleed pictures: for each generated shape whose parts are close in
space but far apart along the surface (``tests/generated_shapes.py``: a hand, a fork),
rest | plain MLS (1/d²) | NeuralMLS (default training), the targets of the moved control
points as red spheres, the bleed of each method in its label.

    .venv/bin/python docs/render_bleed_cases.py [-o docs/bleed]

Needs the ``train``, ``evaluate`` and ``preview`` extras.
"""

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def render(out_dir):
    sys.path.insert(0, str(ROOT / "tests"))
    from generated_shapes import GENERATED

    from neuralmls.evaluation import bleed, euclidean_weights, surface_owners
    from neuralmls.preview import render_strip
    from neuralmls.runtime import Rig, mls
    from neuralmls.runtime.control_points import load_control_points
    from neuralmls.service import load_surface, train_rig
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, make in sorted(GENERATED.items()):
            obj, cps = make(Path(tmp) / name)
            rig = Rig.load(train_rig(obj, cps, Path(tmp) / f"{name}.rig").path, cache=False)
            surface = load_surface(obj)
            v0, tris = surface.points, surface.triangles()
            owners = surface_owners(v0, tris, rig.control_points)
            w = euclidean_weights(v0, rig.control_points)
            for d in load_control_points(cps).deformations:
                q = d.resolve(rig.names, rig.control_points)
                moved = np.linalg.norm(q - rig.control_points, axis=1) > 0
                shapes = {"plain MLS": mls.rigid(v0, w, rig.control_points, q),
                          "NeuralMLS": rig.deform(v0, q)}
                panels = [(f"{name}: rest", v0)] + [
                    (f"{label}  bleed {bleed(v0, pts, owners, rig.control_points, q)[0]:.3f}", pts)
                    for label, pts in shapes.items()]
                path = out_dir / f"{name}_{d.name}.png"
                written.append(render_strip(panels, tris, path, targets=q[moved],
                                            panel=(420, 420)))
    return written


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--output", default=str(ROOT / "docs" / "bleed"))
    for path in render(ap.parse_args().output):
        print(path)


if __name__ == "__main__":
    main()
