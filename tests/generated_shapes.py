"""Shapes the defaults were never tuned on, made here (trimesh primitives, seeded).

Each writer puts ``model.obj`` and ``control_points.json`` (the project's format) in a
folder and returns the two paths. They exercise what ``../shared/data`` does not: parts
that are close in space but far apart along the surface (the fingers of a hand, the
tines of a fork), finely tessellated smooth surfaces, and control points placed by a
script rather than by the people who chose the defaults.
"""

import json
from pathlib import Path

import numpy as np


def _capsule_between(a, b, radius, count=(16, 16)):
    import trimesh
    a, b = np.asarray(a, float), np.asarray(b, float)
    axis = b - a
    height = float(np.linalg.norm(axis))
    mesh = trimesh.creation.capsule(height=height, radius=radius, count=count)
    mesh.apply_translation([0, 0, height / 2])  # from z = 0 to z = height
    z = np.array([0.0, 0.0, 1.0])
    turn = trimesh.geometry.align_vectors(z, axis / height)
    mesh.apply_transform(turn)
    mesh.apply_translation(a)
    return mesh


def _write(folder, mesh, control_points, deformations):
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    obj = folder / "model.obj"
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    obj.write_text("\n".join(lines) + "\n")
    cps = folder / "control_points.json"
    cps.write_text(json.dumps({
        "asset": "model.obj", "units": "asset",
        "control_points": [{"name": n, "position": [round(float(c), 6) for c in p]}
                           for n, p in control_points.items()],
        "deformations": [{"name": n, "offsets": o} for n, o in deformations.items()]},
        indent=1))
    return obj, cps


def hand(folder):
    """A palm and four spread fingers (separate closed capsules, touching the palm), the
    fingers about 0.06 apart at their tips: control points on each fingertip, the palm
    and the wrist. ``index_up`` lifts one fingertip; its neighbours should stay."""
    import trimesh
    palm = _capsule_between([0, -0.35, 0], [0, 0.25, 0], 0.3, count=(32, 32))
    palm.apply_scale([1.0, 1.0, 0.35])
    fingers, tips = [], {}
    for j, x in enumerate((-0.27, -0.09, 0.09, 0.27)):
        root, tip = np.array([x, 0.45, 0.0]), np.array([x * 1.25, 1.05, 0.0])
        fingers.append(_capsule_between(root, tip, 0.055))
        tips[f"finger{j}_tip"] = tip + np.array([0, 0.055, 0])
    mesh = trimesh.util.concatenate([palm] + fingers)
    cps = {**tips, "palm": [0.0, 0.0, 0.105], "wrist": [0.0, -0.6, 0.0]}
    deformations = {"index_up": {"finger1_tip": [0.0, 0.0, 0.35]},
                    "spread": {"finger0_tip": [-0.15, 0.0, 0.0], "finger3_tip": [0.15, 0.0, 0.0]}}
    return _write(folder, mesh, cps, deformations)


def fork(folder):
    """A handle and three tines 0.08 apart: control points at each tine's tip, the neck
    and the handle's end. ``bend_middle`` bends the middle tine; the others should stay."""
    import trimesh
    handle = _capsule_between([0, -1.0, 0], [0, 0.0, 0], 0.06)
    neck = _capsule_between([-0.12, 0.05, 0], [0.12, 0.05, 0], 0.04)
    tines, cps = [], {}
    for j, x in enumerate((-0.12, 0.0, 0.12)):
        tines.append(_capsule_between([x, 0.05, 0], [x, 0.65, 0], 0.022, count=(12, 12)))
        cps[f"tine{j}_tip"] = [x, 0.672, 0.0]
    mesh = trimesh.util.concatenate([handle, neck] + tines)
    cps.update({"neck": [0.0, 0.05, 0.04], "handle_end": [0.0, -1.06, 0.0]})
    deformations = {"bend_middle": {"tine1_tip": [0.0, -0.05, 0.3]}}
    return _write(folder, mesh, cps, deformations)


GENERATED = {"hand": hand, "fork": fork}
