"""WeightCache: network logits per (rig model, rest points), in memory and on disk.

MLS weights depend only on the rest pose and the temperature, never on the
displacements, so the expensive MLP pass is done once per asset: the cache keeps
the *logits*, and any temperature then costs one softmax. Keys are the rig model's
sha256 and the sha256 of the rest points (float32 bytes), so a changed rig or a
changed asset can never hit a stale entry.

On disk (optional) an entry is ``<key>.npy`` (loaded with ``allow_pickle=False``)
beside ``<key>.json`` recording its shape and sha256; an entry whose bytes do not
match is ignored and rewritten.
"""

import hashlib
import io
import json
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from neuralmls.atomic_io import atomic_path, atomic_write_text


def points_key(points):
    """sha256 of points as contiguous little-endian float32 (n, 3)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4"))
    return hashlib.sha256(pts.tobytes()).hexdigest()


class WeightCache:
    """Bounded LRU of logits arrays keyed by (model sha256, points sha256).

    max_bytes : in-memory budget; least recently used entries are dropped past it
    directory : optional folder for persistent entries (created on first write)
    """

    def __init__(self, max_bytes=1 << 30, directory=None):
        self.max_bytes = int(max_bytes)
        self.directory = Path(directory) if directory else None
        self._entries = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self):
        return len(self._entries)

    @staticmethod
    def key(model_sha256, points):
        return f"{model_sha256[:32]}-{points_key(points)[:32]}"

    def get(self, key, k=None):
        with self._lock:
            arr = self._entries.get(key)
            if arr is not None:
                self._entries.move_to_end(key)
                self.hits += 1
                return arr
        arr = self._load(key, k)
        with self._lock:
            if arr is None:
                self.misses += 1
                return None
            self.hits += 1
        self._store_memory(key, arr)
        return arr

    def put(self, key, logits):
        logits = np.ascontiguousarray(logits, dtype=np.float32)
        logits.setflags(write=False)
        self._store_memory(key, logits)
        if self.directory is not None:
            self._save(key, logits)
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

    def _load(self, key, k):
        if self.directory is None:
            return None
        data_path, meta_path = self._paths(key)
        try:
            meta = json.loads(meta_path.read_text())
            raw = data_path.read_bytes()
        except (OSError, ValueError):
            return None
        if hashlib.sha256(raw).hexdigest() != meta.get("sha256"):
            return None
        try:
            arr = np.load(io.BytesIO(raw), allow_pickle=False)
        except (ValueError, OSError):
            return None
        if arr.dtype != np.float32 or arr.ndim != 2 or list(arr.shape) != meta.get("shape") or (
                k is not None and arr.shape[1] != k):
            return None
        arr.setflags(write=False)
        return arr

    def _save(self, key, arr):
        self.directory.mkdir(parents=True, exist_ok=True)
        data_path, meta_path = self._paths(key)
        with atomic_path(data_path) as tmp, open(tmp, "wb") as fh:
            np.save(fh, arr, allow_pickle=False)
        digest = hashlib.sha256(data_path.read_bytes()).hexdigest()
        atomic_write_text(meta_path, json.dumps({"shape": list(arr.shape), "sha256": digest}))


DEFAULT_CACHE = WeightCache()
