"""Run by the Blender virtualenv's python (``bpy`` as a module), never by the project's.

    .venv-blender/bin/python tests/blender_client.py INPUT.obj|INPUT.usd*|INPUT.gl*|INPUT.ply REPORT.json
    .venv-blender/bin/python tests/blender_client.py --to-ply[-ascii] INPUT.obj OUTPUT.ply

Imports the file headless as a user would (OBJ with Blender's Z-up axes so nothing is
rotated; USD with its stage metadata; glTF with Blender's importer, which turns glTF's
Y-up into Blender's Z-up: Blender (x, y, z) = glTF (x, -z, y)) and writes, per mesh object, what Blender sees:
world-space vertices, the corner normals it imported, the corner normals it computes
itself for the same faces (custom normals removed, shaded smooth), its polygon normals,
and each material's image textures with the file they resolved to.
"""

import json
import sys

import bpy
import numpy as np


def _world_normals(matrix, normals):
    lin = np.array(matrix, dtype=np.float64)[:3, :3]
    out = normals @ np.linalg.inv(lin)  # rows: n_w = L^-T n
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def _vectors(collection):
    return np.array([v.vector[:] for v in collection], dtype=np.float64).reshape(-1, 3)


def mesh_report(ob):
    me = ob.data
    matrix = np.array(ob.matrix_world, dtype=np.float64)
    local = np.array([v.co[:] for v in me.vertices], dtype=np.float64).reshape(-1, 3)
    world = local @ matrix[:3, :3].T + matrix[:3, 3]
    imported = _vectors(me.corner_normals)
    plain = me.copy()
    if "custom_normal" in plain.attributes:
        plain.attributes.remove(plain.attributes["custom_normal"])
    plain.shade_smooth()
    recomputed = _vectors(plain.corner_normals)
    polygons = np.array([p.normal[:] for p in me.polygons], dtype=np.float64).reshape(-1, 3)
    images = []
    for mat in me.materials:
        if mat is None or not mat.use_nodes:
            continue
        for node in mat.node_tree.nodes:
            if node.type == "TEX_IMAGE" and node.image is not None:
                path = bpy.path.abspath(node.image.filepath, library=node.image.library)
                images.append({"material": mat.name, "filepath": path,
                               "size": list(node.image.size)})
    return {
        "name": ob.name,
        "has_custom_normals": bool(me.has_custom_normals),
        "world_vertices": world.tolist(),
        "corner_vertices": [c.vertex_index for c in me.loops],
        "corner_faces": np.repeat(np.arange(len(me.polygons)),
                                  [p.loop_total for p in me.polygons]).tolist(),
        "imported_normals": _world_normals(matrix, imported).tolist(),
        "recomputed_normals": _world_normals(matrix, recomputed).tolist(),
        "polygon_normals": _world_normals(matrix, polygons).tolist(),
        "images": images,
    }


def main(path, report):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if path.lower().endswith(".obj"):
        bpy.ops.wm.obj_import(filepath=path, forward_axis="Y", up_axis="Z")
    elif path.lower().endswith((".gltf", ".glb")):
        bpy.ops.import_scene.gltf(filepath=path)
    elif path.lower().endswith(".ply"):
        bpy.ops.wm.ply_import(filepath=path, forward_axis="Y", up_axis="Z")
    else:
        bpy.ops.wm.usd_import(filepath=path)
    meshes = [mesh_report(ob) for ob in bpy.context.scene.objects if ob.type == "MESH"]
    with open(report, "w", encoding="utf-8") as fh:
        json.dump({"blender": bpy.app.version_string, "meshes": meshes}, fh)


def to_ply(path, output, ascii_format=False):
    """Import an OBJ, join its triangles into quads where Blender can (a mesh of quads and
    triangles, as modelled meshes are), and export it as Blender writes PLY: binary (or
    ASCII), with vertex normals."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.obj_import(filepath=path, forward_axis="Y", up_axis="Z")
    ob = next(o for o in bpy.context.scene.objects if o.type == "MESH")
    bpy.context.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.mesh.tris_convert_to_quads()
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.ops.wm.ply_export(filepath=output, ascii_format=ascii_format, export_normals=True,
                          forward_axis="Y", up_axis="Z")


if __name__ == "__main__":
    if sys.argv[1] in ("--to-ply", "--to-ply-ascii"):
        to_ply(sys.argv[2], sys.argv[3], ascii_format=sys.argv[1] == "--to-ply-ascii")
    else:
        main(sys.argv[1], sys.argv[2])
