"""ASCII PLY read from its bytes and written back in its own layout: only the x y z (and
nx ny nz) values of each vertex row change; every other value, separator, line ending,
comment and element comes back as read. Read as the binary file of the same content is
read; deformed the same."""

import numpy as np
import pytest
from neuralmls.cli import main
from neuralmls.runtime.formats import text_io, text_io_kernel
from neuralmls.runtime.formats.ply import kernel as ply_kernel
from neuralmls.runtime.formats.ply.document import read_ply
from test_ply import VERTEX, _binary_ply, _mesh, assert_refused_in_one_line

PLY_NAMES = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int"}
LIFT = '{"deformations": [{"name": "lift", "targets": {"spout_tip": [0, 0.25, -0.3]}}]}'


def _ascii_twin(pts, normals, faces, crlf=False, messy=False):
    """The ASCII PLY of :func:`test_ply._binary_ply`'s content (the same float32 values,
    as %.9g), with CRLF endings, tabs, runs of spaces and blank lines when asked."""
    nl = "\r\n" if crlf else "\n"
    head = ["ply", "format ascii 1.0", "comment made by a test", f"element vertex {len(pts)}"]
    head += [f"property {PLY_NAMES[t]} {name}" for name, t in VERTEX]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices",
             "property uchar flags", "element material 2", "property float shine", "end_header"]
    rows = []
    p32, n32 = pts.astype(np.float32), normals.astype(np.float32)
    for i in range(len(pts)):
        values = ["%.9g" % v for v in p32[i].tolist()] + ["%.9g" % v for v in n32[i].tolist()]
        values += [str(i % 256), "0", "0", repr(i * 0.5)]
        sep = ("\t", "  ", " ")[i % 3] if messy else " "
        rows.append(sep.join(values) + (" " if messy and i % 5 == 0 else ""))
        if messy and i % 50 == 7:
            rows.append("   ")
    for i, face in enumerate(faces):
        rows.append(" ".join(str(v) for v in [len(face), *face.tolist(), i % 7]))
    rows += ["0.25", "0.75"]
    return (nl.join(head + rows) + nl).encode()


@pytest.fixture(params=["numpy", "compiled"])
def reader(request, monkeypatch):
    """Both readers: the numpy one, and the compiled scanner (numba) for any size."""
    if request.param == "compiled":
        if ply_kernel.kernels() is None:
            pytest.skip(f"numba kernels unavailable: {ply_kernel._KERNELS.error}")
        monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 0)
    used = []
    scan = ply_kernel.scan_ply_rows

    def spy(*args, **kwargs):
        got = scan(*args, **kwargs)
        used.append(got is not None)
        return got
    monkeypatch.setattr(ply_kernel, "scan_ply_rows", spy)
    return request.param, used


@pytest.mark.parametrize("crlf, messy", [(False, False), (True, False), (False, True),
                                         (True, True)])
def test_ascii_ply_deforms_like_its_binary_twin_and_keeps_its_layout(teapot_rig, tmp_path, rng,
                                                                     monkeypatch, crlf, messy,
                                                                     reader):
    pts, normals, faces = _mesh(rng)
    data = _ascii_twin(pts, normals, faces, crlf, messy)
    src, out, bsrc, bout = (tmp_path / n for n in ("a.ply", "a_out.ply", "b.ply", "b_out.ply"))
    src.write_bytes(data)
    bsrc.write_bytes(_binary_ply(pts, normals, faces)[0])
    doc, twin = read_ply(src), read_ply(bsrc)
    assert doc.encoding == "ascii"
    # vertices, faces, the trailing element: each by the scanner when it is on
    assert reader[1] == ([True, True, True] if reader[0] == "compiled" else [])
    for name in ("positions", "normals", "triangles"):
        assert np.array_equal(getattr(doc, name), getattr(twin, name)), name
    cp = tmp_path / "cp.json"
    cp.write_text(LIFT)
    for a, b in ((src, out), (bsrc, bout)):
        assert main(["deform", str(teapot_rig), str(a), "-d", f"{cp}:lift", "-o", str(b),
                     "-q"]) == 0
    assert src.read_bytes() == data
    got, want = read_ply(out), read_ply(bout)
    assert np.array_equal(got.positions, want.positions)  # the binary twin's float32s
    assert np.array_equal(got.normals, want.normals)
    assert not np.allclose(got.positions, doc.positions)
    nl = b"\r\n" if crlf else b"\n"
    old, new = data.split(nl), out.read_bytes().split(nl)
    assert len(old) == len(new)
    body = old.index(b"end_header") + 1
    assert new[:body] == old[:body]  # the header, comments included
    vertex_lines = [i for i in range(body, len(old)) if old[i].strip()][:len(pts)]
    for i in range(body, len(old)):
        if i not in vertex_lines:
            assert new[i] == old[i]  # blank lines, faces, flags, the trailing element
    for i in vertex_lines[:40]:
        assert old[i].split()[6:] == new[i].split()[6:]  # colours, quality as written
        assert old[i][-1:] == new[i][-1:]  # a trailing space too
    # the same bytes without numba (numpy splice, Python's formatting)
    monkeypatch.setattr(ply_kernel, "kernels", lambda: None)
    monkeypatch.setattr(text_io_kernel, "kernels", lambda: None)
    again = tmp_path / "again.ply"
    assert main(["deform", str(teapot_rig), str(src), "-d", f"{cp}:lift", "-o", str(again),
                 "-q"]) == 0
    assert again.read_bytes() == out.read_bytes()


def test_double_and_scattered_columns_are_written_in_their_own_precision(tmp_path, rng, reader):
    """x double, y/z floats with another property between, normals scattered: every
    value lands in its own place, doubles exactly (%.17g), floats as their float32."""
    head = ["ply", "format ascii 1.0", "element vertex 3", "property double x",
            "property float nx", "property float y", "property uchar tag", "property float z",
            "property float ny", "property float nz", "end_header"]
    rows = ["0.1 0 0.2 7 0.3 0 1", "1.5 0 2.5 8 3.5 1 0", "-1 1 -2 9 -3 0 0"]
    src = tmp_path / "s.ply"
    src.write_text("\n".join(head + rows) + "\n")
    doc = read_ply(src)
    assert doc.positions[0].tolist() == [0.1, float(np.float32(0.2)), float(np.float32(0.3))]
    moved = doc.positions + rng.normal(size=(3, 3))
    turned = np.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    (tmp_path / "o.ply").write_bytes(doc.render_bytes(moved, turned))
    back = read_ply(tmp_path / "o.ply")
    assert back.positions[:, 0].tolist() == moved[:, 0].tolist()  # double: exact
    assert back.positions[:, 1:].tolist() == moved[:, 1:].astype(np.float32).tolist()
    np.testing.assert_array_equal(back.normals, turned.astype(np.float32))
    lines = (tmp_path / "o.ply").read_text().splitlines()[len(head):]
    assert [ln.split()[3] for ln in lines] == ["7", "8", "9"]


def test_faces_with_more_lists_are_walked(tmp_path, reader):
    head = ["ply", "format ascii 1.0", "element vertex 4", "property float x",
            "property float y", "property float z", "element face 2",
            "property list uchar float texcoord", "property list uchar int vertex_indices",
            "end_header"]
    rows = ["0 0 0", "1 0 0", "1 1 0", "0 1 0", "2 0.5 0.5 3 0 1 2", "0 4 0 1 2 3"]
    path = tmp_path / "t.ply"
    path.write_text("\n".join(head + rows) + "\n")
    assert read_ply(path).triangles.tolist() == [[0, 1, 2], [0, 1, 2], [0, 2, 3]]
    assert reader[1] == ([True, True] if reader[0] == "compiled" else [])


def test_many_rows_with_several_lists_take_the_compiled_scanner(tmp_path, monkeypatch):
    """In a small file too: a Python walk over many such rows costs more than numba."""
    from neuralmls.runtime.formats.ply import ascii as ply_ascii
    if ply_kernel.kernels() is None:
        pytest.skip(f"numba kernels unavailable: {ply_kernel._KERNELS.error}")
    head = ["ply", "format ascii 1.0", "element vertex 4", "property float x",
            "property float y", "property float z", "element face 3",
            "property list uchar int vertex_indices", "property list uchar float texcoord",
            "element edge 2", "property list uchar int vertex_index", "end_header"]
    rows = ["0 0 0", "1 0 0", "1 1 0", "0 1 0", "3 0 1 2 2 0.5 0.5", "3 0 2 3 0", "4 0 1 2 3 0",
            "2 0 1", "2 1 2"]
    path = tmp_path / "w.ply"
    path.write_text("\n".join(head + rows) + "\n")
    walked = read_ply(path).triangles.tolist()
    used = []
    scan = ply_kernel.scan_ply_rows
    monkeypatch.setattr(ply_kernel, "scan_ply_rows",
                        lambda *a, **k: used.append(1) or scan(*a, **k))
    monkeypatch.setattr(ply_ascii, "WALK_ROWS", 2)
    assert read_ply(path).triangles.tolist() == walked == [[0, 1, 2], [0, 2, 3], [0, 1, 2],
                                                            [0, 2, 3]]
    assert len(used) == 2  # the faces and the edges


def _ascii(*rows, vertex=4, faces=None, props=("x", "y", "z")):
    head = ["ply", "format ascii 1.0", f"element vertex {vertex}"]
    head += [f"property float {p}" for p in props]
    if faces is not None:
        head += [f"element face {faces}", "property list uchar int vertex_indices"]
    return ("\n".join(head + ["end_header", *rows]) + "\n").encode()


QUAD = ["0 0 0", "1 0 0", "1 1 0", "0 1 0"]
HOSTILE = [
    ("a-short-vertex-row", _ascii("0 0 0", "1 0" + " " * 20, "1 1 0", "0 1 0"),
     "line 9: vertex row has 2 value(s), the header declares 3"),
    ("a-word-for-a-number", _ascii("0 0 0", "1 zero 0", "1 1 0", "0 1 0"),
     "line 9: 'zero' is not a number"),
    ("lines-after-the-last-element", _ascii(*QUAD, "9 9 9"), "1 line(s) after the PLY's last"),
    ("a-row-split-over-two-lines", _ascii("0 0", "0", "1 0 0", "1 1 0", "0 1 0"),
     "line 8: vertex row has 2 value(s), the header declares 3"),
    ("truncated-vertices", _ascii(*QUAD[:3], "", " " * 20), "ends inside element 'vertex'"),
    ("truncated-faces", _ascii(*QUAD, "3 0 1 2", faces=2), "ends inside element 'face'"),
    ("face-count-too-big", _ascii(*QUAD, "3 0 1 2", "4 0 1 2", faces=2),
     "line 15: face row has 4 value(s) but its corner count 4 needs 5"),
    ("face-naming-vertex-9", _ascii(*QUAD, "3 0 1 2", "3 0 2 9", faces=2),
     "face 2 refers to vertex 9"),
    ("negative-corner", _ascii(*QUAD, "3 0 1 -1", faces=1), "face 1 refers to vertex -1"),
    ("fractional-corner", _ascii(*QUAD, "3 0 1 2.5", faces=1), "refers to vertex 2.5"),
    ("negative-count", _ascii(*QUAD, "-1 0 1 2", faces=1), "corner count of -1"),
    ("end-header-without-newline", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty "
     b"float x\nproperty float y\nproperty float z\nend_header", "PLY has no vertices"),
    ("two-corner-lists", _ascii(*QUAD, "3 0 1 2 3 0 1 2", faces=1).replace(
        b"vertex_indices\n", b"vertex_indices\nproperty list uchar int vertex_index\n"),
     "two corner lists (vertex_indices and vertex_index)"),
    ("nan-coordinate", _ascii("0 0 0", "nan 0 0", "1 1 0", "0 1 0"), "NaN or infinite"),
    ("infinite-corner", _ascii(*QUAD, "3 0 1 inf", faces=1), "face 1 refers to vertex inf"),
    ("huge-corner", _ascii(*QUAD, "3 0 1 1e300", faces=1), "face 1 refers to vertex 1e+300"),
    ("infinite-count", _ascii(*QUAD, "inf 0 1 2", faces=1), "corner count of inf"),
    ("infinite-count-beside-another-list",
     _ascii(*QUAD, "inf 0 1 2 0", faces=1).replace(
         b"vertex_indices\n", b"vertex_indices\nproperty list uchar float texcoord\n"),
     "a vertex_indices count of inf does not fit the row"),
]


@pytest.mark.parametrize("name, data, message", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_ascii_ply_is_refused_in_one_line(teapot_rig, tmp_path, capsys, name, data,
                                                  message, reader):
    assert_refused_in_one_line(teapot_rig, tmp_path, capsys, data, message)


def test_unsure_numbers_and_many_digits_read_exactly(tmp_path, reader):
    """Numbers the compiled scanner cannot round exactly go to Python's float."""
    rows = ["0.1234567890123456789 1e-30 -3.5E+2", "123456789012345678901 2 3", "1 2 3"]
    head = ["ply", "format ascii 1.0", "element vertex 3", "property double x",
            "property double y", "property double z", "end_header"]
    path = tmp_path / "u.ply"
    path.write_text("\n".join(head + rows) + "\n")
    doc = read_ply(path)
    assert doc.positions.tolist() == [[float(t) for t in r.split()] for r in rows]
    assert reader[1] == ([True] if reader[0] == "compiled" else [])


def test_corners_with_many_digits_are_read_exactly(tmp_path, reader):
    """A corner index the compiled scanner cannot parse exactly goes to the numpy reader."""
    path = tmp_path / "d.ply"
    path.write_bytes(_ascii("0 0 0", "1 0 0", "0 1 0", "1 1 0", "4 1 2.0000000000000000 0 "
                            + " ".join(["3.0000000000000000"]), faces=1))
    assert read_ply(path).triangles.tolist() == [[1, 2, 0], [1, 0, 3]]
    assert reader[1] == ([True, False] if reader[0] == "compiled" else [])  # faces declined


def test_a_long_number_only_checked_keeps_the_compiled_scanner(tmp_path, reader):
    """A 21-digit value in a column that is not kept (a texcoord, a colour) is a number:
    the scanner checks it without needing it exact."""
    path = tmp_path / "t.ply"
    head = ["ply", "format ascii 1.0", "element vertex 3", "property float x",
            "property float y", "property float z", "property float quality", "element face 1",
            "property list uchar int vertex_indices", "property list uchar float texcoord",
            "end_header"]
    rows = ["0 0 0 0.123456789012345678901", "1 0 0 1", "0 1 0 2",
            "3 0 1 2 2 0.123456789012345678901 1"]
    path.write_text("\n".join(head + rows) + "\n")
    assert read_ply(path).triangles.tolist() == [[0, 1, 2]]
    assert reader[1] == ([True, True] if reader[0] == "compiled" else [])


def test_small_ascii_writes_do_not_load_numba(tmp_path):
    import subprocess
    import sys
    path = tmp_path / "s.ply"
    path.write_bytes(_ascii(*QUAD))
    code = ("import sys; from neuralmls.runtime.formats.ply.document import read_ply; "
            f"d = read_ply({str(path)!r}); d.render_bytes(d.positions + 1.0); "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"


def test_errors_name_the_right_line_past_the_first_block(tmp_path, monkeypatch, reader):
    from neuralmls.runtime.formats.ply import ascii as ply_ascii
    monkeypatch.setattr(ply_ascii, "CHUNK_LINES", 3)
    rows = ["%d 0 0" % i for i in range(20)]
    rows[13] = "0 zz 0"
    path = tmp_path / "l.ply"
    path.write_bytes(_ascii(*rows, vertex=20))
    with pytest.raises(Exception, match="line 21: 'zz' is not a number"):
        read_ply(path)


def test_float_values_beyond_float32_become_inf_quietly(teapot_rig, tmp_path, capsys, reader):
    """As in a binary file: a float property cannot hold 1e39; the normals holding it are
    left as read, with our warning and no numpy one."""
    src, out = tmp_path / "f.ply", tmp_path / "o.ply"
    src.write_bytes(_ascii("0 0 0 0 0 1e39", "0.1 0 0 0 0 1", "0 0.1 0 0 0 1", vertex=3,
                           props=("x", "y", "z", "nx", "ny", "nz")))
    cp = tmp_path / "cp.json"
    cp.write_text('{"deformations": [{"name": "up", "offsets": {}}]}')
    assert main(["deform", str(teapot_rig), str(src), "-d", f"{cp}:up", "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "RuntimeWarning" not in err and "vertex normal(s) are NaN/inf" in err


def test_a_large_ascii_cloud_is_read_in_blocks(tmp_path, rng, monkeypatch):
    """Blocks of a few rows give the same document and bytes as one block."""
    from neuralmls.runtime.formats.ply import ascii as ply_ascii
    pts = rng.normal(size=(1000, 3)).astype(np.float32)
    path = tmp_path / "c.ply"
    path.write_bytes(_ascii(*["%.9g %.9g %.9g" % tuple(p) for p in pts.tolist()], vertex=1000))
    whole = read_ply(path)
    moved = whole.positions * 2.0
    want = whole.render_bytes(moved)
    monkeypatch.setattr(ply_ascii, "CHUNK_LINES", 7)
    monkeypatch.setattr(text_io, "SPLICE_LINES", 13)
    monkeypatch.setattr(text_io, "SPLICE_LINES_NUMPY", 11)
    monkeypatch.setattr(text_io, "SPLICE_BYTES", 100)
    doc = read_ply(path)
    assert np.array_equal(doc.positions, pts.astype(np.float64))
    assert doc.render_bytes(moved) == want
