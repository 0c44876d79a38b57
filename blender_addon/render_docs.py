"""Render docs/blender_posed_teapot.png headless (Workbench): the teapot at rest and posed.

    .venv-blender/bin/python blender_addon/render_docs.py -- EXTENSION_ZIP RIG OBJ OUT_PNG

Set BLENDER_USER_RESOURCES to a scratch folder so the extension installs there. Empties
do not render, so a small sphere marks each one (red: moved, yellow: at rest).
"""

import math
import sys

import bpy

ZIP, RIG, OBJ, PNG = sys.argv[sys.argv.index("--") + 1:]
MOVES = {"spout_tip": (0.0, 0.09, -0.06), "lid_knob": (0.0, 0.07, 0.0),
         "handle_top": (0.0, 0.04, 0.07)}

bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.extensions.package_install_files(filepath=ZIP, repo="user_default", enable_on_install=True)
scene = bpy.context.scene


def teapot(x, pose):
    bpy.ops.wm.obj_import(filepath=OBJ, forward_axis="Y", up_axis="Z")
    obj = bpy.context.selected_objects[0]
    bpy.context.view_layer.objects.active = obj
    bpy.ops.neuralmls.bind(filepath=RIG)
    obj.rotation_euler = (math.pi / 2, 0.0, math.pi / 2)  # the OBJ is Y-up; the rig follows
    obj.location = (x, 0.0, 0.0)
    obj.color = (0.75, 0.78, 0.82, 1.0)
    for empty in [c for c in obj.children if "neuralmls_cp" in c]:
        delta = MOVES.get(empty["neuralmls_cp"]) if pose else None
        if delta:
            empty.location = [a + b for a, b in zip(empty.location, delta, strict=True)]
    bpy.context.view_layer.update()
    for empty in [c for c in obj.children if "neuralmls_cp" in c]:
        bpy.ops.mesh.primitive_uv_sphere_add(radius=0.012, location=empty.matrix_world.translation)
        moved = pose and empty["neuralmls_cp"] in MOVES
        bpy.context.active_object.color = (0.9, 0.15, 0.1, 1) if moved else (0.95, 0.8, 0.1, 1)
    return obj


teapot(-0.36, pose=False)
teapot(0.36, pose=True)
cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
scene.collection.objects.link(cam)
scene.camera = cam
cam.location = (0.0, -2.3, 0.9)
aim = bpy.data.objects.new("aim", None)
scene.collection.objects.link(aim)
aim.location = (0.0, 0.0, 0.12)
track = cam.constraints.new("TRACK_TO")
track.target, track.track_axis, track.up_axis = aim, "TRACK_NEGATIVE_Z", "UP_Y"
cam.data.lens = 50
scene.render.engine = "BLENDER_WORKBENCH"
scene.display.shading.color_type = "OBJECT"
scene.display.shading.light = "STUDIO"
scene.display.shading.show_cavity = True
scene.render.resolution_x, scene.render.resolution_y = 900, 420
scene.render.film_transparent = False
scene.render.filepath = PNG
bpy.ops.render.render(write_still=True)
