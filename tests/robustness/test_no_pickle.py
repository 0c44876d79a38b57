"""Rig artifacts and caches are never unpickled; any torch checkpoint read is weights-only."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SOURCES = [p for d in ("runtime", "exporters", "training", "neuralmls") for p in (ROOT / d).rglob("*.py")]


def test_sources_found():
    assert len(SOURCES) > 15


def test_no_pickle_anywhere_in_the_package():
    for path in SOURCES:
        text = path.read_text()
        assert not re.search(r"^\s*(import|from)\s+(c?pickle|dill|joblib)\b", text, re.M), path
        assert "allow_pickle=True" not in text, path
        for call in re.findall(r"torch\.load\([^)]*\)", text):
            assert "weights_only=True" in call, (path, call)


def test_cache_and_rig_reads_refuse_pickles(tmp_path):
    import io
    import pickle

    import numpy as np
    import pytest

    from neuralmls.runtime.errors import RigError
    from neuralmls.runtime.rig_format import read_rig
    from neuralmls.runtime import WeightCache

    # a pickled object array planted as a cache entry (metadata naming it) is ignored
    from neuralmls.runtime.weight_cache import entry_binding
    cache = WeightCache(directory=tmp_path)
    key, binding = entry_binding("a" * 64, np.zeros((1, 3)), 1)
    buf = io.BytesIO()
    np.save(buf, np.array([[object()]], dtype=object), allow_pickle=True)
    (tmp_path / f"{key}.npy").write_bytes(buf.getvalue())
    import hashlib
    import json
    (tmp_path / f"{key}.json").write_text(json.dumps(
        {"format": "neuralmls-weight-cache", "version": 2, **binding,
         "data_sha256": hashlib.sha256(buf.getvalue()).hexdigest()}))
    assert cache.get(key, binding) is None
    assert "header declares object" in cache.take_warnings()[0]
    # a rig that is a pickle is rejected as not a rig
    (tmp_path / "evil.rig").write_bytes(pickle.dumps({"format": "neuralmls-rig"}))
    with pytest.raises(RigError, match="not a rig package"):
        read_rig(tmp_path / "evil.rig")
