"""The rig package: one self-describing, versioned, checksummed file.

A ``.rig`` file is an uncompressed zip archive holding

- ``rig.json``   – the manifest (format version, control points, normalisation,
  defaults, model signature and sha256, training record, source-asset fingerprint);
- ``model.onnx`` – the weighting graph ``points[N,3], temperature[] -> weights[N,k]``
  (plus ``logits[N,k]``), which takes asset-space points.

Exporters write it (:func:`write_rig`); the runtime reads it (:func:`read_rig`), which
verifies the format version and the model's sha256 before anything is evaluated.
Nothing in a rig is ever unpickled.
"""

import hashlib
import json
import math
import zipfile
from pathlib import Path

import numpy as np

from .atomic_io import atomic_path
from .errors import RigError

FORMAT_NAME = "neuralmls-rig"
FORMAT_VERSION = 1
MANIFEST_NAME = "rig.json"
MODEL_NAME = "model.onnx"
MLS_MODES = ("rigid", "similarity", "affine")


def sha256_bytes(data):
    return hashlib.sha256(data).hexdigest()


def points_fingerprint(points):
    """Fingerprint of an asset's rest points: count, bounds and a hash.

    points : (n, 3) float
    """
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    if len(pts):
        bounds = [pts.min(axis=0).astype(float).tolist(), pts.max(axis=0).astype(float).tolist()]
    else:
        bounds = [[0.0] * 3, [0.0] * 3]
    return {"vertex_count": len(pts), "bounds": bounds,
            "points_sha256": sha256_bytes(pts.tobytes())}


def write_rig(path, manifest, model_bytes):
    """Atomically write a rig package to ``path``.

    manifest : dict (the ``model.sha256`` entry is filled in here)
    model_bytes : bytes of the ONNX model
    """
    manifest = dict(manifest)
    manifest["format"] = FORMAT_NAME
    manifest["format_version"] = FORMAT_VERSION
    manifest["model"] = dict(manifest.get("model", {}), file=MODEL_NAME,
                             sha256=sha256_bytes(model_bytes), bytes=len(model_bytes))
    text = json.dumps(manifest, indent=2, allow_nan=False)
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            zf.writestr(MANIFEST_NAME, text)
            zf.writestr(MODEL_NAME, model_bytes)
    return manifest


def _require(cond, path, msg):
    if not cond:
        raise RigError(f"{path}: {msg}")


def validate_manifest(manifest, path):
    """Check the manifest's structure; raise :class:`RigError` naming the first problem."""
    _require(isinstance(manifest, dict), path, "rig.json is not a JSON object")
    _require(manifest.get("format") == FORMAT_NAME, path,
             f"not a NeuralMLS rig (format is {manifest.get('format')!r})")
    version = manifest.get("format_version")
    _require(isinstance(version, int), path, "rig.json has no integer format_version")
    _require(version <= FORMAT_VERSION, path,
             f"rig format version {version} is newer than this runtime supports "
             f"({FORMAT_VERSION}); upgrade neuralmls")
    _require(version >= 1, path, f"invalid rig format version {version}")
    cps = manifest.get("control_points")
    _require(isinstance(cps, dict), path, "rig.json has no control_points")
    names, positions = cps.get("names"), cps.get("positions")
    _require(isinstance(names, list) and all(isinstance(n, str) for n in names) and names,
             path, "control_points.names must be a non-empty list of strings")
    _require(len(set(names)) == len(names), path, "control_points.names has duplicates")
    try:
        pos = np.asarray(positions, dtype=np.float64)
    except (TypeError, ValueError):
        pos = None
    _require(pos is not None and pos.shape == (len(names), 3) and np.isfinite(pos).all(), path,
             "control_points.positions must be k finite [x, y, z] triples, one per name")
    norm = manifest.get("normalization", {})
    _require(isinstance(norm, dict) and len(norm.get("center", [])) == 3
             and isinstance(norm.get("scale"), (int, float)) and norm["scale"] > 0, path,
             "normalization needs a 3-vector center and a positive scale")
    defaults = manifest.get("defaults", {})
    t = defaults.get("temperature")
    _require(isinstance(t, (int, float)) and math.isfinite(t) and t > 0, path,
             "defaults.temperature must be a positive number")
    _require(defaults.get("mode") in MLS_MODES, path,
             f"defaults.mode must be one of {', '.join(MLS_MODES)}")
    model = manifest.get("model", {})
    _require(isinstance(model, dict) and isinstance(model.get("sha256"), str), path,
             "rig.json has no model sha256")


def read_rig(path):
    """Read and verify a rig package.

    Returns (manifest dict, model bytes). Raises :class:`RigError` for a missing,
    truncated, tampered or incompatible package.
    """
    p = Path(path)
    if not p.exists():
        raise RigError(f"{p}: rig not found")
    if p.is_dir():
        raise RigError(f"{p}: is a directory, expected a .rig file")
    try:
        with zipfile.ZipFile(p, "r") as zf:
            names = set(zf.namelist())
            _require(MANIFEST_NAME in names and MODEL_NAME in names, p,
                     f"not a complete rig (needs {MANIFEST_NAME} and {MODEL_NAME})")
            manifest_bytes = zf.read(MANIFEST_NAME)
            model_bytes = zf.read(MODEL_NAME)
    except zipfile.BadZipFile:
        raise RigError(f"{p}: not a rig package (corrupt or truncated archive)") from None
    except (zipfile.LargeZipFile, EOFError, ValueError, NotImplementedError) as exc:
        raise RigError(f"{p}: unreadable rig package ({exc})") from None
    except OSError as exc:
        raise RigError(f"{p}: cannot read rig: {exc.strerror or exc}") from None
    try:
        manifest = json.loads(manifest_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RigError(f"{p}: rig.json is malformed ({exc})") from None
    validate_manifest(manifest, p)
    digest = sha256_bytes(model_bytes)
    if digest != manifest["model"]["sha256"]:
        raise RigError(f"{p}: model checksum mismatch (sha256 {digest[:12]}... != recorded "
                       f"{manifest['model']['sha256'][:12]}...): the rig was modified or corrupted")
    return manifest, model_bytes


def manifest_summary(manifest):
    """Human-readable multi-line description of a manifest (``neuralmls inspect``)."""
    cps = manifest["control_points"]
    lines = [
        f"NeuralMLS rig (format {manifest['format_version']}, "
        f"written by {manifest.get('created_by', '?')})",
        f"  space          {manifest.get('space', 'asset')}",
        f"  defaults       temperature {manifest['defaults']['temperature']:g}, "
        f"mode {manifest['defaults']['mode']}",
        f"  normalisation  center {_fmt(manifest['normalization']['center'])}, "
        f"scale {manifest['normalization']['scale']:.6g}",
    ]
    model = manifest["model"]
    enc = model.get("encoding", {"type": "none"})
    enc_text = enc["type"] if enc.get("type") != "fourier" else (
        f"fourier (sigma {enc['sigma']:g}, {enc['frequencies']} frequencies)")
    lines.append(f"  model          {model.get('architecture', '?')}, encoding {enc_text}, "
                 f"opset {model.get('opset', '?')}, {model.get('bytes', 0) / 1e6:.1f} MB, "
                 f"sha256 {model['sha256'][:16]}...")
    quant = model.get("quantization")
    if quant:
        lines.append(f"  quantised      {quant['type']}: {quant['speedup']:.2f}x faster weights, "
                     f"max |Δweight| {quant['max_abs_weight_difference']:.3g}, max deformation "
                     f"difference {100 * quant['max_deformation_difference_over_bbox_diagonal']:.3g}% "
                     "of the bounding-box diagonal")
    tr = manifest.get("training")
    if tr:
        lines.append(f"  training       {tr.get('steps')} steps (max {tr.get('max_steps')}), "
                     f"lr {tr.get('lr'):g}, seed {tr.get('seed')}, final loss "
                     f"{tr.get('final_loss'):.3g}, min confidence {min(tr.get('confidence', [0])):.3f}, "
                     f"{tr.get('seconds', 0):.1f} s"
                     + (" (stopped early)" if tr.get("stopped_early") else ""))
    asset = manifest.get("asset")
    if asset:
        lines.append(f"  source asset   {asset.get('path')}: {asset.get('vertex_count')} points, "
                     f"bounds {_fmt(asset['bounds'][0])} .. {_fmt(asset['bounds'][1])}")
    lines.append(f"  control points ({len(cps['names'])}):")
    conf = (tr or {}).get("confidence")
    width = max(len(n) for n in cps["names"])
    for i, (n, pos) in enumerate(zip(cps["names"], cps["positions"], strict=True)):
        extra = f"  confidence {conf[i]:.3f}" if conf and i < len(conf) else ""
        lines.append(f"    {i:3d} {n:<{width}}  {_fmt(pos)}{extra}")
    return "\n".join(lines)


def _fmt(v):
    return "(" + ", ".join(f"{float(c):.4g}" for c in v) + ")"
