"""WeightCache: network logits per (rig, rest points), in memory and optionally on disk.

MLS weights depend only on the rest pose and the temperature, never on the
displacements, so the expensive MLP pass is done once per asset: the cache keeps
the *logits*, and any temperature then costs one softmax. An entry is bound to the
rig's package digest (manifest and model), the sha256 of the rest points (float32
bytes), the shape (n, k) and the dtype, so a changed rig or a changed asset never
hits a stale entry.

On disk (optional, ``directory``) an entry is ``<key>.npy`` (a plain .npy header and
little-endian float32 rows) beside ``<key>.json`` recording that binding and the data's
sha256. A disk entry is untrusted input - anyone who can write the folder can write
one, and recompute its sha256 - so before use:

- the metadata must be a JSON object naming exactly this binding;
- the .npy header must declare exactly (n, k) ``<f4`` in C order and the file must hold
  exactly that many bytes, checked before anything is allocated (never ``np.load``);
- the data must match its sha256 and be finite;
- ``check`` (the rig's spot check) recomputes a few rows, chosen at random on every
  use, with the real network: swapped columns, another asset's rows or a shifted copy
  cannot pass without computing the network for those rows.

Any problem: a one-line warning in :attr:`WeightCache.warnings` and a miss (the caller
recomputes and rewrites the entry). Writing is best effort too: a read-only or full
disk, or a ``directory`` that is a file, costs a warning, never the deformation.
"""

import hashlib
import json
import os
import stat
import threading
import tokenize
from collections import OrderedDict
from pathlib import Path

import numpy as np
from numpy.lib import format as npy_format

from .atomic_io import atomic_path, atomic_write_text
from .errors import OutputError

FORMAT = "neuralmls-weight-cache"
VERSION = 2
DTYPE = np.dtype("<f4")
MAX_META_BYTES = 1 << 16


def points_key(points):
    """sha256 of points as contiguous little-endian float32 (n, 3)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4"))
    return hashlib.sha256(pts.tobytes()).hexdigest()


def entry_binding(rig_sha256, points, k):
    """(key, binding) of the entry for ``points`` (n, 3) evaluated by a rig with k outputs.

    binding : {"rig_sha256", "points_sha256", "shape": [n, k], "dtype"} - what a disk
        entry's metadata must name exactly
    """
    points_sha = points_key(points)
    binding = {"rig_sha256": str(rig_sha256), "points_sha256": points_sha,
               "shape": [int(len(points)), int(k)], "dtype": DTYPE.str}
    return f"{rig_sha256[:32]}-{points_sha[:32]}-{int(k)}", binding


class CacheEntryRejected(Exception):
    """A disk entry that must not be used (reason in the message)."""


class WeightCache:
    """Bounded LRU of logits arrays keyed by (rig digest, points sha256, k).

    max_bytes : in-memory budget; least recently used entries are dropped past it
    directory : optional folder for persistent entries (created on first write)
    """

    def __init__(self, max_bytes=1 << 30, directory=None):
        self.max_bytes = int(max_bytes)
        self.directory = Path(directory) if directory else None
        self._entries = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self._write_failed = False
        self.hits = 0
        self.misses = 0
        self.warnings = []  # one-line notes: disk entries ignored, disk writes abandoned

    def __len__(self):
        return len(self._entries)

    @staticmethod
    def key(rig_sha256, points, k):
        return entry_binding(rig_sha256, points, k)[0]

    def take_warnings(self):
        """The warnings gathered so far (then forgotten)."""
        with self._lock:
            out, self.warnings = self.warnings, []
        return out

    def _warn(self, text):
        with self._lock:
            self.warnings.append(text)

    def get(self, key, binding, check=None):
        """Cached logits (n, k) float32 read-only, or None.

        check : callable(logits) -> None or a reason (str); applied to disk entries only
        """
        with self._lock:
            arr = self._entries.get(key)
            if arr is not None:
                self._entries.move_to_end(key)
                self.hits += 1
                return arr
        arr = self._load(key, binding, check)
        with self._lock:
            if arr is None:
                self.misses += 1
                return None
            self.hits += 1
        self._store_memory(key, arr)
        return arr

    def put(self, key, logits, binding):
        logits = np.ascontiguousarray(logits, dtype=np.float32)
        logits.setflags(write=False)
        self._store_memory(key, logits)
        if self.directory is not None and not self._write_failed:
            self._save(key, logits, binding)
        return logits

    def clear(self):
        with self._lock:
            self._entries.clear()
            self._bytes = 0

    def _store_memory(self, key, arr):
        if arr.nbytes > self.max_bytes:
            return
        with self._lock:
            old = self._entries.pop(key, None)
            if old is not None:
                self._bytes -= old.nbytes
            self._entries[key] = arr
            self._bytes += arr.nbytes
            while self._bytes > self.max_bytes and self._entries:
                _, dropped = self._entries.popitem(last=False)
                self._bytes -= dropped.nbytes

    def _paths(self, key):
        return self.directory / f"{key}.npy", self.directory / f"{key}.json"

    def _load(self, key, binding, check):
        if self.directory is None:
            return None
        data_path, meta_path = self._paths(key)
        try:
            arr = _read_entry(data_path, meta_path, binding)
            reason = check(arr) if check is not None else None
            if reason:
                raise CacheEntryRejected(reason)
        except FileNotFoundError:
            return None
        except NotADirectoryError:
            return None  # the folder is a file: saving will say so
        except OSError as exc:
            self._warn(f"weight cache entry {data_path} unreadable ({exc.strerror or exc}); "
                       "recomputing")
            return None
        except CacheEntryRejected as exc:
            self._warn(f"weight cache entry {data_path} ignored ({exc}); recomputing")
            return None
        return arr

    def _save(self, key, arr, binding):
        data_path, meta_path = self._paths(key)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            h = hashlib.sha256()
            with atomic_path(data_path) as tmp, open(tmp, "wb") as fh:
                npy_format.write_array_header_1_0(fh, {"descr": DTYPE.str, "fortran_order": False,
                                                       "shape": arr.shape})
                data = arr.astype(DTYPE, copy=False).tobytes()
                h.update(data)
                fh.write(data)
            meta = {"format": FORMAT, "version": VERSION, **binding, "data_sha256": h.hexdigest()}
            atomic_write_text(meta_path, json.dumps(meta))
        except (OSError, OutputError) as exc:
            self._write_failed = True
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            self._warn(f"cannot write the weight cache in {self.directory} ({reason}); "
                       "going on without it")


def _reject(msg):
    raise CacheEntryRejected(msg)


def _read_entry(data_path, meta_path, binding):
    """The verified (n, k) float32 array of one disk entry; CacheEntryRejected otherwise."""
    meta = _read_meta(meta_path)
    expected = {"format": FORMAT, "version": VERSION, **binding}
    for field, value in expected.items():
        if meta.get(field) != value:
            _reject(f"its metadata's {field} is {str(meta.get(field))[:80]!r}, expected "
                    f"{str(value)[:80]!r}")
    if not isinstance(meta.get("data_sha256"), str):
        _reject("its metadata has no data_sha256")
    shape = tuple(binding["shape"])
    nbytes = shape[0] * shape[1] * DTYPE.itemsize
    st = os.stat(data_path)
    if not stat.S_ISREG(st.st_mode):
        _reject("not a regular file")
    with open(data_path, "rb") as fh:
        try:
            version = npy_format.read_magic(fh)
            reader = {(1, 0): npy_format.read_array_header_1_0,
                      (2, 0): npy_format.read_array_header_2_0}.get(version)
            if reader is None:
                _reject(f".npy format version {version}")
            got_shape, fortran, dtype = reader(fh)
        except (ValueError, SyntaxError, TypeError, OverflowError, tokenize.TokenError,
                RecursionError, MemoryError) as exc:  # numpy tokenizes and evaluates it
            _reject(f"malformed .npy header ({str(exc)[:80]})")
        if tuple(got_shape) != shape or fortran or dtype != DTYPE:
            _reject(f"its header declares {dtype} {tuple(got_shape)}"
                    f"{' Fortran order' if fortran else ''}, expected {DTYPE} {shape}")
        if st.st_size != fh.tell() + nbytes:
            _reject(f"{st.st_size - fh.tell()} data bytes for a ({shape[0]}, {shape[1]}) "
                    f"float32 array of {nbytes}")
        raw = fh.read(nbytes)
    if len(raw) != nbytes:
        _reject("truncated")
    if hashlib.sha256(raw).hexdigest() != meta["data_sha256"]:
        _reject("its data does not match its sha256")
    arr = np.frombuffer(raw, dtype=DTYPE).reshape(shape)  # read-only (backed by bytes)
    if not np.isfinite(arr).all():
        _reject("it holds NaN or infinite logits")
    return arr.astype(np.float32, copy=False)


def _read_meta(meta_path):
    with open(meta_path, "rb") as fh:
        raw = fh.read(MAX_META_BYTES + 1)
    if len(raw) > MAX_META_BYTES:
        _reject("its metadata file is too large")
    try:
        meta = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        _reject("its metadata is not JSON")
    if not isinstance(meta, dict):
        _reject(f"its metadata is a JSON {type(meta).__name__}, not an object")
    return meta


DEFAULT_CACHE = WeightCache()
