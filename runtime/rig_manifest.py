"""The rig's manifest (``rig.json``): its constants, one table of every field a reader
uses with the check of each (:data:`MANIFEST_FIELDS`, :func:`validate_manifest`), and the
weight lock it describes. Reading and writing the rig's zip is :mod:`.rig_format`.
"""

import math

from .control_points import MAX_COORDINATE
from .errors import RigError
from .lock import LOCK_FORMS, MAX_LOCK_RADIUS, check_lock_radius, radii_overlap
from .modes import MLS_MODES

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
