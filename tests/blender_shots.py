"""Run by the Blender virtualenv's python (``bpy`` as a module), never by the project's:
the Blender side of the shot round trip (tests/test_blender_shots.py, docs/shots.md).

    .venv-blender/bin/python tests/blender_shots.py key CONTROLS.usda OUT.usda REPORT.json SPEC.json
        import the controls as a user would (File > Import > USD, defaults), key the named
        empties over frames A..B (a world-space offset reached linearly at B), export USD
        with animation (File > Export > USD, defaults + animation); the report holds every
        control empty's world position at each frame as Blender evaluates it
    .venv-blender/bin/python tests/blender_shots.py read SHOT.usda REPORT.json SPEC.json
        import the deformed shot and report each mesh's evaluated world-space vertices at
        each frame A..B (Blender plays the time samples through its mesh cache modifier)
    .venv-blender/bin/python tests/blender_shots.py render SHOT.usda OUT.png SPEC.json
        render frames (SPEC "render_frames") of the deformed shot side by side (Workbench)

SPEC.json: {"frames": [A, B], "names": [control names], "moves": {name: [dx, dy, dz]}}
"""

import json
import sys

import bpy
import numpy as np


def _import(path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=path)


def _controls(names):
    by_name = {ob.name: ob for ob in bpy.context.scene.objects if ob.type == "EMPTY"}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise SystemExit(f"Blender imported no empties named {missing}: {sorted(by_name)}")
    return [by_name[n] for n in names]


def key(controls_path, out_path, report_path, spec):
    _import(controls_path)
    a, b = spec["frames"]
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = a, b
    empties = _controls(spec["names"])
    for ob in empties:
        move = np.array(spec["moves"].get(ob.name, (0.0, 0.0, 0.0)), dtype=np.float64)
        rest = np.array(ob.matrix_world.translation, dtype=np.float64)
        for f in (a, b):
            scene.frame_set(f)
            world = rest + move * ((f - a) / (b - a))
            ob.matrix_world.translation = world.tolist()
            ob.keyframe_insert(data_path="location", frame=f)
    positions = {}
    for f in range(a, b + 1):
        scene.frame_set(f)
        positions[str(f)] = [list(ob.matrix_world.translation) for ob in empties]
    bpy.ops.wm.usd_export(filepath=out_path, export_animation=True)
    with open(report_path, "w", encoding="utf-8") as fh:
        json.dump({"blender": bpy.app.version_string, "positions": positions}, fh)


def read(shot_path, report_path, spec):
    _import(shot_path)
    a, b = spec["frames"]
    scene = bpy.context.scene
    frames = {}
    for f in range(a, b + 1):
        scene.frame_set(f)
        depsgraph = bpy.context.evaluated_depsgraph_get()
        meshes = {}
        for ob in scene.objects:
            if ob.type != "MESH":
                continue
            ev = ob.evaluated_get(depsgraph)
            me = ev.to_mesh()
            local = np.empty(len(me.vertices) * 3, dtype=np.float64)
            me.vertices.foreach_get("co", local)
            m = np.array(ev.matrix_world, dtype=np.float64)
            world = local.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
            meshes[ob.name] = world.tolist()
            ev.to_mesh_clear()
        frames[str(f)] = meshes
    with open(report_path, "w", encoding="utf-8") as fh:
        json.dump({"blender": bpy.app.version_string, "frames": frames}, fh)


def render(shot_path, png_path, spec):
    """Frames of the deformed shot rendered with Workbench, one image per frame, then
    put side by side into ``png_path``."""
    _import(shot_path)
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.light = "STUDIO"
    scene.display.shading.color_type = "SINGLE"
    scene.display.shading.single_color = (0.85, 0.55, 0.35)
    scene.render.resolution_x, scene.render.resolution_y = spec.get("size", [480, 400])
    scene.render.film_transparent = False
    world = bpy.data.worlds.new("bg")
    scene.world = world
    meshes = [ob for ob in scene.objects if ob.type == "MESH"]
    lo = np.min([np.min([ob.matrix_world @ v.co for v in ob.data.vertices], axis=0)
                 for ob in meshes], axis=0)
    hi = np.max([np.max([ob.matrix_world @ v.co for v in ob.data.vertices], axis=0)
                 for ob in meshes], axis=0)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(cam)
    eye = centre + np.array([0.75, -1.05, 0.45]) * size
    cam.location = eye.tolist()
    direction = centre - eye
    import mathutils
    cam.rotation_euler = mathutils.Vector(direction.tolist()).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    tiles = []
    for f in spec["render_frames"]:
        scene.frame_set(f)
        scene.render.filepath = f"{png_path}.frame{f}.png"
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(scene.render.filepath)
        w, h = img.size
        px = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(px)
        tiles.append(px.reshape(h, w, 4))
    strip = np.concatenate(tiles, axis=1)
    out = bpy.data.images.new("strip", strip.shape[1], strip.shape[0], alpha=True)
    out.pixels.foreach_set(strip.ravel())
    out.filepath_raw = png_path
    out.file_format = "PNG"
    out.save()


if __name__ == "__main__":
    mode, *args = sys.argv[1:]
    with open(args[-1], encoding="utf-8") as fh:
        spec_arg = json.load(fh)
    {"key": key, "read": read, "render": render}[mode](*args[:-1], spec_arg)
