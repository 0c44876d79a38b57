"""glTF 2.0 scenes (.gltf, .glb): world-space deformation through the node hierarchy,
everything but POSITION/NORMAL/TANGENT kept, outputs valid for the Khronos glTF-Validator,
and one-line refusals of what is not supported or malformed."""

import base64
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

pygltflib = pytest.importorskip("pygltflib")

from neuralmls.runtime import Rig  # noqa: E402
from neuralmls.runtime.deform import deform_file  # noqa: E402
from neuralmls.runtime.errors import AssetError  # noqa: E402
from neuralmls.runtime.formats import open_asset  # noqa: E402

from conftest import smooth_mesh, tree_hashes, vertex_normals  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VALIDATOR = ROOT / ".node" / "node_modules" / "gltf-validator"
FLOAT, UINT16, UINT32 = 5126, 5123, 5125


# ----------------------------------------------------------------------------- scene
def _quat(axis, degrees):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    h = np.radians(degrees) / 2
    return [*(axis * np.sin(h)).tolist(), float(np.cos(h))]


def _png():
    from PIL import Image
    import io
    buf = io.BytesIO()
    Image.new("RGB", (4, 4), (200, 120, 40)).save(buf, format="PNG")
    return buf.getvalue()


def scene_json():
    """(gltf JSON dict, binary blob): Root (rotated, scaled, translated) / Body (mesh 0:
    a bumpy sphere with interleaved POSITION/NORMAL/TANGENT/TEXCOORD_0, a textured
    material; and a triangle-strip ribbon) and Root / Twin using mesh 0 again under
    another transform; an animation of Root's rotation."""
    v, f = smooth_mesh(2)
    n = vertex_normals(v, f)
    t = np.cross([0.0, 0.0, 1.0], n)
    t[np.linalg.norm(t, axis=1) < 1e-6] = [1.0, 0.0, 0.0]
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    tan = np.c_[t, np.where(np.arange(len(v)) % 2, 1.0, -1.0)]
    uv = np.c_[np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi) + 0.5, v[:, 2] * 0.5 + 0.5]
    inter = np.zeros(len(v), dtype=[("p", "<f4", 3), ("n", "<f4", 3), ("t", "<f4", 4),
                                    ("uv", "<f4", 2)])
    inter["p"], inter["n"], inter["t"], inter["uv"] = v, n, tan, uv
    ribbon = np.array([[x, y, 1.2 + 0.1 * x] for x in np.linspace(-1, 1, 8) for y in (-0.2, 0.2)],
                      dtype=np.float32)
    parts = [inter.tobytes(), f.astype(np.uint16).tobytes(), ribbon.tobytes(),
             np.array([0.0, 1.0, 2.0], np.float32).tobytes(),  # holds the rest pose a second
             np.array([_quat([0, 1, 0], a) for a in (30, 30, 60)], np.float32).tobytes()]
    blob, offsets = b"", []
    for p in parts:
        offsets.append(len(blob))
        blob += p + b"\0" * (-len(p) % 4)
    vf = v.astype(np.float32)
    gltf = {
        "asset": {"version": "2.0", "generator": "neuralmls tests"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "Root", "children": [1, 2], "rotation": _quat([0, 1, 0], 30),
                   "scale": [2.0, 2.0, 2.0], "translation": [1.0, 0.5, -2.0]},
                  {"name": "Body", "mesh": 0, "translation": [0.0, 1.0, 0.0]},
                  {"name": "Twin", "mesh": 0, "matrix": [0.5, 0, 0, 0, 0, 0.5, 0, 0, 0, 0, 0.5, 0,
                                                         3.0, 0, 0, 1]}],
        "meshes": [{"name": "ball", "primitives": [
            {"attributes": {"POSITION": 0, "NORMAL": 1, "TANGENT": 2, "TEXCOORD_0": 3},
             "indices": 4, "material": 0},
            {"attributes": {"POSITION": 5}, "mode": 5}]}],
        "materials": [{"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}},
                       "extras": {"keep": "me"}}],
        "textures": [{"source": 0, "sampler": 0}],
        "samplers": [{"magFilter": 9729}],
        "images": [{"uri": "tex.png"}],
        "accessors": [
            {"bufferView": 0, "byteOffset": 0, "componentType": FLOAT, "count": len(v),
             "type": "VEC3", "min": vf.min(0).tolist(), "max": vf.max(0).tolist()},
            {"bufferView": 0, "byteOffset": 12, "componentType": FLOAT, "count": len(v),
             "type": "VEC3"},
            {"bufferView": 0, "byteOffset": 24, "componentType": FLOAT, "count": len(v),
             "type": "VEC4"},
            {"bufferView": 0, "byteOffset": 40, "componentType": FLOAT, "count": len(v),
             "type": "VEC2"},
            {"bufferView": 1, "componentType": UINT16, "count": f.size, "type": "SCALAR"},
            {"bufferView": 2, "componentType": FLOAT, "count": len(ribbon), "type": "VEC3",
             "min": ribbon.min(0).tolist(), "max": ribbon.max(0).tolist()},
            {"bufferView": 3, "componentType": FLOAT, "count": 3, "type": "SCALAR",
             "min": [0.0], "max": [2.0]},
            {"bufferView": 4, "componentType": FLOAT, "count": 3, "type": "VEC4"}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": offsets[0], "byteLength": len(parts[0]),
             "byteStride": 48, "target": 34962},
            {"buffer": 0, "byteOffset": offsets[1], "byteLength": len(parts[1]), "target": 34963},
            {"buffer": 0, "byteOffset": offsets[2], "byteLength": len(parts[2]), "target": 34962},
            {"buffer": 0, "byteOffset": offsets[3], "byteLength": len(parts[3])},
            {"buffer": 0, "byteOffset": offsets[4], "byteLength": len(parts[4])}],
        "buffers": [{"byteLength": len(blob)}],
        "animations": [{"name": "turn", "samplers": [{"input": 6, "output": 7}],
                        "channels": [{"sampler": 0, "target": {"node": 0, "path": "rotation"}}]}],
        "extras": {"scene_note": [1, 2, 3]},
    }
    return gltf, blob


def write_scene(folder, kind="glb", edit=None):
    """Write the test scene into ``folder`` as .glb (binary chunk) or .gltf (+ scene.bin);
    ``edit(gltf, blob) -> blob`` may change it first. Returns the path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    gltf, blob = scene_json()
    if kind == "gltf":
        gltf["buffers"][0]["uri"] = "scene.bin"
    if edit is not None:
        blob = edit(gltf, blob) or blob
    (folder / "tex.png").write_bytes(_png())
    if kind == "glb":
        doc = pygltflib.GLTF2.from_json(json.dumps(gltf))
        doc.set_binary_blob(blob)
        path = folder / "scene.glb"
        path.write_bytes(b"".join(doc.save_to_bytes()))
    else:
        (folder / "scene.bin").write_bytes(blob)
        path = folder / "scene.gltf"
        path.write_text(json.dumps(gltf))
    return path


# ----------------------------------------------------------------------------- reading back
def _trs(node):
    """Column-convention 4x4 local matrix of a pygltflib node."""
    if node.matrix:
        return np.array(node.matrix, dtype=np.float64).reshape(4, 4).T
    x, y, z, w = node.rotation or [0, 0, 0, 1]
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r @ np.diag(node.scale or [1, 1, 1])
    m[:3, 3] = node.translation or [0, 0, 0]
    return m


def load(path):
    """pygltflib document with every buffer's bytes (GLB chunk or file)."""
    path = Path(path)
    doc = pygltflib.GLTF2().load(str(path))
    datas = []
    for b in doc.buffers:
        datas.append(doc.binary_blob() if b.uri is None else
                     base64.b64decode(b.uri.split(",", 1)[1]) if b.uri.startswith("data:") else
                     (path.parent / b.uri).read_bytes())
    return doc, datas


def accessor(doc, datas, i):
    acc = doc.accessors[i]
    view = doc.bufferViews[acc.bufferView]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc.type]
    dtype = {FLOAT: np.float32, UINT16: np.uint16, UINT32: np.uint32,
             5121: np.uint8}[acc.componentType]
    item = np.dtype(dtype).itemsize
    stride = view.byteStride or item * width
    return np.ndarray((acc.count, width), dtype=dtype, buffer=datas[view.buffer],
                      offset=(view.byteOffset or 0) + (acc.byteOffset or 0),
                      strides=(stride, item)).astype(np.float64)


def world_geometry(path):
    """{node name: [(world positions, world normals or None, primitive's accessors)]}."""
    doc, datas = load(path)
    out = {}

    def walk(i, parent):
        node = doc.nodes[i]
        m = parent @ _trs(node)
        if node.mesh is not None:
            for prim in doc.meshes[node.mesh].primitives:
                p = accessor(doc, datas, prim.attributes.POSITION)
                w = (np.c_[p, np.ones(len(p))] @ m.T)[:, :3]
                nrm = None
                if prim.attributes.NORMAL is not None:
                    nrm = accessor(doc, datas, prim.attributes.NORMAL) @ np.linalg.inv(m[:3, :3])
                    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
                out.setdefault(node.name, []).append((w, nrm, prim))
        for c in node.children or []:
            walk(c, m)
    for r in doc.scenes[doc.scene or 0].nodes:
        walk(r, np.eye(4))
    return out


def validate(path):
    """The glTF-Validator's report (dict) on ``path``; skips without node or the package."""
    if shutil.which("node") is None:
        pytest.skip("node is not installed: the glTF-Validator tests need it")
    if not (VALIDATOR / "package.json").is_file():
        pytest.skip(f"gltf-validator is not installed in {VALIDATOR.parent} (run `make "
                    "gltf-validator`)")
    run = subprocess.run(["node", str(ROOT / "tests" / "gltf_validate.js"), str(VALIDATOR),
                          str(path)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def errors(report):
    return [m for m in report["issues"]["messages"] if m["severity"] == 0]


# ----------------------------------------------------------------------------- rig
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """(folder, glb path, Rig trained on the scene's world points, targets)."""
    pytest.importorskip("torch")
    from neuralmls import exporters, training
    folder = tmp_path_factory.mktemp("gltf")
    path = write_scene(folder / "src")
    asset = open_asset(path)
    pts = asset.points
    picks = [np.argmax(pts[:, 1]), np.argmin(pts[:, 1]), np.argmax(pts[:, 0]),
             np.argmin(pts[:, 0]), np.argmax(pts[:, 2]), np.argmin(pts[:, 2])]
    cps = pts[picks]
    names = [f"c{i}" for i in range(len(cps))]
    result = training.train_weightnet(cps, pts, training.TrainConfig(max_steps=40, seed=0),
                                      triangles=asset.triangles())
    rig_path = folder / "scene.rig"
    exporters.export_rig(result, rig_path, names, cps, pts, asset_path=path.name,
                         temperature=result.temperature, mode="rigid", space="world")
    rig = Rig.load(rig_path)
    targets = cps.copy()
    targets[0] += [0.3, 0.8, 0.0]
    targets[2] += [0.5, 0.0, 0.2]
    (folder / "cp.json").write_text(json.dumps({
        "control_points": [{"name": n, "position": p.tolist()} for n, p in zip(names, cps, strict=True)],
        "deformations": [{"name": "pull", "offsets": {"c0": [0.3, 0.8, 0.0],
                                                      "c2": [0.5, 0.0, 0.2]}}]}))
    return folder, path, rig, targets


# ----------------------------------------------------------------------------- tests
def test_pieces_are_primitives_in_world_space(tmp_path):
    path = write_scene(tmp_path)
    asset = open_asset(path)
    assert asset.pieces == ["/Root/Body/primitive0", "/Root/Body/primitive1",
                            "/Root/Twin/primitive0", "/Root/Twin/primitive1"]
    geo = world_geometry(path)
    expected = np.concatenate([w for name in ("Body", "Twin") for w, _, _ in geo[name]])
    np.testing.assert_allclose(asset.points, expected, atol=1e-5)
    # the strip is triangulated for the faces (16 points -> 14 triangles)
    n_ball = len(geo["Body"][0][0])
    assert len(asset.triangles()) == 2 * (len(smooth_mesh(2)[1]) + 14)
    assert asset.triangles().max() < len(asset.points)
    assert open_asset(path).points.shape == asset.points.shape and n_ball == 162


@pytest.mark.parametrize("kind, out_kind", [("glb", "glb"), ("gltf", "gltf"),
                                            ("gltf", "glb"), ("glb", "gltf")])
def test_deform_world_space_valid_and_everything_else_kept(scene, tmp_path, kind, out_kind):
    folder, _, rig, targets = scene
    src = write_scene(tmp_path / "in", kind)
    before = tree_hashes(src.parent)
    out = tmp_path / "out" / f"deformed.{out_kind}"
    out.parent.mkdir()
    report = deform_file(rig, src, targets, out)
    assert tree_hashes(src.parent) == before  # inputs never modified
    assert report.pieces == 4 and report.format == "gltf"
    rest, moved = world_geometry(src), world_geometry(out)
    for name in ("Body", "Twin"):
        for (w0, _, _), (w1, _, _) in zip(rest[name], moved[name], strict=True):
            np.testing.assert_allclose(w1, rig.deform(w0, targets), atol=2e-5)
            assert np.abs(w1 - w0).max() > 1e-2
    # Twin shares mesh 0 with Body but deforms differently: it got its own copy
    a, b = load(out)[0], load(src)[0]
    assert len(a.meshes) == 2 and a.nodes[2].mesh == 1 and a.nodes[1].mesh == 0
    # everything else kept
    ja, jb = json.loads(a.gltf_to_json()), json.loads(b.gltf_to_json())
    for key in ("materials", "textures", "samplers", "animations", "scenes", "scene"):
        assert ja.get(key) == jb.get(key), key
    for i in range(3):
        for attr in ("translation", "rotation", "scale", "matrix", "children", "name"):
            assert getattr(a.nodes[i], attr) == getattr(b.nodes[i], attr)
    da, db = load(out)[1], load(src)[1]
    for prim_a, prim_b in zip(a.meshes[1].primitives, b.meshes[0].primitives, strict=True):
        if prim_b.attributes.TEXCOORD_0 is not None:
            np.testing.assert_array_equal(accessor(a, da, prim_a.attributes.TEXCOORD_0),
                                          accessor(b, db, prim_b.attributes.TEXCOORD_0))
        assert prim_a.indices == prim_b.indices and prim_a.material == prim_b.material
    np.testing.assert_array_equal(accessor(a, da, 6), accessor(b, db, 6))  # animation keys
    raw = json.loads(out.read_text()) if out_kind == "gltf" else json.loads(a.gltf_to_json())
    assert raw["asset"]["extras"]["neuralmls"]["rig_sha256"] == rig.sha256
    assert raw["extras"] == {"scene_note": [1, 2, 3]}
    assert raw["materials"][0]["extras"] == {"keep": "me"}
    # the output in another folder resolves its image (copied beside it)
    assert (out.parent / "tex.png").read_bytes() == (src.parent / "tex.png").read_bytes()
    assert any("copied" in note for note in report.notes)
    report = validate(out)
    assert errors(report) == [], errors(report)


def test_normals_refitted_and_tangents_follow(scene, tmp_path):
    _, src, rig, targets = scene
    out = tmp_path / "out.glb"
    deform_file(rig, src, targets, out)
    v, f = smooth_mesh(2)
    for name in ("Body", "Twin"):
        (w0, n0, _), = [g for g in world_geometry(src)[name] if g[1] is not None]
        (w1, n1, prim), = [g for g in world_geometry(out)[name] if g[1] is not None]
        truth = vertex_normals(w1, f)
        angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n1, truth), -1, 1)))
        assert angle.mean() < 1.0 and np.percentile(angle, 99) < 5.0
        assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n0, n1), -1, 1))).max() > 5
    doc, datas = load(out)
    for mesh in doc.meshes:
        prim = mesh.primitives[0]
        n = accessor(doc, datas, prim.attributes.NORMAL)
        t = accessor(doc, datas, prim.attributes.TANGENT)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(t[:, :3], axis=1), 1, atol=1e-5)
        assert np.abs(np.einsum("ij,ij->i", n, t[:, :3])).max() < 1e-3
        np.testing.assert_array_equal(t[:, 3], np.where(np.arange(len(t)) % 2, 1.0, -1.0))


def test_position_bounds_updated(scene, tmp_path):
    _, src, rig, targets = scene
    out = tmp_path / "out.glb"
    deform_file(rig, src, targets, out)
    doc, datas = load(out)
    for mesh in doc.meshes:
        for prim in mesh.primitives:
            p = accessor(doc, datas, prim.attributes.POSITION).astype(np.float32)
            acc = doc.accessors[prim.attributes.POSITION]
            assert acc.min == p.min(0).tolist() and acc.max == p.max(0).tolist()


def test_copy_never_replaces_a_different_file(scene, tmp_path):
    from neuralmls.runtime.errors import OutputError
    _, _, rig, targets = scene
    src = write_scene(tmp_path / "in", "gltf")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "tex.png").write_bytes(b"someone else's texture")
    with pytest.raises(OutputError, match="would replace a different file"):
        deform_file(rig, src, targets, tmp_path / "out" / "deformed.gltf")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["tex.png"]
    assert (tmp_path / "out" / "tex.png").read_bytes() == b"someone else's texture"


def test_same_folder_gltf_writes_its_own_buffer(scene, tmp_path):
    _, _, rig, targets = scene
    src = write_scene(tmp_path, "gltf")
    bin_before = (tmp_path / "scene.bin").read_bytes()
    out = tmp_path / "deformed.gltf"
    report = deform_file(rig, src, targets, out)
    assert (tmp_path / "scene.bin").read_bytes() == bin_before
    assert json.loads(out.read_text())["buffers"][0]["uri"] == "deformed.bin"
    assert json.loads(out.read_text())["images"][0]["uri"] == "tex.png"
    assert not any("copied" in note for note in report.notes)
    assert open_asset(out).points.shape == open_asset(src).points.shape  # readable again


def test_node_outside_the_scene_keeps_its_shared_mesh(scene, tmp_path):
    _, _, rig, targets = scene
    src = write_scene(tmp_path, "glb", _set(("nodes", 0, "children"), [1]))
    out = tmp_path / "out.glb"
    deform_file(rig, src, targets, out)
    (a, da), (b, db) = load(out), load(src)
    assert a.nodes[2].mesh == 0 and a.nodes[1].mesh == 1
    for prim_a, prim_b in zip(a.meshes[0].primitives, b.meshes[0].primitives, strict=True):
        np.testing.assert_array_equal(accessor(a, da, prim_a.attributes.POSITION),
                                      accessor(b, db, prim_b.attributes.POSITION))
    assert errors(validate(out)) == []


def test_prim_patterns_select_nodes(scene, tmp_path):
    _, src, rig, targets = scene
    from neuralmls.runtime.formats import AssetOptions
    out = tmp_path / "out.glb"
    report = deform_file(rig, src, targets, out, options=AssetOptions(prims=("/Root/Twin",)))
    assert report.deformed == ["/Root/Twin/primitive0", "/Root/Twin/primitive1"]
    rest, moved = world_geometry(src), world_geometry(out)
    for (w0, _, _), (w1, _, _) in zip(rest["Body"], moved["Body"], strict=True):
        np.testing.assert_array_equal(w0, w1)
    assert np.abs(moved["Twin"][0][0] - rest["Twin"][0][0]).max() > 1e-2


def test_shared_accessor_same_deformation_written_once(scene, tmp_path):
    """Two primitives of one node sharing POSITION deform identically: no duplicate."""
    _, _, rig, targets = scene

    def edit(gltf, blob):
        prims = gltf["meshes"][0]["primitives"]
        prims.append({"attributes": {"POSITION": 0}, "indices": 4})
        gltf["nodes"] = gltf["nodes"][:2]
        gltf["nodes"][0]["children"] = [1]
    src = write_scene(tmp_path, "glb", edit)
    out = tmp_path / "out.glb"
    report = deform_file(rig, src, targets, out)
    doc = load(out)[0]
    assert len(doc.accessors) == 8 and report.details["duplicated_accessors"] == []
    assert errors(validate(out)) == []


def test_sparse_position_is_densified(scene, tmp_path):
    _, _, rig, targets = scene

    def edit(gltf, blob):
        # the ribbon's POSITION: zeros (no bufferView) with 16 sparse values from view 2
        idx = np.arange(16, dtype=np.uint32).tobytes()
        gltf["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(idx)})
        acc = gltf["accessors"][5]
        del acc["bufferView"]
        acc["sparse"] = {"count": 16, "indices": {"bufferView": 5, "componentType": UINT32},
                         "values": {"bufferView": 2}}
        gltf["buffers"][0]["byteLength"] = len(blob) + len(idx)
        return blob + idx
    src = write_scene(tmp_path, "glb", edit)
    plain = open_asset(write_scene(tmp_path / "plain", "glb"))
    np.testing.assert_array_equal(open_asset(src).points, plain.points)
    out = tmp_path / "out.glb"
    deform_file(rig, src, targets, out)
    doc = load(out)[0]
    assert doc.accessors[5].sparse is None and doc.accessors[5].bufferView is not None
    assert errors(validate(out)) == []


def test_point_primitive_normals_follow_the_jacobian(scene, tmp_path):
    """A POINTS primitive with NORMAL (no faces): normals follow the deformation."""
    _, _, rig, targets = scene

    def edit(gltf, blob):
        flat = np.array([-0.1, 0.0, 1.0]) / np.linalg.norm([-0.1, 0.0, 1.0])  # the ribbon's
        normals = np.tile(flat.astype(np.float32), (16, 1)).tobytes()
        gltf["bufferViews"].append({"buffer": 0, "byteOffset": len(blob),
                                    "byteLength": len(normals), "target": 34962})
        gltf["accessors"].append({"bufferView": 5, "componentType": FLOAT, "count": 16,
                                  "type": "VEC3"})
        gltf["meshes"][0]["primitives"][1] = {"attributes": {"POSITION": 5, "NORMAL": 8},
                                              "mode": 0}
        gltf["buffers"][0]["byteLength"] = len(blob) + len(normals)
        return blob + normals
    src = write_scene(tmp_path, "glb", edit)
    out = tmp_path / "out.glb"
    deform_file(rig, src, targets, out)
    (_, n0, _), = [g for g in world_geometry(src)["Body"] if g[2].mode == 0]
    (w1, n1, _), = [g for g in world_geometry(out)["Body"] if g[2].mode == 0]
    # the deformed ribbon's own normal (it is a flat strip: rows 2i, 2i+1 across it)
    along = np.gradient(w1[0::2], axis=0)
    across = w1[1::2] - w1[0::2]
    truth = np.cross(along, across)
    truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    truth *= np.sign(np.einsum("ij,ij->i", truth, n1[0::2]))[:, None]
    # (the reference is a coarse difference over the strip's 8 samples)
    off = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n1[0::2], truth), -1, 1)))
    assert off.mean() < 5 and off.max() < 10
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n0, n1), -1, 1))).max() > 3
    assert errors(validate(out)) == []


# ----------------------------------------------------------------------------- refusals
def _refused(tmp_path, edit, match, kind="gltf"):
    src = write_scene(tmp_path, kind, edit)
    with pytest.raises(AssetError, match=match) as info:
        open_asset(src)
    assert "\n" not in str(info.value) and str(src) in str(info.value)


@pytest.mark.parametrize("ext, word", [("KHR_draco_mesh_compression", "Draco"),
                                       ("EXT_meshopt_compression", "meshopt")])
def test_compressed_files_refused(tmp_path, ext, word):
    def edit(gltf, blob):
        gltf["extensionsUsed"] = [ext]
        gltf["extensionsRequired"] = [ext]
    _refused(tmp_path, edit, word)


def add_morph_targets(gltf, blob):
    """The ball gets an 'inflate' target (sparse POSITION deltas along the normals on
    the upper half, with NORMAL deltas), the ribbon a dense 'lift' target; default
    weights on the mesh, an animation of Body's weights."""
    v, f = smooth_mesh(2)
    n = vertex_normals(v, f)
    upper = np.flatnonzero(v[:, 2] > 0).astype(np.uint16)
    deltas = (0.15 * n[upper]).astype(np.float32)
    ndeltas = np.zeros((len(v), 3), np.float32)
    ndeltas[upper] = 0.05 * np.cross(n[upper], [0.0, 0.0, 1.0])
    lift = np.tile(np.float32([0.0, 0.0, 0.3]), (16, 1)) * np.linspace(0, 1, 16)[:, None]
    n_acc, n_view = len(gltf["accessors"]), len(gltf["bufferViews"])
    datas = [upper.tobytes(), deltas.tobytes(), ndeltas.tobytes(), lift.astype(np.float32).tobytes(),
             np.float32([0, 1]).tobytes(), np.float32([0, 1]).tobytes()]
    for data in datas:
        blob += b"\0" * (-len(blob) % 4)
        gltf["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        blob += data
    full = np.zeros((len(v), 3), np.float32)
    full[upper] = deltas
    gltf["accessors"] += [
        {"componentType": FLOAT, "count": len(v), "type": "VEC3",
         "min": full.min(0).tolist(), "max": full.max(0).tolist(),
         "sparse": {"count": len(upper), "indices": {"bufferView": n_view, "componentType": UINT16},
                    "values": {"bufferView": n_view + 1}}},
        {"bufferView": n_view + 2, "componentType": FLOAT, "count": len(v), "type": "VEC3"},
        {"bufferView": n_view + 3, "componentType": FLOAT, "count": 16, "type": "VEC3",
         "min": lift.min(0).tolist(), "max": lift.max(0).tolist()},
        {"bufferView": n_view + 4, "componentType": FLOAT, "count": 2, "type": "SCALAR",
         "min": [0.0], "max": [1.0]},
        {"bufferView": n_view + 5, "componentType": FLOAT, "count": 2, "type": "SCALAR"}]
    prims = gltf["meshes"][0]["primitives"]
    prims[0]["targets"] = [{"POSITION": n_acc, "NORMAL": n_acc + 1}]
    prims[1]["targets"] = [{"POSITION": n_acc + 2}]
    gltf["meshes"][0]["weights"] = [0.0]
    gltf["animations"].append({"samplers": [{"input": n_acc + 3, "output": n_acc + 4}],
                               "channels": [{"sampler": 0, "target": {"node": 1,
                                                                      "path": "weights"}}]})
    gltf["buffers"][0]["byteLength"] = len(blob)
    return blob


def _dense(doc, datas, i):
    """An accessor's values with sparse substitution (pygltflib objects)."""
    acc = doc.accessors[i]
    out = (accessor(doc, datas, i) if acc.bufferView is not None
           else np.zeros((acc.count, 3)))
    if acc.sparse:
        sp = acc.sparse
        iv, vv = doc.bufferViews[sp.indices.bufferView], doc.bufferViews[sp.values.bufferView]
        idx = np.frombuffer(datas[iv.buffer], np.uint16, sp.count, iv.byteOffset or 0)
        out[idx] = np.frombuffer(datas[vv.buffer], np.float32, sp.count * 3,
                                 vv.byteOffset or 0).reshape(-1, 3)
    return out


def test_morph_targets_deform_their_full_shapes(scene, tmp_path):
    _, _, rig, targets = scene
    src = write_scene(tmp_path, "gltf", add_morph_targets)
    assert errors(validate(src)) == []
    out = tmp_path / "out.glb"
    report = deform_file(rig, src, targets, out)
    assert any("morph target" in note for note in report.notes)
    (a, da), (b, db) = load(out), load(src)
    def to_world(x, m):
        return (np.c_[x, np.ones(len(x))] @ m.T)[:, :3]
    for node in (1, 2):  # Body, and Twin with its own copy of the mesh
        m = _trs(b.nodes[0]) @ _trs(b.nodes[node])
        for pa, pb in zip(a.meshes[a.nodes[node].mesh].primitives, b.meshes[0].primitives,
                          strict=True):
            base0 = accessor(b, db, pb.attributes.POSITION)
            base1 = accessor(a, da, pa.attributes.POSITION)
            full0 = base0 + _dense(b, db, pb.targets[0]["POSITION"])
            full1 = base1 + _dense(a, da, pa.targets[0]["POSITION"])
            np.testing.assert_allclose(to_world(full1, m),
                                       rig.deform(to_world(full0, m), targets), atol=5e-5)
            np.testing.assert_allclose(to_world(base1, m),
                                       rig.deform(to_world(base0, m), targets), atol=3e-5)
    assert a.meshes[0].weights == [0.0] and len(a.animations) == 2
    assert errors(validate(out)) == []


def _column(m):
    """glTF's column-major list of a column-convention 4x4 matrix."""
    return np.asarray(m, dtype=np.float64).T.reshape(-1).tolist()


def _rot_z(degrees, t):
    c, s_ = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    m = np.eye(4)
    m[:2, :2] = [[c, -s_], [s_, c]]
    m[:3, 3] = t
    return m


def add_character(gltf, blob, weights_as="float"):
    """Append a skinned column: Hip (node) / Knee (node, bent at rest) joints, their
    inverse bind matrices from a straight bind pose, and a mesh node Leg with its own
    translation (which glTF ignores for skinned meshes). Returns the new blob."""
    ys = np.linspace(0.0, 2.0, 9)
    ring = np.array([[-.2, 0, -.2], [.2, 0, -.2], [.2, 0, .2], [-.2, 0, .2]])
    pts = np.concatenate([ring + [0, y, 0] for y in ys]).astype(np.float32)
    faces = np.array([[4 * i + a, 4 * i + (a + 1) % 4, 4 * (i + 1) + (a + 1) % 4,
                       4 * i + a, 4 * (i + 1) + (a + 1) % 4, 4 * (i + 1) + a]
                      for i in range(len(ys) - 1) for a in range(4)], np.uint16).reshape(-1)
    upper = pts[:, 1] >= 1.0
    joints = np.where(upper[:, None], [1, 0, 0, 0], [0, 1, 0, 0]).astype(np.uint8)
    w0 = np.clip(np.abs(pts[:, 1] - 1.0), 0, 1)
    weights = np.stack([1 - 0.5 * (1 - w0), 0.5 * (1 - w0), 0 * w0, 0 * w0], 1)
    if weights_as == "ubyte":
        weights = np.round(weights * 255).astype(np.uint8)
        weights[:, 0] = 255 - weights[:, 1]
    else:
        weights = weights.astype(np.float32)
    bind_hip, bind_knee = _rot_z(0, [0.5, -2.5, 0.5]), _rot_z(0, [0.5, -1.5, 0.5])
    ibm = np.stack([np.linalg.inv(bind_hip), np.linalg.inv(bind_knee)])
    ibm_bytes = np.stack([np.asarray(_column(m)) for m in ibm]).astype(np.float32).tobytes()
    wtype = {"float": FLOAT, "ubyte": 5121}[weights_as]
    n_acc, n_view, n_node = len(gltf["accessors"]), len(gltf["bufferViews"]), len(gltf["nodes"])
    views = []
    for data in (pts.tobytes(), faces.tobytes(), joints.tobytes(), weights.tobytes(), ibm_bytes):
        blob += b"\0" * (-len(blob) % 4)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        blob += data
    gltf["bufferViews"] += views
    weights_acc = {"bufferView": n_view + 3, "componentType": wtype, "count": len(pts),
                   "type": "VEC4"}
    if weights_as != "float":
        weights_acc["normalized"] = True
    gltf["accessors"] += [
        {"bufferView": n_view, "componentType": FLOAT, "count": len(pts), "type": "VEC3",
         "min": pts.min(0).tolist(), "max": pts.max(0).tolist()},
        {"bufferView": n_view + 1, "componentType": UINT16, "count": len(faces), "type": "SCALAR"},
        {"bufferView": n_view + 2, "componentType": 5121, "count": len(pts), "type": "VEC4"},
        weights_acc,
        {"bufferView": n_view + 4, "componentType": FLOAT, "count": 2, "type": "MAT4"}]
    gltf["meshes"].append({"name": "leg", "primitives": [{"attributes": {
        "POSITION": n_acc, "JOINTS_0": n_acc + 2, "WEIGHTS_0": n_acc + 3}, "indices": n_acc + 1}]})
    gltf["skins"] = [{"joints": [n_node, n_node + 1], "inverseBindMatrices": n_acc + 4,
                      "skeleton": n_node}]
    gltf["nodes"] += [
        {"name": "Hip", "children": [n_node + 1], "translation": [0.5, -2.5, 0.5]},
        {"name": "Knee", "translation": [0.0, 1.0, 0.0], "rotation": _quat([0, 0, 1], 25)},
        {"name": "Leg", "mesh": len(gltf["meshes"]) - 1, "skin": 0, "translation": [9, 9, 9]}]
    gltf["scenes"][0]["nodes"] += [n_node, n_node + 2]
    gltf["buffers"][0]["byteLength"] = len(blob)
    return blob


def skinned_world(path):
    """World points (n, 3) of the Leg as glTF displays it at rest (column convention)."""
    doc, datas = load(path)
    names = [n.name for n in doc.nodes]
    hip, knee, leg = (names.index(k) for k in ("Hip", "Knee", "Leg"))
    worlds = {hip: _trs(doc.nodes[hip])}
    worlds[knee] = worlds[hip] @ _trs(doc.nodes[knee])
    prim = doc.meshes[doc.nodes[leg].mesh].primitives[0]
    skin = doc.skins[doc.nodes[leg].skin]
    ibm = accessor_mat4(doc, datas, skin.inverseBindMatrices)
    x = accessor(doc, datas, prim.attributes.POSITION)
    j = accessor(doc, datas, prim.attributes.JOINTS_0).astype(int)
    w = accessor(doc, datas, prim.attributes.WEIGHTS_0)
    w /= w.sum(1, keepdims=True)
    mats = np.stack([worlds[skin.joints[i]] @ ibm[i] for i in range(len(skin.joints))])
    xh = np.c_[x, np.ones(len(x))]
    return np.einsum("nk,nkij,nj->ni", w, mats[j], xh)[:, :3]


def accessor_mat4(doc, datas, i):
    acc = doc.accessors[i]
    view = doc.bufferViews[acc.bufferView]
    flat = np.frombuffer(datas[view.buffer], np.float32, acc.count * 16,
                         (view.byteOffset or 0) + (acc.byteOffset or 0))
    return flat.reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64)  # column-major


@pytest.mark.parametrize("weights_as", ["float", "ubyte"])
def test_skinned_mesh_deforms_where_it_is_displayed(scene, tmp_path, weights_as):
    _, _, rig, targets = scene
    src = write_scene(tmp_path, "glb", lambda g, b: add_character(g, b, weights_as))
    assert errors(validate(src)) == []
    asset = open_asset(src)
    piece = asset.pieces.index("/Leg/primitive0")
    sizes = [len(w) for parts in world_geometry(src).values() for w, _, _ in parts]
    rest = skinned_world(src)
    offset = sum(sizes[:piece])
    np.testing.assert_allclose(asset.points[offset:offset + len(rest)], rest, atol=1e-5)
    out = tmp_path / "out.glb"
    deform_file(rig, src, targets, out)
    moved = skinned_world(out)
    np.testing.assert_allclose(moved, rig.deform(rest, targets), atol=3e-5)
    assert np.abs(moved - rest).max() > 1e-2
    (a, da), (b, db) = load(out), load(src)
    assert a.skins == b.skins and [n.name for n in a.nodes] == [n.name for n in b.nodes]
    np.testing.assert_array_equal(accessor_mat4(a, da, a.skins[0].inverseBindMatrices),
                                  accessor_mat4(b, db, b.skins[0].inverseBindMatrices))
    assert errors(validate(out)) == []


def test_skin_with_bad_joint_index_refused(tmp_path):
    def edit(gltf, blob):
        blob = add_character(gltf, blob)
        gltf["skins"][0]["joints"] = gltf["skins"][0]["joints"][:1]
        return blob
    _refused(tmp_path, edit, "joint index 1 is out of range")


def _set(path, value):
    def edit(gltf, blob):
        target = gltf
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return edit


@pytest.mark.parametrize("edit, match", [
    (_set(("accessors", 0, "count"), 10 ** 7), "overrun bufferView"),
    (_set(("accessors", 0, "count"), "many"), "malformed glTF"),
    (_set(("accessors", 0, "count"), -3), "count must be an integer >= 1"),
    (_set(("accessors", 0, "componentType"), 9999), "unknown componentType"),
    (_set(("accessors", 0, "bufferView"), 42), "bufferView index 42 is out of range"),
    (_set(("bufferViews", 2, "byteOffset"), 10 ** 12), "beyond any file"),
    (_set(("bufferViews", 2, "byteLength"), 10 ** 8), "lie outside buffer 0"),
    (_set(("buffers", 0, "byteLength"), 10 ** 8), "declares 100000000 bytes"),
    (_set(("buffers", 0, "uri"), "/etc/passwd"), "absolute"),
    (_set(("buffers", 0, "uri"), "../../scene.bin"), "leaves the file's folder"),
    (_set(("buffers", 0, "uri"), "file:///etc/passwd"), "absolute or not a file path"),
    (_set(("buffers", 0, "uri"), "data:application/octet-stream;base64,@@@"), "not valid base64"),
    (_set(("images", 0, "uri"), "../secret.png"), "leaves the file's folder"),
    (_set(("nodes", 0, "children"), [1, 2, 1]), "more than one parent"),
    (_set(("nodes", 1, "rotation"), [0, 0, "x", 1]), "malformed glTF"),
    (_set(("nodes", 1, "rotation"), [0, 0, 1]), "rotation must be 4 numbers"),
    (_set(("meshes", 0, "primitives", 1, "indices"), 4), "index 161 is out of range"),
    (_set(("meshes", 0, "primitives", 0, "mode"), 9), "unknown mode"),
    (_set(("accessors", 1, "componentType"), 5122), "only float VEC3"),
    (_set(("asset", "version"), "1.0"), "not a glTF 2.0 file"),
    (_set(("nodes", 1, "extensions"), {"EXT_mesh_gpu_instancing": {"attributes": {}}}),
     "EXT_mesh_gpu_instancing instances are not supported"),
])
def test_malformed_files_one_line(tmp_path, edit, match):
    _refused(tmp_path, edit, match)


@pytest.mark.parametrize("damage, match", [
    (lambda b: b[:40], "declares .* bytes, the file has"),
    (lambda b: b[:8] + (len(b) + 4).to_bytes(4, "little") + b[12:] + b"\0" * 4,
     "truncated GLB chunk header"),
    (lambda b: b[:12] + (len(b)).to_bytes(4, "little") + b[16:], "beyond the end"),
    (lambda b: b"glTF" + (1).to_bytes(4, "little") + b[8:], "container version 1"),
    (lambda b: b[:20] + b"{not json" + b[29:], "not valid glTF JSON"),
    (lambda b: b"\0" * 64, "no 'glTF' magic"),
])
def test_malformed_glb_one_line(tmp_path, damage, match):
    src = write_scene(tmp_path, "glb")
    src.write_bytes(damage(src.read_bytes()))
    with pytest.raises(AssetError, match=match) as info:
        open_asset(src)
    assert "\n" not in str(info.value)


def test_data_uri_buffer_kept_embedded(scene, tmp_path):
    _, _, rig, targets = scene

    def edit(gltf, blob):
        gltf["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                     + base64.b64encode(blob).decode())
    src = tmp_path / "embedded.gltf"
    gltf, blob = scene_json()
    edit(gltf, blob)
    gltf["images"][0] = {"uri": "data:image/png;base64," + base64.b64encode(_png()).decode()}
    src.write_text(json.dumps(gltf))
    out = tmp_path / "sub" / "out.gltf"
    out.parent.mkdir()
    deform_file(rig, src, targets, out)
    raw = json.loads(out.read_text())
    assert raw["buffers"][0]["uri"].startswith("data:application/octet-stream;base64,")
    assert raw["images"] == gltf["images"] and sorted(p.name for p in out.parent.iterdir()) == [
        "out.gltf"]
    assert errors(validate(out)) == []


def test_output_suffix_and_format_check(scene, tmp_path):
    from neuralmls.runtime.errors import UsageError
    _, src, rig, targets = scene
    with pytest.raises(UsageError, match="same format"):
        deform_file(rig, src, targets, tmp_path / "out.obj")
    assert not (tmp_path / "out.obj").exists()


def test_json_roundtrip_keeps_unknown_properties(scene, tmp_path):
    _, _, rig, targets = scene

    def edit(gltf, blob):
        gltf["meshes"][0]["primitives"][0]["extensions"] = {"KHR_materials_variants": {
            "mappings": [{"material": 0, "variants": [0]}]}}
        gltf["extensions"] = {"KHR_materials_variants": {"variants": [{"name": "red"}]}}
        gltf["extensionsUsed"] = ["KHR_materials_variants"]
        gltf["nodes"][1]["extras"] = {"tag": {"deep": [1, {"x": None}]}}
    src = write_scene(tmp_path, "gltf", edit)
    out = tmp_path / "out.gltf"
    deform_file(rig, src, targets, out)
    a, b = json.loads(out.read_text()), json.loads(src.read_text())
    assert a["extensions"] == b["extensions"] and a["nodes"][1]["extras"] == b["nodes"][1]["extras"]
    assert a["meshes"][0]["primitives"][0]["extensions"] == b["meshes"][0]["primitives"][0][
        "extensions"]
    assert errors(validate(out)) == []


def test_input_scene_is_valid(tmp_path):
    """The scene the tests build is itself valid (so errors found are ours)."""
    for kind in ("glb", "gltf"):
        assert errors(validate(write_scene(tmp_path / kind, kind))) == []



# ----------------------------------------------------------------------------- Blender
def _blender_python():
    env = os.environ.get("NEURALMLS_BLENDER_PYTHON")
    python = Path(env) if env else ROOT / ".venv-blender" / "bin" / "python"
    if not python.exists():
        pytest.skip(f"{python} missing: `make blender` creates it (or set "
                    "NEURALMLS_BLENDER_PYTHON)")
    return python


def test_blender_imports_the_deformed_glb(scene, tmp_path):
    """Blender's glTF importer sees our deformed world-space positions."""
    _, src, rig, targets = scene
    out = tmp_path / "out" / "deformed.glb"
    out.parent.mkdir()
    deform_file(rig, src, targets, out)
    report = tmp_path / "blender.json"
    proc = subprocess.run([str(_blender_python()), str(ROOT / "tests" / "blender_client.py"),
                           str(out), str(report)], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    meshes = json.loads(report.read_text())["meshes"]
    seen = np.concatenate([np.array(m["world_vertices"]) for m in meshes])
    ours = np.concatenate([w for parts in world_geometry(out).values() for w, _, _ in parts])
    ours = ours[:, [0, 2, 1]] * [1, -1, 1]  # glTF Y-up -> Blender Z-up
    rest = np.concatenate([w for parts in world_geometry(src).values() for w, _, _ in parts])
    diag = np.linalg.norm(np.ptp(ours, axis=0))

    def gap(a, b):  # largest distance from a point of a to the nearest of b
        return max(np.linalg.norm(a[i:i + 256, None] - b[None], axis=2).min(1).max()
                   for i in range(0, len(a), 256))
    assert gap(seen, ours) <= 1e-6 * diag and gap(ours, seen) <= 1e-6 * diag
    assert gap(seen, rest[:, [0, 2, 1]] * [1, -1, 1]) > 1e-2 * diag  # not the rest pose


# ----------------------------------------------------------------------------- CLI, batch
def _control_points(path, out):
    """Six control points on the scene's extremes and a 'pull' deformation (JSON)."""
    pts = open_asset(path).points
    picks = [np.argmax(pts[:, 1]), np.argmin(pts[:, 1]), np.argmax(pts[:, 0]),
             np.argmin(pts[:, 0]), np.argmax(pts[:, 2]), np.argmin(pts[:, 2])]
    out.write_text(json.dumps({
        "control_points": [{"name": f"c{i}", "position": pts[j].tolist()}
                           for i, j in enumerate(picks)],
        "deformations": [{"name": "pull", "offsets": {"c0": [0.3, 0.8, 0.0],
                                                      "c2": [0.5, 0.0, 0.2]}}]}))
    return out


def test_cli_train_deform_preview(tmp_path, capsys):
    pytest.importorskip("torch")
    from neuralmls.cli import main
    src = write_scene(tmp_path / "src", "glb")
    cp = _control_points(src, tmp_path / "cp.json")
    rig = tmp_path / "r.rig"
    assert main(["train", str(src), "-c", str(cp), "-o", str(rig), "--steps", "40", "-q"]) == 0
    assert Rig.load(rig).manifest.get("space") == "world"
    out = tmp_path / "out" / "deformed.glb"
    out.parent.mkdir()
    assert main(["deform", str(rig), str(src), "-d", f"{cp}:pull", "-o", str(out),
                 "--prim", "/Root/Body"]) == 0
    text = capsys.readouterr().out
    assert "2 pieces" in text and "NORMAL value(s) refitted" in text
    assert errors(validate(out)) == []
    png = tmp_path / "p.png"
    assert main(["preview", str(rig), str(src), "-d", f"{cp}:pull", "-o", str(png), "-q"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a malformed scene: one line, exit 3, nothing written
    bad = tmp_path / "bad.glb"
    bad.write_bytes(src.read_bytes()[:100])
    capsys.readouterr()
    assert main(["deform", str(rig), str(bad), "-d", f"{cp}:pull", "-o",
                 str(tmp_path / "never.glb")]) == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith("neuralmls: error:") and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "never.glb").exists()
    # a USD-only option is refused for glTF
    assert main(["deform", str(rig), str(src), "-d", f"{cp}:pull", "-o",
                 str(tmp_path / "never.glb"), "--flatten"]) == 2


def test_batch_manifest_trains_and_deforms_a_scene(tmp_path, capsys):
    pytest.importorskip("torch")
    yaml = pytest.importorskip("yaml")
    pytest.importorskip("distributed")
    from neuralmls.cli import main
    src = write_scene(tmp_path / "scenes", "gltf")
    _control_points(src, tmp_path / "cp.json")
    (tmp_path / "jobs.yaml").write_text(yaml.safe_dump({"jobs": [
        {"train": {"asset": "scenes/scene.gltf", "control_points": "cp.json",
                   "output": "scene.rig", "steps": 40}},
        {"deform": {"rig": "scene.rig", "asset": "scenes/scene.gltf",
                    "deformation": "cp.json:pull", "temperature": [0.5, 1.0],
                    "output": "out/scene_T{temperature}.glb"}}]}))
    rc = main(["batch", str(tmp_path / "jobs.yaml"), "--workers", "1", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["succeeded"] == 3 and summary["failed"] == 0
    written = sorted((tmp_path / "out").glob("*.glb"))
    assert len(written) == 2
    for path in written:
        assert errors(validate(path)) == []
        assert np.abs(open_asset(path).points - open_asset(src).points).max() > 1e-2


def test_shared_textured_chair_converted_by_trimesh(scene, tmp_path):
    """A shared asset (chair_a: 4 materials, 2 JPEG textures) exported by trimesh's glTF
    exporter: deformed in world space, textures embedded and kept, validator-clean."""
    trimesh = pytest.importorskip("trimesh")
    from conftest import shape_dir
    _, _, rig, targets = scene
    obj = shape_dir("chair_a") / "model.obj"
    src = tmp_path / "chair.glb"
    trimesh.load(obj).export(src)
    assert errors(validate(src)) == []
    out = tmp_path / "out" / "chair.glb"
    out.parent.mkdir()
    report = deform_file(rig, src, targets, out)
    assert report.pieces == 4
    rest = open_asset(src).points
    np.testing.assert_allclose(open_asset(out).points, rig.deform(rest, targets), atol=2e-5)
    (a, da), (b, db) = load(out), load(src)
    assert len(a.images) == len(b.images) == 2
    for ia, ib in zip(a.images, b.images, strict=True):
        va, vb = a.bufferViews[ia.bufferView], b.bufferViews[ib.bufferView]
        assert (da[0][va.byteOffset:va.byteOffset + va.byteLength]
                == db[0][vb.byteOffset:vb.byteOffset + vb.byteLength])
    assert errors(validate(out)) == []
