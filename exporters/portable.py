"""Portable rigs: a rig's whole deformation as standard ONNX graphs, and their export.

``export_portable(rig, folder)`` writes, for a rig package:

- ``weights.onnx``: points, temperature -> weights (with the rig's lock), logits (raw);
- ``mls_<mode>.onnx``: points, logits, targets, temperature -> deformed, linear, for a
  host that poses one asset many times (the network runs once, its logits are kept);
- ``deform_<mode>.onnx``: points, targets, temperature -> deformed, linear;
- ``portable.json``: control-point names and positions, defaults, the rig's digest and
  each graph's file, sha256, node count and signature.

for each mode of :data:`MODES`. The graphs use opset 17 of the default domain only (no
custom operators, no SVD, no Loop), N is their only dynamic dimension, and every one
passes ``onnx.checker.check_model(full_check=True)`` and the runtime's graph profile
(:mod:`neuralmls.runtime.graph_check`) before anything is written. ``linear`` is the
per-point linear part of the map (rotation, s·R or the affine matrix), what a host needs
to carry normals (n' ∝ L⁻ᵀ n). Inside, MLS runs in float64 (:mod:`.portable_graph`);
inputs and outputs are float32.
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

from neuralmls import __version__
from neuralmls.runtime.atomic_io import atomic_write_bytes, atomic_write_text, check_outputs
from neuralmls.runtime.errors import OutputError, RigError
from neuralmls.runtime.graph_check import GraphRejected, check_graph, check_portable_graph
from neuralmls.runtime.rig_format import (MLS_MODES, manifest_lock, manifest_lock_radius,
                                          package_digest, read_rig)
from neuralmls.runtime.signature import (INPUT_POINTS, INPUT_TEMPERATURE, OUTPUT_LOGITS,
                                         OUTPUT_WEIGHTS)

from .onnx_graph import OPSET
from .portable_graph import (GraphBuilder, mls_nodes, mls_pose_nodes, mls_rest_nodes,
                             rest_term_count, weights_nodes)

FORMAT = "neuralmls-portable"
FORMAT_VERSION = 1
METADATA = "portable.json"
INPUT_LOGITS = OUTPUT_LOGITS
INPUT_TARGETS = "targets"
OUTPUT_DEFORMED = "deformed"
OUTPUT_LINEAR = "linear"
MODES = MLS_MODES
CHUNK_POINTS = 4096  # points per run of weights / deform graphs (the hidden layers stay in cache)
MLS_CHUNK_POINTS = 16384  # points per run of an mls graph (no network: larger runs pay less per node)
_TYPE_NAMES = {TensorProto.FLOAT: "float32", TensorProto.DOUBLE: "float64"}


def graph_files(modes=MODES):
    """{graph key: file name} of an export."""
    files = {"weights": "weights.onnx"}
    for mode in modes:
        files[f"mls_{mode}"] = f"mls_{mode}.onnx"
        files[f"deform_{mode}"] = f"deform_{mode}.onnx"
    return files


def rig_lock(manifest, anchor_logits, where="<rig>"):
    """The lock as :func:`portable_graph.weights_nodes` takes it, or None."""
    cps = np.asarray(manifest["control_points"]["positions"], dtype=np.float64)
    blend = manifest_lock(manifest, where)
    if blend is not None:
        if anchor_logits is None:
            raise ValueError("a blend lock needs the rig's anchor logits")
        return {"form": "blend", "control_points": cps, "radius": np.asarray(blend[1]),
                "anchor_logits": np.asarray(anchor_logits, dtype=np.float64),
                "default_temperature": float(manifest["defaults"]["temperature"])}
    singular = manifest_lock_radius(manifest, where)
    if singular is not None and (singular > 0).any():
        return {"form": "singular", "control_points": cps, "radius": np.asarray(singular)}
    return None


def anchor_logits(model_bytes, control_points):
    """(k, k) float64: the network's logits at the control points, computed as the
    runtime's onnxruntime engine computes the blend lock's L (float32 points, one run)."""
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.log_severity_level = 4
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(model_bytes, sess_options=opts,
                                   providers=["CPUExecutionProvider"])
    pts = np.ascontiguousarray(np.asarray(control_points, dtype=np.float32).reshape(-1, 3))
    out = session.run([OUTPUT_LOGITS], {INPUT_POINTS: pts,
                                        INPUT_TEMPERATURE: np.array(1.0, dtype=np.float32)})[0]
    return out.astype(np.float64)


# --------------------------------------------------------------------------- graphs
def _network(model_bytes, where):
    """The rig's network nodes and initializers without its softmax head (logits only)."""
    model = onnx.load_from_string(model_bytes)
    graph = model.graph
    if OUTPUT_LOGITS not in [o.name for o in graph.output]:
        raise RigError(f"{where}: the model has no '{OUTPUT_LOGITS}' output, which the "
                       "portable graphs need (re-train the rig)")
    needed, nodes = {OUTPUT_LOGITS}, []
    for node in reversed(graph.node):  # keep what the logits depend on
        if any(o in needed for o in node.output):
            nodes.append(node)
            needed.update(node.input)
    nodes.reverse()
    inits = [t for t in graph.initializer if t.name in needed]
    return nodes, inits


def _value(name, dtype, dims):
    return helper.make_tensor_value_info(name, dtype, list(dims))


def _model(name, nodes, inits, inputs, outputs, doc):
    graph = helper.make_graph(list(nodes), name, inputs=inputs, outputs=outputs,
                              initializer=list(inits), doc_string=doc)
    proto = helper.make_model(graph, producer_name="neuralmls", producer_version=__version__,
                              opset_imports=[helper.make_opsetid("", OPSET)])
    proto.ir_version = 8
    onnx.checker.check_model(proto, full_check=True)
    return proto


def _rename_output(builder, old, new):
    for node in reversed(builder.nodes):
        if old in node.output:
            node.output[list(node.output).index(old)] = new
            return
    raise AssertionError(old)  # pragma: no cover


def _positions_and_lock(manifest, model_bytes, anchors, where):
    """(control points (k, 3) float64, the lock as :func:`rig_lock` gives it); the anchor
    logits are computed from the model when the rig has a blend lock and none are given."""
    cps = np.asarray(manifest["control_points"]["positions"], dtype=np.float64)
    if anchors is None and manifest_lock(manifest, where) is not None:
        anchors = anchor_logits(model_bytes, cps)
    return cps, rig_lock(manifest, anchors, where)


def build_graphs(manifest, model_bytes, anchors=None, modes=MODES, where="<rig>"):
    """{graph key: onnx.ModelProto} for a rig (see the module docstring).

    anchors : (k, k) logits at the control points (the rig's ``anchor_logits``); None:
        computed here from the model
    """
    k = len(manifest["control_points"]["names"])
    cps, lock = _positions_and_lock(manifest, model_bytes, anchors, where)
    net_nodes, net_inits = _network(model_bytes, where)
    points = _value(INPUT_POINTS, TensorProto.FLOAT, ["N", 3])
    temperature = _value(INPUT_TEMPERATURE, TensorProto.FLOAT, [])
    logits_in = _value(INPUT_LOGITS, TensorProto.FLOAT, ["N", k])
    targets = _value(INPUT_TARGETS, TensorProto.FLOAT, [k, 3])
    deformed = _value(OUTPUT_DEFORMED, TensorProto.FLOAT, ["N", 3])
    linear = _value(OUTPUT_LINEAR, TensorProto.FLOAT, ["N", 3, 3])
    lock_doc = lock["form"] + " lock" if lock else "no lock"
    graphs = {}

    b = GraphBuilder("lock/")
    w = weights_nodes(b, INPUT_POINTS, OUTPUT_LOGITS, INPUT_TEMPERATURE, lock)
    _rename_output(b, w, OUTPUT_WEIGHTS)
    graphs["weights"] = _model(
        "neuralmls_weights", net_nodes + b.nodes, net_inits + b.initializers,
        [points, temperature], [_value(OUTPUT_WEIGHTS, TensorProto.FLOAT, ["N", k]),
                                _value(OUTPUT_LOGITS, TensorProto.FLOAT, ["N", k])],
        f"weights = the rig's weights (softmax(logits / T), {lock_doc}); logits raw")
    for mode in modes:
        for key, composed in ((f"mls_{mode}", False), (f"deform_{mode}", True)):
            b = GraphBuilder("w/")
            w = weights_nodes(b, INPUT_POINTS, OUTPUT_LOGITS, INPUT_TEMPERATURE, lock)
            b.prefix = "mls/"
            out, lin = mls_nodes(b, INPUT_POINTS, w, INPUT_TARGETS, cps, mode)
            _rename_output(b, out, OUTPUT_DEFORMED)
            _rename_output(b, lin, OUTPUT_LINEAR)
            nodes, inits = (net_nodes + b.nodes, net_inits + b.initializers) if composed else (
                b.nodes, b.initializers)
            inputs = ([points, targets, temperature] if composed
                      else [points, logits_in, targets, temperature])
            graphs[key] = _model(
                f"neuralmls_{key}", nodes, inits, inputs, [deformed, linear],
                f"{mode} MLS of the points for the targets, {lock_doc}"
                + ("" if composed else ", from the network's logits"))
    return graphs


def prepare_graph(manifest, model_bytes, mode, anchors=None, where="<rig>"):
    """points, logits, temperature -> weights, rest, onehot, terms: everything of
    ``mls_<mode>`` that does not depend on the targets, for a host that poses one asset
    many times at one temperature (``neuralmls view`` runs it once per temperature and
    mode). ``weights`` are the rig's (softmax and lock), for a heat map; ``rest`` and
    ``onehot`` are exact in float32 (the weights without the dominant control point, and
    that one), ``terms`` are the per-point rest moments in float64. Not part of
    :func:`export_portable`."""
    k = len(manifest["control_points"]["names"])
    cps, lock = _positions_and_lock(manifest, model_bytes, anchors, where)
    b = GraphBuilder("w/")
    w = weights_nodes(b, INPUT_POINTS, INPUT_LOGITS, INPUT_TEMPERATURE, lock)
    b.prefix = "rest/"
    rest = mls_rest_nodes(b, INPUT_POINTS, w, cps, mode)
    outputs = {OUTPUT_WEIGHTS: w, "rest": b.cast(rest["rest"], np.float32),
               "onehot": b.cast(rest["onehot"], np.float32), "terms": b.concat(rest["terms"])}
    for name, value in outputs.items():
        b.nodes.append(helper.make_node("Identity", [value], [name], name=f"out/{name}"))
    m = rest_term_count(mode)
    return _model(f"neuralmls_prepare_{mode}", b.nodes, b.initializers,
                  [_value(INPUT_POINTS, TensorProto.FLOAT, ["N", 3]),
                   _value(INPUT_LOGITS, TensorProto.FLOAT, ["N", k]),
                   _value(INPUT_TEMPERATURE, TensorProto.FLOAT, [])],
                  [_value(OUTPUT_WEIGHTS, TensorProto.FLOAT, ["N", k]),
                   _value("rest", TensorProto.FLOAT, ["N", k]),
                   _value("onehot", TensorProto.FLOAT, ["N", k]),
                   _value("terms", TensorProto.DOUBLE, ["N", m])],
                  f"the rest part of {mode} MLS (weights: softmax(logits / T), "
                  + (lock["form"] + " lock" if lock else "no lock") + ")")


def pose_graph(manifest, mode):
    """rest, onehot, terms (from :func:`prepare_graph`), targets -> deformed, linear: the
    part of ``mls_<mode>`` that depends on the targets, run once per pose.
    ``prepare_graph`` then ``pose_graph`` compute exactly what ``mls_<mode>`` computes:
    what crosses between them is exact (float32 values of the weights, float64 terms).
    Not part of :func:`export_portable`."""
    k = len(manifest["control_points"]["names"])
    cps = np.asarray(manifest["control_points"]["positions"], dtype=np.float64)
    m = rest_term_count(mode)
    b = GraphBuilder("mls/")
    b.dtype = np.dtype(np.float64)
    rest = {"rest": b.cast("rest", np.float64), "onehot": b.cast("onehot", np.float64),
            "terms": b.columns("terms", m)}
    out, lin = mls_pose_nodes(b, rest, INPUT_TARGETS, cps, mode)
    _rename_output(b, out, OUTPUT_DEFORMED)
    _rename_output(b, lin, OUTPUT_LINEAR)
    return _model(f"neuralmls_pose_{mode}", b.nodes, b.initializers,
                  [_value("rest", TensorProto.FLOAT, ["N", k]),
                   _value("onehot", TensorProto.FLOAT, ["N", k]),
                   _value("terms", TensorProto.DOUBLE, ["N", m]),
                   _value(INPUT_TARGETS, TensorProto.FLOAT, [k, 3])],
                  [_value(OUTPUT_DEFORMED, TensorProto.FLOAT, ["N", 3]),
                   _value(OUTPUT_LINEAR, TensorProto.FLOAT, ["N", 3, 3])],
                  f"{mode} MLS for the targets, from prepare_{mode}'s rest part")


def signature(proto):
    """{"inputs": [...], "outputs": [...]}: name, dtype and shape ("N" dynamic) of each."""
    def describe(values):
        out = []
        for v in values:
            t = v.type.tensor_type
            shape = [d.dim_param if d.dim_param else d.dim_value for d in t.shape.dim]
            out.append({"name": v.name, "dtype": _TYPE_NAMES.get(t.elem_type, str(t.elem_type)),
                        "shape": shape})
        return out
    return {"inputs": describe(proto.graph.input), "outputs": describe(proto.graph.output)}


def _check(key, data, k):
    try:
        if key == "weights":
            check_graph(data, k)
        else:
            check_portable_graph(data, k)
    except GraphRejected as exc:  # a bug here, not a user mistake
        raise AssertionError(f"{key}: exported graph fails its profile: {exc}") from None


# --------------------------------------------------------------------------- export
def export_portable(rig_path, folder, anchors=None, modes=MODES, expect_sha256=None):
    """Write the portable graphs of the rig at ``rig_path`` into ``folder`` (created if
    missing; its parent must exist) -> the metadata dict (also ``folder/portable.json``).

    Everything is built and checked in memory first; each file is written atomically
    and the metadata last, so a failure leaves no partial file and no metadata naming
    a graph that is not there. The rig is never modified.
    """
    manifest, model_bytes = read_rig(rig_path, expect_sha256=expect_sha256)
    where = str(rig_path)
    digest = package_digest(manifest, model_bytes)
    k = len(manifest["control_points"]["names"])
    out = Path(folder)
    files = graph_files(modes)
    check_outputs([out / f for f in [*files.values(), METADATA]], [rig_path])
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    if not out.parent.is_dir():
        raise OutputError(f"{out}: its parent folder does not exist")
    graphs = build_graphs(manifest, model_bytes, anchors, modes, where)
    blobs, entries = {}, {}
    for key, proto in graphs.items():
        data = proto.SerializeToString()
        _check(key, data, k)
        blobs[key] = data
        entries[key] = {"file": files[key], "sha256": hashlib.sha256(data).hexdigest(),
                        "bytes": len(data), "nodes": len(proto.graph.node),
                        **({"mode": key.split("_", 1)[1]} if key != "weights" else {}),
                        **signature(proto)}
    defaults = manifest["defaults"]
    lock = rig_lock(manifest, anchors if anchors is not None else np.zeros((k, k)), where)
    metadata = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "created_by": f"neuralmls {__version__}",
        "rig": {"file": Path(rig_path).name, "sha256": digest,
                "format_version": manifest["format_version"]},
        "space": manifest.get("space", "asset"),
        "control_points": {"names": list(manifest["control_points"]["names"]),
                           "positions": manifest["control_points"]["positions"]},
        "defaults": {"temperature": defaults["temperature"], "mode": defaults["mode"],
                     "lock": None if lock is None else {
                         "form": lock["form"], "radius": [float(r) for r in lock["radius"]]}},
        "opset": OPSET,
        "chunk_points": CHUNK_POINTS,
        "mls_chunk_points": MLS_CHUNK_POINTS,
        "graphs": entries,
    }
    try:
        out.mkdir(exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create the folder ({exc.strerror})") from None
    for key, data in blobs.items():
        atomic_write_bytes(out / files[key], data)
    atomic_write_text(out / METADATA, json.dumps(metadata, indent=2) + "\n")
    return metadata


def read_metadata(folder):
    """The metadata of an export folder, its graphs' files checked against their sha256
    -> dict; RigError naming the first problem."""
    path = Path(folder) / METADATA
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RigError(f"{path}: not a readable portable export ({str(exc)[:200]})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise RigError(f"{path}: not a portable rig export (format {meta.get('format')!r})"
                       if isinstance(meta, dict) else f"{path}: not a portable rig export")
    for key, entry in meta.get("graphs", {}).items():
        file = Path(folder) / entry["file"]
        try:
            data = file.read_bytes()
        except OSError as exc:
            raise RigError(f"{file}: graph {key!r} is missing ({exc.strerror})") from None
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise RigError(f"{file}: graph {key!r} does not match its sha256 in {METADATA}")
    return meta


def describe(meta):
    """Lines for ``neuralmls inspect`` of an export folder."""
    lock = meta["defaults"]["lock"]
    lines = [f"NeuralMLS portable rig export (format {meta['format_version']}, opset "
             f"{meta['opset']}), of rig {meta['rig']['file']}",
             f"  rig sha256     {meta['rig']['sha256']}",
             f"  defaults       temperature {meta['defaults']['temperature']:g}, mode "
             f"{meta['defaults']['mode']}, {lock['form'] + ' lock' if lock else 'no lock'}",
             f"  control points {', '.join(meta['control_points']['names'])}",
             f"  feed points in chunks of {meta['chunk_points']} (mls graphs: "
             f"{meta.get('mls_chunk_points', meta['chunk_points'])})"]

    def fmt(v):
        return f"{v['name']} {v['dtype']} [{', '.join(str(d) for d in v['shape'])}]"
    for g in meta["graphs"].values():
        lines.append(f"  {g['file']:<22} {g['nodes']:4d} nodes, {g['bytes'] / 1e6:6.2f} MB")
        lines.append(f"    inputs   {'; '.join(fmt(v) for v in g['inputs'])}")
        lines.append(f"    outputs  {'; '.join(fmt(v) for v in g['outputs'])}")
    return lines
