"""Regression tests for what the fuzz harnesses (fuzz/, `make fuzz`) found: each input that
once ended in an uncaught exception (exit 70) or broke a documented rule, reduced to a
small case."""

import hashlib
import json

import numpy as np

from neuralmls.runtime.weight_cache import WeightCache, entry_binding


def _cache_entry(folder, npy_bytes):
    """A disk entry whose metadata is valid for its points and whose .npy is ``npy_bytes``."""
    points = np.linspace(0, 1, 300 * 3).reshape(300, 3)
    key, binding = entry_binding("ab" * 32, points, 4)
    folder.mkdir()
    meta = {"format": "neuralmls-weight-cache", "version": 2, **binding,
            "data_sha256": hashlib.sha256(b"").hexdigest()}
    (folder / f"{key}.json").write_text(json.dumps(meta))
    (folder / f"{key}.npy").write_bytes(npy_bytes)
    return key, binding


def test_weight_cache_npy_header_that_does_not_tokenize(tmp_path):
    """fuzz weight_cache: an unclosed '(' in the .npy header made numpy's header reader raise
    tokenize.TokenError, which escaped the cache (exit 70); a bad entry is a warning and a
    recompute."""
    header = b"{'descr': '<f4', 'fortran_order': False, 'shape': (3\xd0\xcf}"
    header = header.ljust(117) + b"\n"
    npy = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + bytes(4800)
    key, binding = _cache_entry(tmp_path / "c", npy)
    cache = WeightCache(directory=tmp_path / "c")
    assert cache.get(key, binding) is None
    (warning,) = cache.take_warnings()
    assert "malformed .npy header" in warning and "\n" not in warning
