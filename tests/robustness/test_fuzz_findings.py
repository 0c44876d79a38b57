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


def _fuzz_targets():
    import sys

    from conftest import ROOT
    sys.path.insert(0, str(ROOT / "fuzz"))
    import targets
    return targets


def test_obj_last_line_ending_in_a_carriage_return(tmp_path):
    """fuzz diff_obj: a file whose last line has no newline but ends in '\\r' kept that CR
    on the compiled path (splicing keeps every byte it does not replace) and lost it on
    the numpy path (a line ending was only '\\n' or '\\r\\n'). Both keep it now."""
    import pytest

    from neuralmls.runtime.formats.obj.document import parse_obj
    targets = _fuzz_targets()
    paths = [True, False] if targets.compiled_available() is None else [False]
    for raw in (b"v 1 2 3\nv 0 1 0\r", b"v 1 2 3\r", b"v 1 2 3\nv 0 1 0 \r", b"v 1 2 3\r\r"):
        path = tmp_path / "a.obj"
        path.write_bytes(raw)
        outs = []
        for compiled in paths:
            with targets.text_path(compiled):
                doc = parse_obj(path)
                moved = np.asarray(doc.positions, dtype=np.float64) + 0.5
                outs.append(bytes(doc.render_bytes(moved)))
        assert all(o == outs[0] for o in outs), (raw, outs)
        assert outs[0].endswith(b"\r") and outs[0].count(b"\n") == raw.count(b"\n"), (raw, outs)
    if len(paths) == 1:
        pytest.skip("compiled text kernels unavailable: only the numpy path was checked")


def test_ply_element_name_with_a_carriage_return_gives_a_one_line_error(tmp_path):
    """fuzz ply_ascii: an element name holding '\\r' went into the 'header declares ...
    but the body holds only ...' message as it was, so the message was not one line;
    names read from the file are quoted with escapes when they hold control characters."""
    import pytest

    from neuralmls.runtime.errors import AssetError
    from neuralmls.runtime.formats import open_asset
    path = tmp_path / "a.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                     b"property float y\nproperty float z\nelement fa\rce 50\n"
                     b"property list uchar int vertex_indices\nend_header\n0 0 0\n")
    with pytest.raises(AssetError) as err:
        open_asset(path)
    text = str(err.value)
    assert "\r" not in text and "\n" not in text and "'fa\\rce': 50" in text


def test_obj_face_mixing_corner_forms_with_a_zero_texture_index(tmp_path):
    """fuzz diff_obj: in a face mixing corner forms ('1//1 2 3/0'), the corner-by-corner
    reader refused the texture-coordinate index 0 while the bulk and compiled readers
    (whose tables hold 0 for "none") took it as absent, as they do in a face of one form.
    Every reader takes a 0 texture or normal index as absent now; a vertex index 0 stays
    an error."""
    import pytest

    from neuralmls.runtime.errors import AssetError
    from neuralmls.runtime.formats.obj.document import parse_obj
    targets = _fuzz_targets()
    paths = [True, False] if targets.compiled_available() is None else [False]
    head = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\n"
    for face in (b"f 1//1 2 3/0\n", b"f 1/0 2/0 3/0\n", b"f 1//1 2 3//0\n"):
        path = tmp_path / "a.obj"
        path.write_bytes(head + face)
        got = []
        for compiled in paths:
            with targets.text_path(compiled):
                doc = parse_obj(path)
                got.append(np.asarray(doc.triangles()).tolist())
        assert got == [[[0, 1, 2]]] * len(paths), (face, got)
    path.write_bytes(head + b"f 1//1 0 3/1\n")
    for compiled in paths:
        with targets.text_path(compiled), pytest.raises(AssetError, match="index 0 is not valid"):
            parse_obj(path)
