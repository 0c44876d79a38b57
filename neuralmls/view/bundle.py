"""The files of one view, made in memory: the page, the rig's graphs, the asset.

``build_view(rig, asset)`` -> :class:`View`, whose ``files`` maps each URL path of the view
(``index.html``, ``view.json``, ``graphs/pose_rigid.onnx``, ``asset/model.mtl``, ...) to its
bytes. Nothing is written (:func:`write_export` writes a static folder of them).

- The page (``static/``, built from ``web/`` by esbuild at set-up or wheel build time):
  ``index.html``, ``viewer.js`` (the page with three.js), ``worker.js`` (onnxruntime-web
  on a slice of the points: the page runs one per core), ``ort/`` (onnxruntime-web's wasm
  build).
- The asset as the runtime reads it (``mesh.bin``: float32 points in the rig's space, in
  the order ``positions()`` and ``neuralmls deform`` use, then uint32 triangles), so every
  format shows; OBJ (with its MTL files and textures), PLY and glTF (with its buffers and
  images) are also served as they are, for three.js's loaders to show their materials.
- The rig's graphs, built as the portable ones are (:mod:`neuralmls.exporters.portable`):
  for each mode, ``prepare_<mode>`` (points, logits, T -> the rig's weights and the rest
  part of MLS: once per temperature and mode; the weights are also the heat map's) and
  ``pose_<mode>`` (the rest part, targets -> deformed, linear: once per pose); the two
  compute exactly what ``mls_<mode>`` does. And ``weights`` (the network) when the page
  evaluates the network itself; for larger meshes (more than
  :data:`PAGE_NETWORK_POINTS` points) the logits are computed here by the runtime and
  shipped as ``logits.bin`` with its sha256, which the page checks.
- ``view.json``: what the page needs to know (control points, defaults, each file's sha256,
  the poses of ``-d JSON[:NAME]``).
"""

import hashlib
import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path, PurePosixPath

import numpy as np

from neuralmls import __version__, service
from neuralmls.runtime.bounded_read import read_regular_file
from neuralmls.runtime.errors import (AssetError, DependencyError, OutputError, UsageError,
                                      require)

FORMAT = "neuralmls-view"
FORMAT_VERSION = 1
# a worker runs its whole slice of the points through the prepare and pose graphs at once up
# to this many points: onnxruntime-web pays per run and per node, and one run of 51k
# points measured faster than runs of 16k (docs/viewer.md)
VIEW_CHUNK_POINTS = 65_536
PAGE_NETWORK_POINTS = 20_000  # above this, the logits are precomputed (see docs/viewer.md)
LOGITS_CHOICES = ("auto", "page", "precomputed")
SHOWN_FILE_LIMIT = 1 << 30  # bytes of one asset file, material or texture served as it is
STATIC_FILES = ("index.html", "viewer.js", "worker.js", "ort/ort.wasm.min.mjs",
                "ort/ort-wasm-simd-threaded.mjs", "ort/ort-wasm-simd-threaded.wasm")
SHOWN_FORMATS = {"obj": "obj", "ply": "ply", "gltf": "gltf"}  # format name -> page loader
_MTL_MAPS = ("map_ka", "map_kd", "map_ks", "map_ke", "map_ns", "map_d", "map_bump", "bump",
             "disp", "decal", "norm", "map_pr", "map_pm", "map_ps", "refl")


@dataclass
class View:
    """files : {URL path: bytes}; meta : the contents of view.json; warnings : [str];
    inputs : the files it was made from (an export may replace none of them)"""

    files: dict
    meta: dict
    warnings: list = field(default_factory=list)
    inputs: list = field(default_factory=list)

    @property
    def total_bytes(self):
        return sum(len(b) for b in self.files.values())


def static_files():
    """{URL path: bytes} of the built page (package data), checked against build.json;
    UsageError saying how to build it when it is missing."""
    root = resources.files("neuralmls.view") / "static"
    try:
        build = json.loads((root / "build.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        raise DependencyError("the viewer's page is not built in this installation (from a "
                              "source checkout: `make web`, which needs node and npm; see "
                              "docs/viewer.md)") from None
    out = {}
    for rel in STATIC_FILES:
        data = (root / rel).read_bytes()
        if hashlib.sha256(data).hexdigest() != build["files"].get(rel):
            raise DependencyError(f"the viewer's page file {rel} does not match its build "
                                  "(rebuild it: `make web`)")
        out[rel] = data
    return out


def _portable():
    require("view needs onnx (pip install 'neuralmls[view]')", "onnx")
    from neuralmls.exporters import portable
    return portable


def _sha(data):
    return hashlib.sha256(data).hexdigest()


# --------------------------------------------------------------------------- asset files
def _inside(base, name):
    """The file ``name`` (as an asset names it) relative to ``base``, or None when it
    leaves ``base`` or is a URL: a view serves nothing outside the asset's folder."""
    name = name.strip().strip('"').replace("\\", "/")
    if not name or ":" in name.split("/")[0] or name.startswith("/"):
        return None
    rel = PurePosixPath(name)
    if ".." in rel.parts:
        return None
    path = base / Path(*rel.parts)
    try:
        if not path.resolve().is_relative_to(base.resolve()) or not path.is_file():
            return None
    except OSError:
        return None
    return rel.as_posix()


def _obj_references(data, base):
    """[(relative name, kind)] of an OBJ's MTL files and their textures."""
    out = []
    for line in data.decode("utf-8", "replace").splitlines():
        if line.startswith("mtllib"):
            rest = line[6:].strip()
            names = [rest] if _inside(base, rest) else rest.split()
            for name in names:
                rel = _inside(base, name)
                if rel:
                    out.append((rel, "mtl"))
    for rel, _ in list(out):
        text = (base / rel).read_bytes()[:SHOWN_FILE_LIMIT].decode("utf-8", "replace")
        for line in text.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0].lower() in _MTL_MAPS:
                tex = _inside(base, parts[-1])
                if tex:
                    out.append((tex, "texture"))
    return out


def _gltf_references(data, path):
    """[(relative name, kind)] of a .gltf's external buffers and images."""
    if path.suffix.lower() != ".gltf":
        return []
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return []
    out = []
    from urllib.parse import unquote
    for kind in ("buffers", "images"):
        for item in doc.get(kind, []) if isinstance(doc, dict) else []:
            uri = item.get("uri") if isinstance(item, dict) else None
            if isinstance(uri, str) and not uri.startswith("data:"):
                rel = _inside(path.parent, unquote(uri))
                if rel:
                    out.append((rel, kind[:-1]))
    return out


def shown_files(fmt_name, asset_path):
    """(display dict for view.json, {URL path: bytes}) of the files the page's three.js
    loaders read for this format; ({"kind": "buffers"}, {}) for the others."""
    kind = SHOWN_FORMATS.get(fmt_name)
    if kind is None:
        return {"kind": "buffers"}, {}
    path = Path(asset_path)
    data = read_regular_file(path, SHOWN_FILE_LIMIT, AssetError, "asset")
    files = {f"asset/{path.name}": data}
    refs = (_obj_references(data, path.parent) if kind == "obj"
            else _gltf_references(data, path) if kind == "gltf" else [])
    materials = []
    for rel, what in refs:
        url = f"asset/{rel}"
        if url in files:
            continue
        files[url] = read_regular_file(path.parent / rel, SHOWN_FILE_LIMIT, AssetError, what)
        if what == "mtl":
            materials.append(url)
    if kind == "obj" and not materials:  # nothing OBJLoader would add: the runtime's buffers
        return {"kind": "buffers"}, {}
    display = {"kind": kind, "file": f"asset/{path.name}", "materials": materials,
               "files": sorted(files)}
    return display, files


# --------------------------------------------------------------------------- poses
def poses_of(spec, rig):
    """(file name, [{"name", "targets"}], picked name or None) of ``-d JSON[:NAME]``."""
    from neuralmls.runtime.control_points import (load_control_points, load_deformation,
                                                  split_deformation_spec)
    path, name = split_deformation_spec(spec)
    cpf = load_control_points(path, require_points=False)
    if not cpf.deformations:
        raise UsageError(f"{path}: holds no deformations")
    # the checks of `neuralmls deform -d` (names, count, NAME), on the picked one or the first
    load_deformation(spec if name else f"{path}:{cpf.deformations[0].name}", rig.names,
                     rig.control_points)
    poses = [{"name": d.name, "targets": d.resolve(rig.names, rig.control_points, path).tolist()}
             for d in cpf.deformations]
    if name is None and len(poses) == 1:
        name = poses[0]["name"]
    return os.path.basename(path), poses, name


# --------------------------------------------------------------------------- the view
def _add_graphs(files, portable, manifest, model_bytes, rig, modes, page_network, where):
    """Add the view's ONNX graphs to ``files`` (a prepare and a pose graph per mode, and
    the weight network when the page runs it); returns their entries for view.json."""
    chosen = {}
    for m in modes:
        chosen[f"prepare_{m}"] = portable.prepare_graph(manifest, model_bytes, m,
                                                        anchors=rig.anchor_logits, where=where)
        chosen[f"pose_{m}"] = portable.pose_graph(manifest, m)
    if page_network:
        chosen["weights"] = portable.build_graphs(manifest, model_bytes, anchors=rig.anchor_logits,
                                                  modes=(), where=where)["weights"]
    graph_meta = {}
    for key, proto in chosen.items():
        data = proto.SerializeToString()
        url = f"graphs/{key}.onnx"
        files[url] = data
        graph_meta[key] = {"file": url, "sha256": _sha(data), "bytes": len(data),
                           "nodes": len(proto.graph.node)}
    return graph_meta


def build_view(rig_path, asset_path, deformation=None, logits="auto", modes=None,
               expect_sha256=None, options=None, progress=None):
    """Every file of the view of ``asset_path`` posed with the rig at ``rig_path``.

    deformation : ``JSON[:NAME]`` whose poses the page offers (NAME, or the only one: shown)
    logits : "auto" (precomputed above PAGE_NETWORK_POINTS points), "page" (the network
        runs in the page) or "precomputed"
    modes : MLS modes offered (default: all the portable graphs have)
    progress : optional callable(str), told of each step
    """
    if logits not in LOGITS_CHOICES:
        raise UsageError(f"logits must be one of {', '.join(LOGITS_CHOICES)}, got {logits!r}")
    say = progress or (lambda text: None)
    portable = _portable()
    from neuralmls.runtime.formats import format_for, open_asset
    from neuralmls.runtime.rig_format import read_rig
    page = static_files()
    rig = service.load_rig(rig_path, cache=False, expect_sha256=expect_sha256)
    modes = tuple(modes or portable.MODES)
    say(f"reading {asset_path}")
    fmt = format_for(asset_path)
    asset = open_asset(asset_path, options)
    if not asset.pieces or asset.points is None or not len(asset.points):
        raise AssetError(f"{asset_path}: nothing to deform ({asset.empty_reason or 'no points'})")
    points = np.ascontiguousarray(asset.points, dtype=np.float32)
    tris = np.ascontiguousarray(asset.triangles(), dtype=np.uint32).reshape(-1, 3)
    n = len(points)
    lo, hi = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
    diagonal = float(np.linalg.norm(hi - lo)) or 1.0

    say("building the portable graphs")
    manifest, model_bytes = read_rig(rig_path, expect_sha256=expect_sha256)
    page_network = logits == "page" or (logits == "auto" and n <= PAGE_NETWORK_POINTS)
    files = dict(page)
    graph_meta = _add_graphs(files, portable, manifest, model_bytes, rig, modes, page_network,
                             where=str(rig_path))
    mesh = points.astype("<f4").tobytes() + tris.astype("<u4").tobytes()
    files["mesh.bin"] = mesh
    logits_meta = None
    if not page_network:
        say(f"computing the weights of {n} points")
        values = np.ascontiguousarray(rig.logits(points.astype(np.float64)), dtype="<f4")
        files["logits.bin"] = values.tobytes()
        logits_meta = {"file": "logits.bin", "sha256": _sha(files["logits.bin"]),
                       "bytes": len(files["logits.bin"])}
    display, shown = shown_files(fmt.name, asset_path)
    files.update(shown)
    poses, pose, poses_file = [], None, None
    if deformation is not None:
        poses_file, poses, pose = poses_of(deformation, rig)
    defaults = manifest["defaults"]
    mode = defaults.get("mode", "rigid")
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "created_by": f"neuralmls {__version__}",
        "rig": {"file": Path(rig_path).name, "sha256": rig.sha256},
        "asset": {"name": Path(asset_path).name, "format": fmt.name, "points": n,
                  "triangles": len(tris), "diagonal": diagonal, "display": display,
                  "pieces": len(asset.pieces)},
        "mesh": {"file": "mesh.bin", "sha256": _sha(mesh)},
        "control_points": {"names": list(rig.names),
                           "positions": np.asarray(rig.control_points, dtype=np.float64).tolist()},
        "defaults": {"temperature": float(defaults["temperature"]),
                     "mode": mode if mode in modes else modes[0]},
        "modes": list(modes),
        "graphs": graph_meta,
        "chunk_points": portable.CHUNK_POINTS,
        # points per run of the prepare and pose graphs in a worker (docs/viewer.md)
        "mls_chunk_points": VIEW_CHUNK_POINTS,
        "logits": logits_meta,
        "poses": poses, "pose": pose, "poses_file": poses_file,
    }
    files["view.json"] = (json.dumps(meta, indent=1) + "\n").encode()
    warnings = list(asset.warnings) + [f"{piece}: {why}" for piece, why in asset.skipped]
    inputs = [str(rig_path), str(asset_path), *asset.inputs(),
              *(str(Path(asset_path).parent / Path(*PurePosixPath(url[len("asset/"):]).parts))
                for url in shown)]
    return View(files=files, meta=meta, warnings=warnings, inputs=inputs)


def write_export(view, folder, inputs=()):
    """Write the view's files as a static folder (created if missing, its parent must
    exist): each file atomically, view.json last, so a failure leaves no view.json naming
    a missing file; none of them may land on one of ``inputs`` (the rig, the asset and
    the files it names). Returns the number of bytes written."""
    from neuralmls.runtime.atomic_io import atomic_write_bytes, check_outputs
    out = Path(folder)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    if not out.parent.is_dir():
        raise OutputError(f"{out}: its parent folder does not exist")
    order = sorted(view.files, key=lambda p: p == "view.json")
    check_outputs([out / Path(*PurePosixPath(rel).parts) for rel in order], list(inputs))
    try:
        for rel in order:
            target = out / Path(*PurePosixPath(rel).parts)
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(target, view.files[rel])
    except OSError as exc:
        raise OutputError(f"{out}: cannot write the view ({exc.strerror})") from None
    return view.total_bytes
