"""Headless pictures of deformations and weight fields (VTK through pyvista, off screen).

- :func:`render_comparison` - rest shape and deformed shape side by side, same camera,
  control points as spheres and their displacements as arrows;
- :func:`render_weights` - the weight of one control point as a heat map (linear or log);
- :func:`render_temperature_strip` - the same deformation at several temperatures;
- :func:`render_strip` - several embeddings of one mesh (methods, objectives), same camera.

Any asset format (OBJ, PLY, XYZ, USD stages in world space, ...): meshes are drawn as
shaded surfaces; point clouds as points. No display or GPU is
needed. Requires the ``preview`` extra (pyvista, which brings VTK).
"""

import os

import numpy as np

from neuralmls.runtime.atomic_io import atomic_path
from neuralmls.runtime.errors import DependencyError, UsageError, require

SOURCE_COLOR = "#b8c4d6"
DEFORMED_COLOR = "#e8b48a"


def _pyvista():
    pv, vtk = require("previews need the 'preview' extra: pip install 'neuralmls[preview]'",
                      "pyvista", "vtk")
    vtk.vtkObject.GlobalWarningDisplayOff()
    if hasattr(vtk, "vtkLogger"):
        vtk.vtkLogger.SetStderrVerbosity(vtk.vtkLogger.VERBOSITY_OFF)
    pv.OFF_SCREEN = True
    return pv


def _surface(pv, points, triangles):
    if len(triangles):
        faces = np.hstack([np.full((len(triangles), 1), 3), triangles]).ravel()
        return pv.PolyData(np.asarray(points, dtype=np.float64), faces)
    return pv.PolyData(np.asarray(points, dtype=np.float64))


def _add_shape(plotter, mesh, is_mesh, **kw):
    if is_mesh:
        plotter.add_mesh(mesh, smooth_shading=False, **kw)
    else:
        plotter.add_mesh(mesh, render_points_as_spheres=True, point_size=4, **kw)


def _camera(plotter, bounds_points):
    lo, hi = bounds_points.min(axis=0), bounds_points.max(axis=0)
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo)) / 2 or 1.0
    direction = np.array([1.0, 0.8, 1.6])
    direction /= np.linalg.norm(direction)
    plotter.camera_position = [tuple(center + direction * radius * 3.9), tuple(center), (0, 1, 0)]
    plotter.camera.view_angle = 30


def _write_png(plotter, output):
    if not str(output).lower().endswith(".png"):
        raise UsageError(f"{output}: previews are written as .png")
    with atomic_path(output) as tmp:
        plotter.screenshot(str(tmp))
        plotter.close()
    return str(output)


def _load(rig, asset_path):
    """Any format's rest points (in the rig's space) and triangles."""
    from neuralmls.service import load_surface
    asset = load_surface(asset_path)
    return asset, asset.triangles()


def render_comparison(rig, asset_path, targets, output, temperature=None, mode=None,
                      size=(1200, 600)):
    """Rest (left) vs deformed (right), same camera, control points and arrows. Returns path."""
    pv = _pyvista()
    asset, tris = _load(rig, asset_path)
    q = rig.targets(targets)
    deformed = rig.deform(asset.points, q, temperature=temperature, mode=mode)
    p = rig.control_points
    radius = 0.012 * float(np.linalg.norm(np.ptp(np.vstack([asset.points, deformed]), axis=0)))
    plotter = pv.Plotter(shape=(1, 2), off_screen=True, window_size=list(size), border=False)
    for col, (pts, color, label) in enumerate([(asset.points, SOURCE_COLOR, "rest"),
                                               (deformed, DEFORMED_COLOR, "deformed")]):
        plotter.subplot(0, col)
        plotter.set_background("white")
        _add_shape(plotter, _surface(pv, pts, tris), len(tris) > 0, color=color)
        plotter.add_mesh(pv.PolyData(p if col == 0 else q).glyph(
            geom=pv.Sphere(radius=radius), scale=False, orient=False),
            color="#3060c0" if col == 0 else "#d03030")
        moving = np.linalg.norm(q - p, axis=1) > 1e-12
        if col == 0 and moving.any():
            arrows = pv.PolyData(p[moving])
            arrows["vectors"] = q[moving] - p[moving]
            plotter.add_mesh(arrows.glyph(orient="vectors", scale="vectors", factor=1.0,
                                          geom=pv.Arrow(tip_length=0.25, tip_radius=0.08,
                                                        shaft_radius=0.03)),
                             color="#d03030")
        plotter.add_text(label, font_size=12, color="black")
        _camera(plotter, np.vstack([asset.points, deformed, q]))
    return _write_png(plotter, output)


def render_weights(rig, asset_path, control_point, output, temperature=None, log_scale=False,
                   size=(800, 600)):
    """Heat map of the weight of ``control_point`` (name) over the asset. Returns path."""
    pv = _pyvista()
    if control_point not in rig.names:
        from neuralmls.runtime.control_points import did_you_mean, name_listing
        raise UsageError(f"unknown control point '{control_point}'"
                         f"{did_you_mean(control_point, rig.names)} (the rig has: "
                         f"{name_listing(rig.names)})")
    asset, tris = _load(rig, asset_path)
    w = rig.weights(asset.points, temperature)[:, rig.names.index(control_point)].astype(float)
    mesh = _surface(pv, asset.points, tris)
    label = "weight"
    if log_scale:
        w = np.log10(np.maximum(w, 1e-12))
        label = "log10 weight"
    mesh[label] = w
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    plotter.set_background("white")
    _add_shape(plotter, mesh, len(tris) > 0, scalars=label, cmap="inferno",
               scalar_bar_args={"title": label, "color": "black"})
    i = rig.names.index(control_point)
    plotter.add_mesh(pv.PolyData(rig.control_points[i:i + 1]).glyph(
        geom=pv.Sphere(radius=0.015 * float(np.linalg.norm(np.ptp(asset.points, axis=0)))),
        scale=False, orient=False), color="#30c0ff")
    t = rig.default_temperature if temperature is None else temperature
    plotter.add_text(f"{control_point}  (T={t:g})", font_size=12, color="black")
    _camera(plotter, asset.points)
    return _write_png(plotter, output)


def render_temperature_strip(rig, asset_path, targets, temperatures, output, mode=None,
                             panel=(450, 450), size=None):
    """One deformed panel per temperature, same camera. Returns path.

    size : (width, height) of the whole strip (its panels share the width); None: one
        ``panel`` (width, height) per temperature
    """
    pv = _pyvista()
    if not temperatures:
        raise UsageError("give at least one temperature")
    asset, tris = _load(rig, asset_path)
    q = rig.targets(targets)
    shapes = [rig.deform(asset.points, q, temperature=t, mode=mode) for t in temperatures]
    window = list(size) if size is not None else [panel[0] * len(temperatures), panel[1]]
    plotter = pv.Plotter(shape=(1, len(temperatures)), off_screen=True, border=False,
                         window_size=window)
    everything = np.vstack([asset.points, q, *shapes])
    radius = 0.012 * float(np.linalg.norm(np.ptp(everything, axis=0)))
    for col, (t, pts) in enumerate(zip(temperatures, shapes, strict=True)):
        plotter.subplot(0, col)
        plotter.set_background("white")
        _add_shape(plotter, _surface(pv, pts, tris), len(tris) > 0, color=DEFORMED_COLOR)
        plotter.add_mesh(pv.PolyData(q).glyph(geom=pv.Sphere(radius=radius), scale=False,
                                              orient=False), color="#d03030")
        plotter.add_text(f"T = {t:g}", font_size=12, color="black")
        _camera(plotter, everything)
    return _write_png(plotter, output)


def render_strip(panels, triangles, output, targets=None, panel=(360, 360)):
    """Several embeddings of one mesh side by side, same camera.

    panels : list of (label, (n, 3) points); triangles : (t, 3) int (empty: points)
    targets : (k, 3) control-point targets drawn as red spheres on all but the first panel
    Returns the path written.
    """
    pv = _pyvista()
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    plotter = pv.Plotter(shape=(1, len(panels)), off_screen=True, border=False,
                         window_size=[panel[0] * len(panels), panel[1]])
    everything = np.vstack([pts for _, pts in panels] + ([targets] if targets is not None else []))
    radius = 0.012 * float(np.linalg.norm(np.ptp(everything, axis=0)))
    for col, (label, pts) in enumerate(panels):
        plotter.subplot(0, col)
        plotter.set_background("white")
        _add_shape(plotter, _surface(pv, pts, tris), len(tris) > 0,
                   color=SOURCE_COLOR if col == 0 else DEFORMED_COLOR)
        if targets is not None and col > 0:
            plotter.add_mesh(pv.PolyData(np.asarray(targets, dtype=np.float64)).glyph(
                geom=pv.Sphere(radius=radius), scale=False, orient=False), color="#d03030")
        plotter.add_text(label, font_size=10, color="black")
        _camera(plotter, everything)
    return _write_png(plotter, output)


def preview_available():
    """True when pyvista/VTK can be imported (the ``preview`` extra is installed)."""
    try:
        _pyvista()
    except DependencyError:
        return False
    return os.environ.get("NEURALMLS_NO_PREVIEW") is None
