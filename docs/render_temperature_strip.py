"""Render README's temperature strip: the demo teapot's ``long_spout`` deformation at five
temperatures, the whole teapot above, a close-up of the spout tip below it, and the same
close-up with the singular lock that rigs of format 2 carry (radius 0.05 x the
nearest-neighbour distance, exact at every T): there one vertex runs ahead of its
neighbours to the target as T rises, a needle.

    .venv/bin/python docs/render_temperature_strip.py [RIG] [-o docs/teapot_temperatures.png]

Without RIG it trains the demo's rig (the default settings, as ``neuralmls demo`` does).
Needs the ``train`` and ``preview`` extras (torch, pyvista/VTK; renders off screen).
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np


def singular_twin(rig_path, output):
    """The rig at ``rig_path`` with the format-2 singular lock instead of its own."""
    from neuralmls.runtime.lock import nearest_distances
    from neuralmls.runtime.rig_format import read_rig, write_rig
    manifest, model = read_rig(rig_path)
    defaults = dict(manifest["defaults"])
    defaults.pop("lock", None)
    defaults["lock_radius"] = list(0.05 * nearest_distances(
        np.asarray(manifest["control_points"]["positions"])))
    write_rig(output, dict(manifest, defaults=defaults), model)
    return output


def render(rig_path, output, temperatures=None, panel=(380, 380)):
    import pyvista as pv

    from neuralmls.runtime import Rig
    from neuralmls.runtime.control_points import load_control_points
    from neuralmls.service import demo_paths, load_surface
    asset_path, cp_path = demo_paths()
    rig = Rig.load(rig_path, cache=False)
    td = rig.default_temperature
    temperatures = temperatures or [0.05, 0.3, round(td, 2), 4.0, 10.0]
    surface = load_surface(asset_path)
    tris = surface.triangles()
    q = load_control_points(cp_path).deformation("long_spout").resolve(rig.names,
                                                                      rig.control_points)
    tip = q[rig.names.index("spout_tip")]
    tip_vertex = int(np.argmin(np.linalg.norm(surface.points - rig.control_points[
        rig.names.index("spout_tip")], axis=1)))
    shapes = [rig.deform(surface.points, q, temperature=t) for t in temperatures]
    with tempfile.TemporaryDirectory() as tmp:
        old = Rig.load(singular_twin(rig_path, Path(tmp) / "singular.rig"), cache=False)
        before = [old.deform(surface.points, q, temperature=t) for t in temperatures]
    faces = np.hstack([np.full((len(tris), 1), 3), tris]).ravel()
    everything = np.vstack([surface.points, q, *shapes])
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    plotter = pv.Plotter(shape=(3, len(temperatures)), off_screen=True, border=False,
                         window_size=[panel[0] * len(temperatures), 3 * panel[1]])
    labels = ("spout tip, close up", "before: the singular lock (format-2 rigs)")
    for col, t in enumerate(temperatures):
        moved_tip = shapes[col][tip_vertex]
        close = (0.5 * (moved_tip + tip), 0.5 * np.linalg.norm(moved_tip - tip) + 0.05, 0.004)
        for row, (pts, center, reach, marker) in enumerate([
                (shapes[col], (lo + hi) / 2, 0.42 * np.linalg.norm(hi - lo), 0.012),
                (shapes[col], *close), (before[col], *close)]):
            plotter.subplot(row, col)
            plotter.set_background("white")
            plotter.add_mesh(pv.PolyData(pts.astype(np.float64), faces), color="#c8a27a",
                             show_edges=row >= 1, edge_color="#7a5a3a", line_width=0.5)
            radius = marker * float(np.linalg.norm(hi - lo))
            plotter.add_mesh(pv.PolyData(q).glyph(geom=pv.Sphere(radius=radius), scale=False,
                                                  orient=False), color="#d03030")
            label = (f"T = {t:g}" + (" (the rig's default)" if abs(t - td) < 0.006 else "")
                     if row == 0 else labels[row - 1])
            plotter.add_text(label, font_size=11 if row == 0 else 9, color="black")
            direction = np.array([1.0, 0.8, 1.6]) if row == 0 else np.array([1.0, 0.35, -0.25])
            direction /= np.linalg.norm(direction)
            plotter.camera_position = [tuple(center + direction * reach * 3.9), tuple(center),
                                       (0, 1, 0)]
            plotter.camera.view_angle = 30
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    plotter.screenshot(str(output))
    plotter.close()
    return output


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rig", nargs="?")
    ap.add_argument("-o", "--output", default="docs/teapot_temperatures.png")
    args = ap.parse_args()
    if args.rig:
        print(render(args.rig, args.output))
        return
    from neuralmls.service import demo_paths, train_rig
    with tempfile.TemporaryDirectory() as tmp:
        asset, cps = demo_paths()
        rig = train_rig(asset, cps, Path(tmp) / "teapot.rig").path
        print(render(rig, args.output))


if __name__ == "__main__":
    main()
