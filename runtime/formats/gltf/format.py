"""glTF 2.0 (``.gltf``, ``.glb``): every mesh primitive under the node hierarchy, in world
space, written back as a glTF of the same kind with everything else kept.

Geometry
    Each primitive of each node of the default scene (else of every scene) is a piece
    (:mod:`.gltf_scene`); ``--prim`` patterns select node paths (a pattern matching an
    ancestor selects its subtree). ``POSITION`` goes to world space through the node's
    world matrix (the rig's space is the scene's world space) and back through its inverse.
Output
    The input's JSON with only these changes: ``POSITION``, ``NORMAL`` and ``TANGENT``
    rewritten (in place in their buffer views, interleaved or not), ``POSITION`` min/max
    (and any other rewritten accessor's) updated, ``asset.extras.neuralmls`` recording the
    rig and settings. Materials, textures, images, UVs, colours, joints/weights, skins,
    animations, cameras, extensions, extras and node transforms are untouched. Normals
    are refitted to the deformed faces where the primitive has triangles (strips and fans
    triangulated; vertices with the same rest position and normal are one group, so UV
    seams stay closed), else follow the deformation's Jacobian (points, lines). Tangents
    turn with the surface: the MLS rotation, then the rotation that takes that normal to
    the refitted one; ``w`` (handedness) is kept.
Shared data
    A mesh used by several nodes, or an accessor used by several primitives, is written
    once where every user's result is the same; a user whose result differs gets its own
    copy of the accessor (a new buffer view at the end of buffer 0), and a node that
    shares its mesh with another gets its own copy of the mesh. A sparse accessor that is
    rewritten becomes a dense one.
Buffers and files
    A ``.glb`` keeps its binary chunk. A rewritten external buffer is written beside the
    output as ``<output stem>.bin`` (``<stem>_<i>.bin`` for more than one), a rewritten
    ``data:`` buffer stays a ``data:`` URI. When the output goes to another folder, the
    external images and unchanged buffers it names are copied beside it under the same
    relative URIs (so the output resolves them, and is itself readable here: URIs may
    not leave a file's folder). All files appear together or none.
Skinned meshes
    Deformed where glTF displays them at rest, through their joints (the node's own
    transform is ignored, as glTF does), and written back through each point's blended
    skinning matrix; joints, inverse bind matrices, weights and animations are kept
    (:mod:`.gltf_scene`).
Morph targets
    Each target's fully morphed shape (base + its POSITION deltas) is deformed too, and
    its deltas become (deformed morphed shape - deformed base), its NORMAL/TANGENT deltas
    likewise from the refitted normals and turned tangents: exact at weights 0 and 1, and
    linear between, as glTF blends. The rig sees the base shape (weights 0).
Refused in one line (exit 3)
    Draco and meshopt compression, EXT_mesh_gpu_instancing,
    quantized (non-float) POSITION/NORMAL/TANGENT, and any malformed container, index,
    offset, count or URI (:mod:`.gltf_document`).
"""

import contextlib
import copy
import filecmp
import shutil
from pathlib import Path

import numpy as np

from ...atomic_io import atomic_path, check_not_input
from ...errors import OutputError
from ...mls import transform_normals
from ...normals import _unit, fitted_mesh_normals, minimal_rotation_apply, value_groups
from ...transforms import maps_to_local, nearest_rotation, to_local
from ..base import ALL_MAPS, NOTHING, Asset, Format, Needs, Sample
from .document import ARRAY_BUFFER, FLOAT, data_uri, glb_bytes, load_document
from .scene import collect_pieces
from ..scene_common import PRIM, invertible_rows

SUFFIXES = (".gltf", ".glb")


class GltfAsset(Asset):
    """A glTF scene: one piece per mesh primitive under each node (module docstring)."""

    def __init__(self, path, options):
        super().__init__(path=str(path))
        self.doc = load_document(path)
        self.parts, self.skipped = collect_pieces(self.doc, options.prims)
        self.pieces = [p.name for p in self.parts]
        self.points = (np.concatenate([p.world() for p in self.parts]) if self.parts
                       else np.zeros((0, 3)))
        if not self.parts:
            self.empty_reason = (f"{path}: no mesh primitive "
                                 + ("matches the --prim patterns" if options.prims
                                    else "with POSITION in the scene"))
            self.warnings.append(self.empty_reason.split(": ", 1)[1]
                                 + "; the output is the input with nothing deformed")
        self.duplicated = []

    def triangles(self):
        tris = [p.faces + p.offset for p in self.parts if p.faces is not None]
        return np.concatenate(tris) if tris else np.zeros((0, 3), dtype=np.int64)

    def inputs(self):
        files = [self.path] + [str(p) for p in self.doc.buffer_files.values()]
        return files + [str(p) for p in self.doc.image_files() if p.is_file()]

    def samples(self, time=None):
        for part in self.parts:
            world = part.world()
            # maps turn normals and tangents; a primitive without faces: the Jacobian's
            maps = ALL_MAPS if part.normals is not None or part.tangents is not None else NOTHING
            needs = (Needs.jacobian(_world_normals(part))
                     if part.faces is None and part.normals is not None else maps)
            yield Sample(part.name, None, world, lambda m, lin, part=part: self._accept(
                part, part, part.local, m, lin), needs=needs)
            for t, target in enumerate(part.targets):
                if "POSITION" not in target.deltas:
                    continue  # the target moves no point: the base result serves
                morphed = part.local + target.deltas["POSITION"][1]
                yield Sample(f"{part.name}/target{t}", None, part.world(morphed),
                             lambda m, lin, part=part, target=target, morphed=morphed:
                             self._accept(part, target, morphed, m, lin), needs=maps)

    def _accept(self, part, into, rest, moved, maps):
        """Results back into the mesh's space, set as ``into.result``: through the node's
        inverse, or each point's blended skinning matrix (points with a singular one stay
        at ``rest``, with a warning). ``maps`` is None for pieces without normals."""
        if part.skin is None:
            into.result = (to_local(moved, part.matrix),
                           None if maps is None else maps_to_local(maps, part.matrix))
            return
        local, ok = part.skin.to_bind(moved)
        if not ok.all():
            local[~ok] = rest[~ok]
            self.warnings.append(f"{part.name}: {int((~ok).sum())} point(s) with a singular "
                                 "skinning matrix kept at rest")
        into.result = (local, None if maps is None else part.skin.maps_to_bind(maps))

    # ------------------------------------------------------------------ writing
    def write(self, output, info):
        output = Path(output)
        writer = _Writer(self.doc)
        writer.keep(self.parts)
        refitted = morphed = 0
        for part in self.parts:
            if part.result is None:
                continue
            moved, maps = part.result
            normals = _deformed_normals(part, part.local, part.normals, moved, maps)
            writer.put(part, ("attributes", "POSITION"), part.position, moved)
            if normals is not None:
                writer.put(part, ("attributes", "NORMAL"), part.normal, normals)
                refitted += len(normals)
            tangents = None
            if part.tangents is not None:
                tangents = _deformed_tangents(part.tangents, part.normals, maps, normals)
                writer.put(part, ("attributes", "TANGENT"), part.tangent, tangents)
            for t, target in enumerate(part.targets):
                for sem, (index, values) in _target_deltas(part, target, moved, normals,
                                                           tangents).items():
                    writer.put(part, ("targets", t, sem), index, values)
                morphed += 1
        meta = {key: info[key] for key in ("rig_sha256", "rig", "temperature", "mode")}
        asset = writer.raw.setdefault("asset", {})
        extras = asset.get("extras") if isinstance(asset.get("extras"), dict) else {}
        asset["extras"] = dict(extras, neuralmls=meta)
        notes = writer.save(output)
        self.duplicated = writer.duplicated
        if refitted:
            notes.insert(0, f"{refitted} NORMAL value(s) refitted to the deformed surface")
        if morphed:
            notes.append(f"{morphed} morph target(s) deformed: each fully morphed shape "
                         "through the deformation (exact at weights 0 and 1)")
        if self.duplicated:
            notes.append(f"{len(self.duplicated)} accessor(s) shared by primitives that deform "
                         "differently were duplicated (e.g. a mesh used by two nodes)")
        return notes

    def details(self):
        return {"glb": self.doc.glb, "duplicated_accessors": list(self.duplicated)}

    def describe(self):
        return "GLB" if self.doc.glb else "glTF"

    def pose(self):
        skinned = sum(p.skin is not None for p in self.parts)
        if not skinned:
            return None
        return (f"rest pose: {skinned} skinned primitive(s) through their joints' node "
                "transforms, not an animation's pose")


def _world_normals(part):
    """(n, 3) rest normals of a faceless piece in world space (normals go by A⁻ᵀ)."""
    if part.skin is None:
        return part.normals @ np.linalg.inv(part.matrix[:3, :3].T)
    lin = part.skin.lin  # row-vector: n_w = n · (Lᵀ)⁻¹ per point
    ok = invertible_rows(lin)
    out = part.normals.copy()
    out[ok] = np.linalg.solve(lin[ok], part.normals[ok][:, :, None])[:, :, 0]
    return out


def _deformed_normals(part, rest, rest_normals, moved, maps):
    """(n, 3) unit normals of the deformed piece (points ``rest`` -> ``moved``, in its
    mesh space), or None without normals."""
    if rest_normals is None:
        return None
    if maps is None:
        return rest_normals
    rotated = transform_normals(rest_normals, maps)
    if part.faces is None or not len(part.faces):
        return rotated
    groups = value_groups(np.column_stack([rest, rest_normals]))
    faces = part.faces.reshape(-1)
    return fitted_mesh_normals(rest_normals, groups, groups[faces],
                               np.full(len(part.faces), 3), faces, rest, moved, rotated)


def _target_deltas(part, target, moved, normals, tangents):
    """{semantic: (accessor, (n, 3) deltas)} of a deformed morph target: the fully morphed
    shape deformed, minus the deformed base (positions, refitted normals, tangents)."""
    t_moved, t_maps = target.result if target.result is not None else part.result
    rest = part.local + (target.deltas["POSITION"][1] if "POSITION" in target.deltas else 0)
    out = {}
    if "POSITION" in target.deltas:
        out["POSITION"] = (target.deltas["POSITION"][0], t_moved - moved)
    t_normals = morphed_normals = None
    if part.normals is not None:
        morphed_normals = part.normals + (target.deltas["NORMAL"][1]
                                          if "NORMAL" in target.deltas else 0)
        t_normals = _deformed_normals(part, rest, morphed_normals, t_moved, t_maps)
        if "NORMAL" in target.deltas:
            out["NORMAL"] = (target.deltas["NORMAL"][0], t_normals - normals)
    if "TANGENT" in target.deltas and tangents is not None:
        morphed = part.tangents.copy()
        morphed[:, :3] += target.deltas["TANGENT"][1]
        t_tangents = _deformed_tangents(morphed, morphed_normals, t_maps, t_normals)
        out["TANGENT"] = (target.deltas["TANGENT"][0], t_tangents[:, :3] - tangents[:, :3])
    return out


def _deformed_tangents(tangents, rest_normals, maps, normals):
    """(n, 4) tangents: xyz turned by the MLS rotation, then by the minimal rotation from
    the MLS-rotated normal to the refitted one; w kept."""
    t = tangents.copy()
    if maps is None:
        return t
    rot = nearest_rotation(maps)
    xyz = np.einsum("nij,nj->ni", rot, t[:, :3])
    if normals is not None:
        n1 = _unit(np.einsum("nij,nj->ni", rot, rest_normals))
        n2 = _unit(normals)
        ok = ((np.einsum("ij,ij->i", n1, n2) > -0.999) & (np.abs(n1).sum(1) > 0)
              & (np.abs(n2).sum(1) > 0))
        xyz[ok] = minimal_rotation_apply(n1[ok], n2[ok], xyz[ok])
    unit = _unit(xyz)
    t[:, :3] = np.where((np.abs(unit).sum(1) > 0)[:, None], unit, t[:, :3])
    return t


class _Writer:
    """The output's JSON and buffers, built from the document by :meth:`put` calls."""

    def __init__(self, doc):
        self.doc = doc
        self.raw = copy.deepcopy(doc.raw)
        self.data = {}  # buffer index -> bytearray (copied on first change)
        self.written = {}  # accessor index -> the float32 values written there
        self.mesh_of = {}  # node index -> its own mesh index (clones)
        self.users = {}  # mesh index -> how many nodes use it
        for node in doc.items("nodes"):
            if isinstance(node, dict) and isinstance(node.get("mesh"), int):
                self.users[node["mesh"]] = self.users.get(node["mesh"], 0) + 1
        self.duplicated = []

    def keep(self, parts):
        """Hold the rest values of every accessor a primitive that is not deformed uses
        (an unselected node, a node outside the scene), so a deformed user of the same
        accessor gets its own copy."""
        deformed = {p.node for p in parts}
        for i, node in enumerate(self.doc.items("nodes")):
            if not isinstance(node, dict) or "mesh" not in node or i in deformed:
                continue
            mesh = self.doc.item("meshes", node["mesh"], f"node {i}: mesh")
            for prim in mesh.get("primitives") or []:
                attrs = prim.get("attributes") if isinstance(prim, dict) else None
                targets = prim.get("targets") if isinstance(prim, dict) else None
                for slots in [attrs] + (targets if isinstance(targets, list) else []):
                    for semantic in ("POSITION", "NORMAL", "TANGENT"):
                        index = slots.get(semantic) if isinstance(slots, dict) else None
                        if index is not None and index not in self.written:
                            self.written[index] = self.doc.read_accessor(index).astype(
                                np.float32)

    def _buffer(self, index):
        if index not in self.data:
            self.data[index] = bytearray(self.doc.buffers[index])
        return self.data[index]

    def _slot(self, part, where, index):
        """Point ``where`` (("attributes", semantic) or ("targets", t, semantic)) of the
        node's own copy of the primitive at accessor ``index``."""
        obj = self._primitive(part, clone=True)
        for key in where[:-1]:
            obj = obj[key]
        obj[where[-1]] = index

    def _primitive(self, part, clone):
        """The primitive's JSON for this node; ``clone``: the node's own mesh copy."""
        nodes = self.raw["nodes"]
        mesh = self.mesh_of.get(part.node, nodes[part.node]["mesh"])
        if clone and part.node not in self.mesh_of and self.users.get(part.mesh, 0) > 1:
            self.raw["meshes"].append(copy.deepcopy(self.raw["meshes"][part.mesh]))
            mesh = len(self.raw["meshes"]) - 1
            self.mesh_of[part.node] = mesh
            nodes[part.node]["mesh"] = mesh
        return self.raw["meshes"][mesh]["primitives"][part.primitive]

    def put(self, part, where, index, values):
        """Write ``values`` (n, w) as accessor ``index``, found at ``where`` in ``part``'s
        primitive (("attributes", semantic) or ("targets", t, semantic))."""
        semantic = where[-1]
        values = np.ascontiguousarray(values, dtype=np.float32)
        if index in self.written:
            if np.array_equal(self.written[index], values):
                return  # the same result for every user: written once
            self._slot(part, where, self._append_accessor(index, values))
            self.duplicated.append(f"{part.name} {' '.join(map(str, where[1:]))}")
            return
        self.written[index] = values
        acc, dtype, width, buffer, start, stride = self.doc.accessor_layout(index)
        out = self.raw["accessors"][index]
        if buffer is None or "sparse" in acc:
            self._dense(out, values)
        else:
            view = np.ndarray(values.shape, dtype=np.float32, buffer=self._buffer(buffer),
                              offset=start, strides=(stride, 4))
            view[:] = values
        _set_bounds(out, values, semantic == "POSITION")

    def _dense(self, acc, values):
        """Point accessor JSON ``acc`` at a new tightly packed buffer view of ``values``."""
        if not self.raw.get("buffers"):
            self.raw["buffers"] = [{"byteLength": 0}]
            self.data[0] = bytearray()
        blob = self._buffer(0)
        blob.extend(b"\0" * (-len(blob) % 4))
        view = {"buffer": 0, "byteOffset": len(blob), "byteLength": values.nbytes,
                "target": ARRAY_BUFFER}
        blob.extend(values.tobytes())
        self.raw.setdefault("bufferViews", []).append(view)
        acc["bufferView"] = len(self.raw["bufferViews"]) - 1
        acc.pop("byteOffset", None)
        acc.pop("sparse", None)
        acc["componentType"] = FLOAT

    def _append_accessor(self, index, values):
        acc = copy.deepcopy(self.doc.raw["accessors"][index])
        self._dense(acc, values)
        _set_bounds(acc, values, "min" in acc)
        self.raw["accessors"].append(acc)
        return len(self.raw["accessors"]) - 1

    # ------------------------------------------------------------------ files
    def save(self, output):
        """Write the output and its side files atomically; returns notes."""
        doc, notes = self.doc, []
        folder = output.resolve().parent
        same_folder = folder == doc.folder
        glb = output.suffix.lower() == ".glb"
        files, copies, blob = {}, {}, None
        rewritten_files = [i for i in doc.buffer_files if i in self.data]
        for i, buf in enumerate(self.raw.get("buffers", [])):
            changed = i in self.data
            data = self.data[i] if changed else doc.buffers[i]
            if changed:
                buf["byteLength"] = len(data)
            uri = buf.get("uri")
            if uri is None and glb and i == 0:
                blob = data
            elif uri is None or (changed and i in doc.buffer_files):
                name = (f"{output.stem}.bin" if uri is None or len(rewritten_files) < 2
                        else f"{output.stem}_{i}.bin")
                files[folder / name] = bytes(data)
                buf["uri"] = name
                notes.append(f"buffer {i} written to {folder / name}")
            elif changed:  # a data: URI
                buf["uri"] = data_uri(data)
            elif not same_folder and i in doc.buffer_files:
                copies[folder / doc.buffer_files[i].relative_to(doc.folder)] = doc.buffer_files[i]
        if not same_folder:
            for source in doc.image_files():
                if source.is_file():
                    copies[folder / source.relative_to(doc.folder)] = source
                else:
                    notes.append(f"image {source} not found; its uri is kept")
        copies = {dst: src for dst, src in copies.items()
                  if not (dst.is_file() and filecmp.cmp(dst, src, shallow=False))}
        inputs = [str(doc.path)] + [str(p) for p in doc.buffer_files.values()] + [
            str(p) for p in doc.image_files()]
        for side in list(files) + list(copies):
            check_not_input(side, inputs + [str(output)])
            if side in copies and side.exists():
                raise OutputError(f"{side}: would replace a different file of that name "
                                  "(the output names it); write the output to another folder")
        payload = (glb_bytes(self.raw, blob) if glb
                   else _json_bytes(self.raw))
        with contextlib.ExitStack() as stack:  # all files appear together, or none
            for side, data in files.items():
                stack.enter_context(atomic_path(side)).write_bytes(data)
            for side, source in copies.items():
                side.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(source, stack.enter_context(atomic_path(side)))
            stack.enter_context(atomic_path(output)).write_bytes(payload)
        if copies:
            notes.append(f"{len(copies)} external file(s) (images, buffers) copied beside the "
                         f"output under the same relative URIs: "
                         f"{', '.join(sorted(str(p.relative_to(folder)) for p in copies))}")
        return notes



def _json_bytes(raw):
    import json
    return json.dumps(raw, indent=1, ensure_ascii=False).encode("utf-8")


def _set_bounds(acc, values, required):
    """Accessor min/max from the float32 values written (required for POSITION)."""
    if required or "min" in acc or "max" in acc:
        acc["min"] = [float(v) for v in values.min(axis=0)]
        acc["max"] = [float(v) for v in values.max(axis=0)]


FORMAT = Format("gltf", SUFFIXES, GltfAsset, declares=(PRIM,), space="world")
