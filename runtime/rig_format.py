"""The rig package: one self-describing, versioned, checksummed file.

A ``.rig`` file is an uncompressed (stored) zip archive holding exactly two members,
each once, in this order, with no comments, extra fields or encryption:

- ``rig.json``   – the manifest (format version, control points, normalisation,
  defaults, model signature and sha256, training record, source-asset fingerprint,
  and - from format version 2 - ``package_sha256``, the digest of the whole package);
- ``model.onnx`` – the weighting graph ``points[N,3], temperature[] -> weights[N,k]``
  (plus ``logits[N,k]``), which takes asset-space points.

The package digest (:func:`package_digest`) is the sha256 of a fixed prefix, the
manifest in canonical JSON (sorted keys, no whitespace, without ``package_sha256``
itself) and the model bytes, so any change to either is detected. It guards against
accidental corruption only: whoever can edit a rig can recompute it. Against a hostile
author, compare the digest with one you trust (``expect_sha256``; ``neuralmls inspect``
prints it). Version-1 rigs (checksum of the model only) still load, with a warning.

Exporters write it (:func:`write_rig`); the runtime reads it (:func:`read_rig`), which
checks the archive's layout and sizes before reading a member, then the format version,
the manifest, the model's sha256 and the package digest, before anything is evaluated.
Nothing in a rig is ever unpickled.
"""

import hashlib
import io
import json
import math
import struct
import zipfile
from pathlib import Path

import numpy as np

from .atomic_io import atomic_path
from .bounded_read import read_regular_file
from .control_points import MAX_COORDINATE
from .errors import RigError, UsageError
from .lock import LOCK_FORMS, MAX_LOCK_RADIUS, check_lock_radius, radii_overlap
from .modes import MLS_MODES  # noqa: F401 (re-exported: the exporters name it from here)

FORMAT_NAME = "neuralmls-rig"
FORMAT_VERSION = 3
MANIFEST_NAME = "rig.json"
MODEL_NAME = "model.onnx"
MEMBERS = (MANIFEST_NAME, MODEL_NAME)
DIGEST_FIELD = "package_sha256"
DIGEST_PREFIX = b"neuralmls-rig-package\n"
MAX_MANIFEST_BYTES = 16 << 20   # ~100x the manifest of a 1024-control-point rig
MAX_MODEL_BYTES = 256 << 20     # ~60x the default model (a 16384-wide layer does not fit)
MAX_RIG_BYTES = MAX_MANIFEST_BYTES + MAX_MODEL_BYTES + (1 << 16)
MAX_CONTROL_POINTS = 1024

TEMPERATURE_RANGE = (1e-6, 1e6)  # logits / T stays far inside float32 at both ends
_LOCAL_HEADER = struct.Struct("<4s2B4HL2L2H")  # zip local file header (30 bytes)
_END_RECORD = struct.Struct("<4s4H2LH")  # zip end of central directory record (22 bytes)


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


def canonical_manifest(manifest):
    """The manifest without its package digest, as canonical JSON bytes (sorted keys,
    no whitespace, ASCII): what :func:`package_digest` covers."""
    body = {key: value for key, value in manifest.items() if key != DIGEST_FIELD}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False).encode("ascii")


def package_digest(manifest, model_bytes):
    """sha256 (hex) of the whole package: prefix, canonical manifest, newline, model bytes.

    The canonical JSON holds no raw newline, so the framing is unambiguous.
    """
    h = hashlib.sha256(DIGEST_PREFIX)
    h.update(canonical_manifest(manifest))
    h.update(b"\n")
    h.update(model_bytes)
    return h.hexdigest()


def rig_notes(manifest):
    """Warnings (list of str) a reader of this verified manifest should see."""
    if manifest.get("format_version") == 1:
        return ["rig format version 1: its checksum covers model.onnx only, so edits to "
                "rig.json go unnoticed; re-export the rig, or check it with --expect-sha256"]
    return []


def check_expected_digest(expected):
    """A user-given sha256 as 64 lower-case hex digits, or UsageError."""
    text = str(expected).strip().lower()
    if len(text) != 64 or any(c not in "0123456789abcdef" for c in text):
        raise UsageError(f"expected sha256 must be 64 hexadecimal digits, got {expected!r}")
    return text


def write_rig(path, manifest, model_bytes):
    """Atomically write a rig package to ``path``.

    manifest : dict (``format``, ``format_version``, ``model.sha256`` and the package
        digest are filled in here)
    model_bytes : bytes of the ONNX model
    """
    manifest = dict(manifest)
    manifest.pop(DIGEST_FIELD, None)
    manifest["format"] = FORMAT_NAME
    manifest["format_version"] = FORMAT_VERSION
    manifest["model"] = dict(manifest.get("model", {}), file=MODEL_NAME,
                             sha256=sha256_bytes(model_bytes), bytes=len(model_bytes))
    manifest = json.loads(json.dumps(manifest, allow_nan=False))  # exactly what a reader parses
    manifest[DIGEST_FIELD] = package_digest(manifest, model_bytes)
    text = json.dumps(manifest, indent=2, allow_nan=False)
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            zf.writestr(MANIFEST_NAME, text)
            zf.writestr(MODEL_NAME, model_bytes)
    return manifest


def _require(cond, path, msg):
    if not cond:
        raise RigError(f"{path}: {msg}")


# --------------------------------------------------------------------------- manifest fields
# Every field a reader uses is checked here, before anything reads it: one row per field,
# in order (a container before its fields). A row's check takes the value (and the
# manifest, whose earlier rows hold) and returns None, or what is wrong as a phrase that
# follows the field's name ("must be a positive number"). A required field missing is
# "rig.json has no <field>"; an optional one may be absent (or null where the check
# allows it). Fields of a row whose container is absent are not looked at. Fields not
# listed are free-form records (e.g. ``training``'s contents, ``model.inputs``) or fields
# of later versions, which readers ignore; the summary prints them defensively. A new
# field is one more row.

def _number(value, lo=-math.inf, hi=math.inf):
    """value as a float if it is a JSON number (not a boolean) in [lo, hi], else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        x = float(value)
    except OverflowError:  # an integer beyond float range
        return None
    return x if math.isfinite(x) and lo <= x <= hi else None


def _integer(value, lo, hi):
    return (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi)


def _is_object(value, manifest=None):
    return None if isinstance(value, dict) else "must be a JSON object"


def _is_string(value, manifest=None):
    return None if isinstance(value, str) else "must be a string"


def _is_hex64(value, manifest=None):
    ok = isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value)
    return None if ok else "must be 64 lower-case hexadecimal digits"


def _one_of(*choices):
    def check(value, manifest=None):
        return None if isinstance(value, str) and value in choices else \
            f"must be one of {', '.join(choices)}"
    return check


def _count(hi):
    def check(value, manifest=None):
        return None if _integer(value, 0, hi) else f"must be an integer in [0, {hi}]"
    return check


def _vectors(rows, what):
    """A check: ``rows`` (int, or callable manifest -> int; None: one vector) lists of 3
    finite numbers of magnitude <= MAX_COORDINATE."""
    def check(value, manifest=None):
        n = rows(manifest) if callable(rows) else rows
        items = [value] if n is None else value
        ok = isinstance(items, list) and (n is None or len(items) == n) and all(
            isinstance(v, list) and len(v) == 3
            and all(_number(c, -MAX_COORDINATE, MAX_COORDINATE) is not None for c in v)
            for v in items)
        return None if ok else f"must be {what} (|x| <= {MAX_COORDINATE:g})"
    return check


def _k(manifest):
    return len(manifest["control_points"]["names"])


def _names(value, manifest=None):
    if not (isinstance(value, list) and value and all(isinstance(n, str) for n in value)):
        return "must be a non-empty list of strings"
    if len(value) > MAX_CONTROL_POINTS:
        return f"has {len(value)} control points (at most {MAX_CONTROL_POINTS})"
    return "has duplicates" if len(set(value)) != len(value) else None


def _temperature(value, manifest=None):
    lo, hi = TEMPERATURE_RANGE
    return None if _number(value, lo, hi) is not None else \
        f"must be a positive number in [{lo:g}, {hi:g}]"


def _scale(value, manifest=None):
    return None if (_number(value, 0.0, MAX_COORDINATE) or 0.0) > 0.0 else \
        f"must be a positive number (at most {MAX_COORDINATE:g})"


def _lock_radius(value, manifest):
    if value is None or check_lock_radius(value, _k(manifest)) is not None:
        return None  # null (or absent): no lock, as rigs written before it
    return f"must be {_k(manifest)} numbers in [0, {MAX_LOCK_RADIUS:g}], one per control point"


def _encoding(value, manifest=None):
    if not isinstance(value, dict) or value.get("type") not in ENCODINGS:
        return f"must be an object whose type is one of {', '.join(ENCODINGS)}"
    if value["type"] == "fourier" and not (
            _number(value.get("sigma"), 0.0) is not None and value["sigma"] > 0
            and _integer(value.get("frequencies"), 1, 1 << 20)):
        return "of type fourier needs a positive sigma and an integer number of frequencies"
    return None


def _ratio(value, manifest=None):
    return None if _number(value, 0.0) is not None else "must be a non-negative number"


class Field:
    """One manifest field: its dotted path, its check, whether it must be there (bool,
    or callable manifest -> bool), and the message when it is missing."""

    def __init__(self, path, check, required=True, missing=None):
        self.path, self.check, self.required, self.missing = path, check, required, missing

    def must_be_there(self, manifest):
        return self.required(manifest) if callable(self.required) else self.required


ENCODINGS = ("none", "fourier")
SPACES = ("asset", "world")

MANIFEST_FIELDS = (
    Field("created_by", _is_string, required=False),
    Field("space", _one_of(*SPACES), required=False),
    Field("control_points", _is_object),
    Field("control_points.names", _names),
    Field("control_points.positions",
          _vectors(_k, "k finite [x, y, z] triples, one per name")),
    Field("normalization", _is_object),
    Field("normalization.center", _vectors(None, "a 3-vector of finite numbers")),
    Field("normalization.scale", _scale),
    Field("defaults", _is_object),
    Field("defaults.temperature", _temperature),
    Field("defaults.mode", _one_of(*MLS_MODES)),
    Field("defaults.lock_radius", _lock_radius, required=False),
    Field("defaults.lock", lambda v, m: _blend_lock(v, m), required=False),
    Field("model", _is_object),
    Field("model.sha256", _is_hex64, missing="rig.json has no model sha256"),
    Field("model.bytes", _count(MAX_MODEL_BYTES), required=False),
    Field("model.architecture", _is_string, required=False),
    Field("model.opset", _count(1 << 16), required=False),
    Field("model.encoding", _encoding, required=False),
    Field("model.quantization", _is_object, required=False),
    Field("model.quantization.type", _is_string),
    Field("model.quantization.speedup", _ratio),
    Field("model.quantization.max_abs_weight_difference", _ratio),
    Field("model.quantization.max_deformation_difference_over_bbox_diagonal", _ratio),
    Field("training", _is_object, required=False),  # its contents are a free-form record
    Field("asset", _is_object, required=False),
    Field("asset.path", lambda v, m=None: None if v is None or isinstance(v, str)
          else "must be a string or null", required=False),
    Field("asset.vertex_count", _count(1 << 62)),
    Field("asset.bounds", _vectors(2, "two [x, y, z] triples (min, max)")),
    Field("asset.points_sha256", _is_hex64),
    Field(DIGEST_FIELD, _is_hex64, required=lambda m: m["format_version"] >= 2,
          missing=f"rig.json has no {DIGEST_FIELD}"),
)


def _lookup(manifest, path):
    """(container or None, key): the object holding the field ``path``, None when a
    container on the way is absent."""
    *parents, key = path.split(".")
    node = manifest
    for part in parents:
        node = node.get(part)
        if node is None:
            return None, key
    return node, key


def validate_manifest(manifest, path):
    """Check the manifest's structure; raise :class:`RigError` naming the first problem
    (one line). The envelope first (an object, the format, a supported version), then
    every row of MANIFEST_FIELDS."""
    _require(isinstance(manifest, dict), path, "rig.json is not a JSON object")
    _require(manifest.get("format") == FORMAT_NAME, path,
             f"not a NeuralMLS rig (format is {_short(manifest.get('format'))})")
    version = manifest.get("format_version")
    _require(isinstance(version, int) and not isinstance(version, bool), path,
             "rig.json has no integer format_version")
    _require(version <= FORMAT_VERSION, path,
             f"rig format version {_short(version)} is newer than this runtime supports "
             f"({FORMAT_VERSION}); upgrade neuralmls")
    _require(version >= 1, path, f"invalid rig format version {_short(version)}")
    for field in MANIFEST_FIELDS:
        container, key = _lookup(manifest, field.path)
        if container is None:
            continue
        if key not in container:
            if field.must_be_there(manifest):
                raise RigError(f"{path}: {field.missing or 'rig.json has no ' + field.path}"
                               + (f" (format version {version} records one)"
                                  if field.path == DIGEST_FIELD else ""))
            continue
        problem = field.check(container[key], manifest)
        if problem is not None:
            raise RigError(f"{path}: {field.path} {problem}")


def _short(value):
    """repr of a manifest value for an error message, at most 80 characters."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def manifest_lock_radius(manifest, path):
    """The manifest's lock radii (``defaults.lock_radius``) as a read-only (k,) float64
    array, None when it records none (rigs written before the lock); RigError unless they
    are k numbers in [0, 1e15], one per control point."""
    value = manifest.get("defaults", {}).get("lock_radius")
    if value is None:
        return None
    k = len(manifest["control_points"]["names"])
    radii = check_lock_radius(value, k)
    _require(radii is not None, path, f"defaults.lock_radius must be {k} numbers in "
             f"[0, {MAX_LOCK_RADIUS:g}], one per control point")
    radii.setflags(write=False)
    return radii


def _blend_lock(value, manifest):
    """The ``defaults.lock`` row: None, or what is wrong (a phrase after the field's name)."""
    if value is None:
        return None
    k = _k(manifest)
    if manifest["format_version"] < 3:
        return f"needs rig format version 3 (this rig says {manifest['format_version']})"
    if manifest["defaults"].get("lock_radius") is not None:
        return "and defaults.lock_radius are both set (one lock per rig)"
    if not isinstance(value, dict) or value.get("form") not in LOCK_FORMS:
        return f"must be an object whose form is one of {', '.join(LOCK_FORMS)}"
    radii = check_lock_radius(value.get("radius"), k)
    if radii is None:
        return (f"radius must be {k} numbers in [0, {MAX_LOCK_RADIUS:g}], one per control "
                "point")
    if radii_overlap(manifest["control_points"]["positions"], radii):
        return ("radius: two control points' locks overlap (each radius must be at most "
                "half the distance to the nearest other control point)")
    return None


def manifest_lock(manifest, path):
    """The manifest's blend lock (``defaults.lock``, format 3) as ``(form, radii)`` with
    radii a read-only (k,) float64 array, None when it records none; RigError unless it is
    ``{"form": "blend", "radius": [k numbers in [0, 1e15]]}`` with no two balls overlapping,
    in a format-3 rig without the older ``lock_radius``."""
    value = manifest["defaults"].get("lock")
    problem = _blend_lock(value, manifest)
    _require(problem is None, path, f"defaults.lock {problem}")
    if value is None:
        return None
    radii = check_lock_radius(value["radius"], _k(manifest))
    radii.setflags(write=False)
    return value["form"], radii


def _no_constants(token):
    raise ValueError(f"non-finite number {token}")


def _unique_keys(pairs):
    out = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r}")
        out[key] = value
    return out


def _check_members(p, data, zf):
    """Enforce the layout: exactly MEMBERS, each once, in order, stored, unencrypted,
    no comments or extra fields, sizes within limits, nothing before, between or after."""
    end = len(data) - _END_RECORD.size - len(zf.comment)
    record = data[end:end + _END_RECORD.size]
    _require(len(record) == _END_RECORD.size, p, "not a rig package (corrupt or truncated archive)")
    sig, disk, cd_disk, n_disk, n_total, cd_size, cd_offset, clen = _END_RECORD.unpack(record)
    _require(sig == b"PK\x05\x06" and disk == cd_disk == 0 and clen == len(zf.comment)
             and n_disk == n_total == len(zf.infolist()) and cd_offset + cd_size <= end, p,
             "the archive's end record disagrees with its directory (a second directory "
             "hidden in it?)")
    _require(cd_offset == zf.start_dir, p, "unexpected bytes before the first member")
    _require(cd_offset + cd_size == end, p, "unexpected bytes after the archive directory")
    _require(not zf.comment, p, "the archive has a comment (a rig has none)")
    infos = zf.infolist()
    names = [i.orig_filename for i in infos]
    for name in names:
        _require(name in MEMBERS, p, f"unexpected member {name[:80]!r} (a rig holds exactly "
                 f"{MANIFEST_NAME} and {MODEL_NAME})")
    for name in MEMBERS:
        _require(names.count(name) <= 1, p, f"member {name} appears {names.count(name)} times")
    _require(len(infos) == len(MEMBERS), p,
             f"not a complete rig (needs {MANIFEST_NAME} and {MODEL_NAME})")
    _require(names == list(MEMBERS), p, f"members are out of order ({', '.join(names)})")
    pos = 0
    for info, limit in zip(infos, (MAX_MANIFEST_BYTES, MAX_MODEL_BYTES), strict=True):
        name = info.orig_filename
        _require(not info.flag_bits & 0x1, p, f"member {name} is encrypted")
        _require(info.compress_type == zipfile.ZIP_STORED, p,
                 f"member {name} is compressed (method {info.compress_type}); rig members "
                 "are stored uncompressed")
        _require(not info.extra and not info.comment, p,
                 f"member {name} has an extra field or a comment (a rig's members have none)")
        _require(info.file_size <= limit, p,
                 f"member {name} declares {info.file_size} bytes (at most {limit})")
        _require(info.compress_size == info.file_size, p,
                 f"member {name} declares {info.compress_size} stored bytes for "
                 f"{info.file_size} bytes of content")
        _require(info.header_offset == pos, p,
                 f"unexpected bytes before member {name} (offset {info.header_offset}, "
                 f"expected {pos})")
        head = data[pos:pos + _LOCAL_HEADER.size]
        _require(len(head) == _LOCAL_HEADER.size, p, "not a rig package (corrupt or truncated archive)")
        (sig, _, _, flags, method, _, _, _, csize, size, nlen, elen) = _LOCAL_HEADER.unpack(head)
        raw_name = data[pos + _LOCAL_HEADER.size:pos + _LOCAL_HEADER.size + nlen]
        _require(sig == b"PK\x03\x04" and raw_name == name.encode("ascii") and not flags & 0x9
                 and method == zipfile.ZIP_STORED and elen == 0
                 and (csize, size) == (info.compress_size, info.file_size), p,
                 f"member {name}: its local header disagrees with the archive directory")
        pos += _LOCAL_HEADER.size + nlen + info.compress_size
    _require(zf.start_dir == pos, p, "unexpected bytes between the members and the archive "
             "directory")


def _read_members(p, data):
    try:
        with zipfile.ZipFile(io.BytesIO(data), "r") as zf:
            _check_members(p, data, zf)
            parts = []
            for info in zf.infolist():
                with zf.open(info) as fh:
                    raw = fh.read(info.file_size + 1)
                _require(len(raw) == info.file_size, p,
                         f"member {info.orig_filename} holds {len(raw)} bytes, declared "
                         f"{info.file_size}")
                parts.append(raw)
    except zipfile.BadZipFile as exc:
        reason = "corrupt or truncated archive" if "CRC" not in str(exc) else "a member's CRC is wrong"
        raise RigError(f"{p}: not a rig package ({reason})") from None
    except (zipfile.LargeZipFile, EOFError, ValueError, NotImplementedError, OverflowError) as exc:
        raise RigError(f"{p}: unreadable rig package ({exc})") from None
    return parts


def read_rig(path, expect_sha256=None):
    """Read and verify a rig package.

    expect_sha256 : optional digest the caller trusts; it must equal the rig's package
        digest (what ``inspect`` prints) or the sha256 of the .rig file itself.
    Returns (manifest dict, model bytes). Raises :class:`RigError` for a missing,
    truncated, tampered, malformed or incompatible package, or a digest mismatch.
    """
    p = Path(path)
    expected = check_expected_digest(expect_sha256) if expect_sha256 is not None else None
    data = read_regular_file(p, MAX_RIG_BYTES, RigError, "rig")  # FIFOs, devices, bombs
    manifest_bytes, model_bytes = _read_members(p, data)
    try:
        manifest = json.loads(manifest_bytes.decode("utf-8"), object_pairs_hook=_unique_keys,
                              parse_constant=_no_constants)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise RigError(f"{p}: rig.json is malformed ({str(exc)[:200]})") from None
    validate_manifest(manifest, p)
    digest = sha256_bytes(model_bytes)
    if digest != manifest["model"]["sha256"]:
        raise RigError(f"{p}: model checksum mismatch (sha256 {digest[:12]}... != recorded "
                       f"{manifest['model']['sha256'][:12]}...): the rig was modified or corrupted")
    try:
        package = package_digest(manifest, model_bytes)
    except (ValueError, TypeError) as exc:  # e.g. an integer too large for canonical JSON
        raise RigError(f"{p}: rig.json is malformed ({str(exc)[:200]})") from None
    if manifest["format_version"] >= 2 and package != manifest[DIGEST_FIELD]:
        raise RigError(f"{p}: package checksum mismatch (sha256 {package[:12]}... != recorded "
                       f"{manifest[DIGEST_FIELD][:12]}...): rig.json or model.onnx was modified "
                       "or corrupted")
    if expected is not None and expected not in (package, hashlib.sha256(data).hexdigest()):
        raise RigError(f"{p}: rig digest {package} does not match the expected {expected}")
    return manifest, model_bytes


def manifest_summary(manifest, digest=None):
    """Human-readable multi-line description of a manifest (``neuralmls inspect``).

    digest : the rig's package digest, printed in full when given
    """
    cps = manifest["control_points"]
    lines = [
        f"NeuralMLS rig (format {manifest['format_version']}, "
        f"written by {manifest.get('created_by', '?')})",
        f"  space          {manifest.get('space', 'asset')}",
        f"  defaults       temperature {manifest['defaults']['temperature']:g}, "
        f"mode {manifest['defaults']['mode']}{_lock_text(manifest['defaults'])}",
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
    if digest:
        lines.append(f"  rig sha256     {digest}"
                     + (" (computed: format 1 records only the model's)"
                        if manifest["format_version"] < 2 else ""))
    quant = model.get("quantization")
    if quant:
        lines.append(f"  quantised      {quant['type']}: {quant['speedup']:.2f}x faster weights, "
                     f"max |Δweight| {quant['max_abs_weight_difference']:.3g}, max deformation "
                     f"difference {100 * quant['max_deformation_difference_over_bbox_diagonal']:.3g}% "
                     "of the bounding-box diagonal")
    tr = manifest.get("training")
    if tr:  # a free-form record: each value shown only if it is what the trainer writes
        conf = _numbers(tr.get("confidence", [0]))
        lines.append(f"  training       {_shown(tr.get('objective', 'paper'))} objective, "
                     f"{_shown(tr.get('steps'))} steps (max {_shown(tr.get('max_steps'))}), "
                     f"lr {_shown(tr.get('lr'), 'g')}, seed {_shown(tr.get('seed'))}, final loss "
                     f"{_shown(tr.get('final_loss'), '.3g')}, min confidence "
                     f"{_shown(min(conf) if conf else None, '.3f')} at T = 1, "
                     f"{_shown(tr.get('seconds', 0), '.1f')} s"
                     + (" (stopped early)" if tr.get("stopped_early") is True else ""))
        if isinstance(tr.get("temperature_rule"), str):
            lines.append("  temperature    " + ("given (-t)" if tr.get("temperature_given") is True
                                              else f"rule: {_shown(tr['temperature_rule'])}"))
        if isinstance(tr.get("pose"), str):
            lines.append(f"  pose           {_line(tr['pose'])}")
        warnings = tr.get("warnings")
        lines.extend(f"  warning        {_line(w)}" for w in
                     (warnings if isinstance(warnings, list) else [])[:20] if isinstance(w, str))
    asset = manifest.get("asset")
    if asset:
        lines.append(f"  source asset   {asset.get('path')}: {asset.get('vertex_count')} points, "
                     f"bounds {_fmt(asset['bounds'][0])} .. {_fmt(asset['bounds'][1])}")
    lines.append(f"  control points ({len(cps['names'])}):")
    conf = _numbers((tr or {}).get("confidence")) or []
    width = max(len(n) for n in cps["names"])
    for i, (n, pos) in enumerate(zip(cps["names"], cps["positions"], strict=True)):
        extra = f"  confidence {conf[i]:.3f}" if conf and i < len(conf) else ""
        lines.append(f"    {i:3d} {n:<{width}}  {_fmt(pos)}{extra}")
    return "\n".join(lines)


def _shown(value, spec=None):
    """A free-form manifest value for the summary: with ``spec``, a number formatted by it
    (else '?'); without, a number, boolean, null or one-line string of <= 80 characters
    as Python prints it (else '?')."""
    if spec is not None:
        number = _number(value)
        return "?" if number is None else format(number, spec)
    if value is None or isinstance(value, bool):
        return str(value)
    if isinstance(value, (int, float)):
        return str(value) if _number(value) is not None else "?"
    if isinstance(value, str) and len(value) <= 80 and value.isprintable():
        return value
    return "?"


def _line(text, limit=300):
    """A free-form string of the record as one line of at most ``limit`` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _numbers(value):
    """value as a list of floats if it is a list of finite JSON numbers, else None."""
    if not isinstance(value, list):
        return None
    out = [_number(v) for v in value]
    return None if any(v is None for v in out) else out


def _lock_text(defaults):
    lock = defaults.get("lock")
    form = lock["form"] if lock else "singular"
    radii = [r for r in (lock["radius"] if lock else defaults.get("lock_radius") or []) if r > 0]
    if not radii:
        return ""
    return (f", {form} lock radius {min(radii):.4g}"
            + (f"-{max(radii):.4g}" if max(radii) > min(radii) else ""))


def _fmt(v):
    return "(" + ", ".join(f"{float(c):.4g}" for c in v) + ")"
