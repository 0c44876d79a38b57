"""glTF 2.0 scenes: the node hierarchy in world space and the mesh primitives under it.

Nodes form trees (a node has at most one parent; roots are the scene's ``nodes``). The
scene read is the default one (``scene``), else every scene, else every root node. A
node's local matrix is its ``matrix`` (column-major, i.e. the row-vector matrix read row
by row) or T·R·S from ``translation``, ``rotation`` (x, y, z, w) and ``scale``; its world
matrix is local · parent's world (row-vector convention, :mod:`neuralmls.runtime.transforms`).

Each mesh primitive of each node is one piece, named by the node's path (node names,
``node<i>`` for unnamed ones) and the primitive: ``/Car/Wheel_FL/primitive0``.

Skinned meshes (a node with ``skin``) are displayed by linear blend skinning, and glTF
ignores the mesh node's own transform::

    x_w = x · Σ_k w_k (IBM_{j_k} · J_{j_k})      (row-vector convention)

x the mesh's (bind-space) point, IBM_j joint j's inverse bind matrix, J_j its node's
world matrix at rest (the nodes' own TRS, no animation), w_k the point's normalised
weights over every JOINTS_n/WEIGHTS_n set. The rig sees that rest display; results go
back through each point's blended matrix (:class:`..scene_common.SkinBinding`, the same math
as UsdSkel), so the written mesh, skinned at rest, is exactly the deformed one. Joints
and inverse bind matrices are kept: under an animation the deformation rides on the
bones.
"""

from dataclasses import dataclass, field

import numpy as np

from ...transforms import invertible, is_affine, to_world
from ..base import check_asset_points, fan_triangulate
from .document import FLOAT, WIDTHS
from ..scene_common import SkinBinding, selected as _selected

TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN = 4, 5, 6
GPU_INSTANCING = "EXT_mesh_gpu_instancing"


@dataclass
class MorphTarget:
    """One morph target of a primitive: {semantic: (accessor index, (n, 3) deltas)} for
    POSITION, NORMAL, TANGENT (others are kept as they are), and once deformed the
    target's fully morphed points (moved (n, 3), maps (n, 3, 3)) in the mesh's space."""

    deltas: dict
    result: tuple = None


@dataclass
class Piece:
    """One mesh primitive under one node.

    name : "/node/path/primitive<j>"; node, mesh, primitive : indices
    matrix : (4, 4) local-to-world (row-vector)
    position, normal, tangent : accessor indices (normal, tangent may be None)
    local : (n, 3) float64 rest points in the mesh's space
    normals : (n, 3) or None; tangents : (n, 4) or None (w the handedness)
    faces : (t, 3) int64 triangles for refitting normals, or None (points, lines)
    offset : first row of the piece in the asset's points
    result : (moved (n, 3), maps (n, 3, 3)) in the mesh's space once accepted
    skin : SkinBinding (per-point blended matrices) of a skinned mesh, else None
    targets : [MorphTarget] the primitive's morph targets
    """

    name: str
    node: int
    mesh: int
    primitive: int
    matrix: np.ndarray
    position: int
    normal: int
    tangent: int
    local: np.ndarray
    normals: np.ndarray
    tangents: np.ndarray
    faces: np.ndarray
    offset: int = 0
    result: tuple = None
    skin: SkinBinding = None
    targets: list = field(default_factory=list)

    def world(self, local=None):
        """World points (n, 3) of ``local`` (default: the rest points)."""
        local = self.local if local is None else local
        if self.skin is not None:
            return self.skin.to_world(local)
        return to_world(local, self.matrix)


def _numbers(doc, value, n, what):
    if not isinstance(value, list) or len(value) != n or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise doc.error(f"{what} must be {n} numbers")
    out = np.array(value, dtype=np.float64)
    if not np.isfinite(out).all():
        raise doc.error(f"{what} is not finite")
    return out


def node_matrix(doc, index, node):
    """(4, 4) row-vector local matrix of a node (``matrix`` or TRS)."""
    where = f"node {index}"
    if "matrix" in node:
        return _numbers(doc, node["matrix"], 16, f"{where}: matrix").reshape(4, 4)
    t = _numbers(doc, node.get("translation", [0, 0, 0]), 3, f"{where}: translation")
    x, y, z, w = _numbers(doc, node.get("rotation", [0, 0, 0, 1]), 4, f"{where}: rotation")
    s = _numbers(doc, node.get("scale", [1, 1, 1]), 3, f"{where}: scale")
    length = np.sqrt(x * x + y * y + z * z + w * w)
    if length < 1e-12:
        raise doc.error(f"{where}: rotation is a zero quaternion")
    x, y, z, w = x / length, y / length, z / length, w / length
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = s[:, None] * rot.T  # x_w = x · diag(s) · Rᵀ + t
    m[3, :3] = t
    return m


def scene_nodes(doc):
    """[(node index, path, world matrix (4, 4))] of the scene read, depth first."""
    nodes = doc.items("nodes")
    parent = [-1] * len(nodes)
    for i, node in enumerate(nodes):
        if not isinstance(node, dict):
            raise doc.error(f"node {i} is not an object")
        children = node.get("children", [])
        if not isinstance(children, list):
            raise doc.error(f"node {i}: children is not an array")
        for c in children:
            doc.item("nodes", c, f"node {i}: child")
            if parent[c] != -1 or c == i:
                raise doc.error(f"node {c} has more than one parent (nodes must form trees)")
            parent[c] = i
    scenes, scene = doc.items("scenes"), doc.raw.get("scene")
    if scene is not None:
        chosen = [doc.item("scenes", scene, "scene")]
    else:
        chosen = [doc.item("scenes", i) for i in range(len(scenes))]
    if chosen:
        roots = []
        for s in chosen:
            for r in s.get("nodes", []) if isinstance(s.get("nodes", []), list) else []:
                doc.item("nodes", r, "scene node")
                if parent[r] != -1:
                    raise doc.error(f"scene root node {r} has a parent")
                if r not in roots:
                    roots.append(r)
    else:
        roots = [i for i in range(len(nodes)) if parent[i] == -1]
    out, seen, paths = [], set(), set()
    stack = [(r, "", np.eye(4)) for r in reversed(roots)]
    while stack:
        i, parent_path, parent_world = stack.pop()
        if i in seen:
            continue
        seen.add(i)
        node = nodes[i]
        name = node.get("name")
        segment = (name.replace("/", "_") if isinstance(name, str) and name else f"node{i}")
        path = f"{parent_path}/{segment}"
        if path in paths:
            path = f"{path}#{i}"
        paths.add(path)
        world = node_matrix(doc, i, node) @ parent_world
        out.append((i, path, world))
        stack.extend((c, path, world) for c in reversed(node.get("children", [])))
    return out


def _float_attribute(doc, index, width, n, what):
    acc, dtype, w, _, _, _ = doc.accessor_layout(index)
    if acc.get("componentType") != FLOAT or w != width:
        kind = f"{acc.get('type')} of componentType {acc.get('componentType')}"
        raise doc.error(f"accessor {index} ({what}) is {kind}; only float "
                        f"{[k for k, v in WIDTHS.items() if v == width][0]} is supported "
                        "(quantized attributes, KHR_mesh_quantization, are not)")
    values = doc.read_accessor(index).astype(np.float64)
    if n is not None and len(values) != n:
        raise doc.error(f"accessor {index} ({what}) has {len(values)} elements for {n} points")
    if not np.isfinite(values).all():
        raise doc.error(f"accessor {index} ({what}) holds NaN or infinite values")
    return values


def primitive_faces(doc, prim, n, where):
    """(t, 3) int64 triangles of a triangle primitive (strips and fans triangulated),
    None for points and lines."""
    mode = prim.get("mode", TRIANGLES)
    if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode <= 6:
        raise doc.error(f"{where}: unknown mode {mode!r}")
    if mode < TRIANGLES:
        return None
    if "indices" in prim:
        acc, dtype, width, _, _, _ = doc.accessor_layout(prim["indices"])
        if width != 1 or dtype.kind != "u":
            raise doc.error(f"{where}: indices accessor {prim['indices']} is not unsigned "
                            "integer SCALAR")
        idx = doc.read_accessor(prim["indices"])[:, 0].astype(np.int64)
        if idx.size and idx.max() >= n:
            raise doc.error(f"{where}: index {int(idx.max())} is out of range ({n} points)")
    else:
        idx = np.arange(n, dtype=np.int64)
    if mode == TRIANGLES:
        return idx[:len(idx) // 3 * 3].reshape(-1, 3)
    if len(idx) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    k = np.arange(len(idx) - 2)
    if mode == TRIANGLE_FAN:
        return fan_triangulate([len(idx)], idx)
    even = (k % 2 == 0)[:, None]  # strips alternate their winding
    return np.where(even, np.stack([idx[k], idx[k + 1], idx[k + 2]], 1),
                    np.stack([idx[k + 1], idx[k], idx[k + 2]], 1))


def collect_pieces(doc, patterns):
    """(pieces [Piece], skipped [(name, reason)]) of the scene (see module docstring).
    Refused in one line (AssetError): GPU instancing, malformed skins or targets."""
    pieces, skipped, offset = [], [], 0
    nodes = scene_nodes(doc)
    worlds = {i: world for i, _, world in nodes}
    for node_index, path, world in nodes:
        node = doc.raw["nodes"][node_index]
        if "mesh" not in node or not _selected(path, patterns):
            continue
        mesh_index = node["mesh"]
        mesh = doc.item("meshes", mesh_index, f"node {node_index}: mesh")
        prims = mesh.get("primitives")
        if not isinstance(prims, list) or not prims:
            raise doc.error(f"mesh {mesh_index} has no primitives")
        if GPU_INSTANCING in (node.get("extensions") or {}):
            raise doc.error(f"{path}: {GPU_INSTANCING} instances are not supported")
        for j, prim in enumerate(prims):
            name = f"{path}/primitive{j}"
            where = f"mesh {mesh_index} primitive {j}"
            if not isinstance(prim, dict) or not isinstance(prim.get("attributes"), dict):
                raise doc.error(f"{where} has no attributes object")
            attrs = prim["attributes"]
            if "POSITION" not in attrs:
                skipped.append((name, "no POSITION attribute"))
                continue
            if "skin" not in node and not invertible(world):
                skipped.append((name, "non-invertible node transform"))
                continue
            local = _float_attribute(doc, attrs["POSITION"], 3, None, f"{where} POSITION")
            n = len(local)
            skin = (skin_binding(doc, node_index, node, attrs, n, worlds, name, where)
                    if "skin" in node else None)
            normal, tangent = attrs.get("NORMAL"), attrs.get("TANGENT")
            normals = (_float_attribute(doc, normal, 3, n, f"{where} NORMAL")
                       if normal is not None else None)
            tangents = (_float_attribute(doc, tangent, 4, n, f"{where} TANGENT")
                        if tangent is not None else None)
            faces = primitive_faces(doc, prim, n, where)
            piece = Piece(name, node_index, mesh_index, j, world, attrs["POSITION"], normal,
                          tangent, local, normals, tangents, faces, offset, skin=skin,
                          targets=morph_targets(doc, prim, n, where))
            check_asset_points(piece.world(), f"{doc.path}: {name}")
            pieces.append(piece)
            offset += n
    return pieces, skipped


def _joint_sets(doc, attrs, n, where):
    """(joints (n, m) int64, weights (n, m) float64) over every JOINTS_k/WEIGHTS_k pair."""
    joints, weights, k = [], [], 0
    while f"JOINTS_{k}" in attrs:
        if f"WEIGHTS_{k}" not in attrs:
            raise doc.error(f"{where}: JOINTS_{k} without WEIGHTS_{k}")
        acc, dtype, width, _, _, _ = doc.accessor_layout(attrs[f"JOINTS_{k}"])
        if width != 4 or dtype.kind != "u" or dtype.itemsize > 2:
            raise doc.error(f"{where}: JOINTS_{k} is not unsigned byte/short VEC4")
        j = doc.read_accessor(attrs[f"JOINTS_{k}"]).astype(np.int64)
        acc, dtype, width, _, _, _ = doc.accessor_layout(attrs[f"WEIGHTS_{k}"])
        if width != 4 or not (dtype.kind == "f" or (dtype.kind == "u" and dtype.itemsize <= 2
                                                    and acc.get("normalized") is True)):
            raise doc.error(f"{where}: WEIGHTS_{k} is not float or normalized unsigned "
                            "byte/short VEC4")
        w = doc.read_accessor(attrs[f"WEIGHTS_{k}"]).astype(np.float64)
        if dtype.kind == "u":
            w /= np.iinfo(dtype).max
        if len(j) != n or len(w) != n:
            raise doc.error(f"{where}: JOINTS_{k}/WEIGHTS_{k} do not have one value per point")
        joints.append(j)
        weights.append(w)
        k += 1
    if not joints:
        raise doc.error(f"{where}: a skinned mesh without JOINTS_0/WEIGHTS_0")
    return np.concatenate(joints, axis=1), np.concatenate(weights, axis=1)


def skin_binding(doc, node_index, node, attrs, n, worlds, name, where):
    """The per-point blended skinning matrices of a skinned primitive (module docstring)."""
    skin_index = node["skin"]
    skin = doc.item("skins", skin_index, f"node {node_index}: skin")
    joints = skin.get("joints")
    if not isinstance(joints, list) or not joints:
        raise doc.error(f"skin {skin_index} has no joints")
    for j in joints:
        doc.item("nodes", j, f"skin {skin_index}: joint")
        if j not in worlds:
            raise doc.error(f"skin {skin_index}: joint node {j} is not in the scene")
    if "inverseBindMatrices" in skin:
        index = skin["inverseBindMatrices"]
        acc, dtype, width, _, _, _ = doc.accessor_layout(index)
        if acc.get("componentType") != FLOAT or width != 16:
            raise doc.error(f"skin {skin_index}: inverseBindMatrices is not float MAT4")
        ibm = doc.read_accessor(index).astype(np.float64)
        if len(ibm) < len(joints) or not np.isfinite(ibm).all():
            raise doc.error(f"skin {skin_index}: inverseBindMatrices holds {len(ibm)} finite "
                            f"matrices for {len(joints)} joints")
        ibm = ibm[:len(joints)].reshape(-1, 4, 4)  # column-major = row-vector rows
    else:
        ibm = np.broadcast_to(np.eye(4), (len(joints), 4, 4))
    per_joint = ibm @ np.stack([worlds[j] for j in joints])
    if not all(is_affine(m) for m in per_joint):
        raise doc.error(f"skin {skin_index}: a joint matrix is projective")
    joint, weight = _joint_sets(doc, attrs, n, where)
    if joint.max(initial=0) >= len(joints):
        raise doc.error(f"{where}: joint index {int(joint.max())} is out of range "
                        f"(skin {skin_index} has {len(joints)} joints)")
    if not np.isfinite(weight).all() or (weight < 0).any():
        raise doc.error(f"{where}: joint weights must be finite and non-negative")
    total = weight.sum(axis=1)
    if (total <= 0).any():
        raise doc.error(f"{where}: {int((total <= 0).sum())} point(s) have no joint weight")
    weight = weight / total[:, None]
    blended = np.zeros((n, 4, 4))
    for k in range(joint.shape[1]):  # a few influence slots; each a (n, 4, 4) blend step
        blended += weight[:, k, None, None] * per_joint[joint[:, k]]
    return SkinBinding(path=name, skeleton=f"skin {skin_index}", lin=blended[:, :3, :3],
                       offset=blended[:, 3, :3])


def morph_targets(doc, prim, n, where):
    """[MorphTarget] of a primitive (float VEC3 deltas, sparse ones densified)."""
    targets = prim.get("targets", [])
    if not isinstance(targets, list):
        raise doc.error(f"{where}: targets is not an array")
    out = []
    for t, target in enumerate(targets):
        if not isinstance(target, dict):
            raise doc.error(f"{where}: target {t} is not an object")
        out.append(MorphTarget({sem: (target[sem], _float_attribute(
            doc, target[sem], 3, n, f"{where} target {t} {sem}"))
            for sem in ("POSITION", "NORMAL", "TANGENT") if sem in target}))
    return out
