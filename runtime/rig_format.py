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
import struct
import zipfile
from pathlib import Path

import numpy as np

from .atomic_io import atomic_path
from .bounded_read import read_regular_file
from .errors import RigError, UsageError
from .modes import MLS_MODES  # noqa: F401 (re-exported: the exporters name it from here)
from .rig_manifest import (  # noqa: F401 (the manifest's names, re-exported from here)
    DIGEST_FIELD, DIGEST_PREFIX, FORMAT_NAME, FORMAT_VERSION, MANIFEST_FIELDS, MANIFEST_NAME,
    MAX_CONTROL_POINTS, MAX_MANIFEST_BYTES, MAX_MODEL_BYTES, MAX_RIG_BYTES, MEMBERS,
    MODEL_NAME, TEMPERATURE_RANGE, Field, _require, manifest_lock, manifest_lock_radius,
    validate_manifest)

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


def __getattr__(name):  # the summary lives in rig_summary (imported on first use)
    if name == "manifest_summary":
        from .rig_summary import manifest_summary
        return manifest_summary
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
