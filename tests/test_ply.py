"""Binary PLY read from its bytes and written back in its own layout: only x y z (and
nx ny nz) change; everything else - other properties, elements, comments - as read.
Other PLY layouts go through trimesh, with the same interface."""

import numpy as np
import pytest
from neuralmls.cli import main
from neuralmls.runtime import Rig
from neuralmls.runtime.formats import open_asset
from neuralmls.runtime.formats.ply.document import read_ply

VERTEX = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"),
          ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("quality", "f8")]
PLY_NAMES = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int"}


def _mesh(rng, n=300, corners=3):
    pts = rng.uniform(-0.3, 0.3, (n, 3))
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    faces = np.stack([rng.choice(n, corners, replace=False) for _ in range(2 * n)])
    return pts, normals, faces


def _binary_ply(pts, normals, faces, order="<", face_counts=None, flags=True):
    """A binary PLY: the VERTEX properties, faces (uchar count, int indices, uchar flags)
    and a trailing scalar element; comments in the header."""
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    head = ["ply", f"format {fmt} 1.0", "comment made by a test", f"element vertex {len(pts)}"]
    head += [f"property {PLY_NAMES[t]} {name}" for name, t in VERTEX]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    head += ["property uchar flags"] * flags + ["element material 2", "property float shine",
                                                "end_header"]
    rows = np.zeros(len(pts), dtype=[(name, order + t) for name, t in VERTEX])
    for axis, name in enumerate("xyz"):
        rows[name] = pts[:, axis]
        rows["n" + name] = normals[:, axis]
    rows["red"], rows["quality"] = np.arange(len(pts)) % 256, np.arange(len(pts)) * 0.5
    body = [rows.tobytes()]
    for i, face in enumerate(faces):
        count = len(face) if face_counts is None else face_counts[i]
        body.append(np.array([count], "u1").tobytes()
                    + np.asarray(face[:count], order + "i4").tobytes()
                    + np.array([i % 7], "u1").tobytes() * flags)
    body.append(np.array([0.25, 0.75], order + "f4").tobytes())
    return ("\n".join(head) + "\n").encode() + b"".join(body), rows


@pytest.mark.parametrize("order", ["<", ">"])
def test_binary_ply_is_read_from_its_bytes_like_trimesh_reads_it(tmp_path, rng, order):
    trimesh = pytest.importorskip("trimesh")
    pts, normals, faces = _mesh(rng)
    data, rows = _binary_ply(pts, normals, faces, order)
    path = tmp_path / "m.ply"
    path.write_bytes(data)
    doc = read_ply(path)
    assert doc.encoding == "binary"
    np.testing.assert_array_equal(doc.positions, pts.astype(np.float32))
    np.testing.assert_array_equal(doc.normals, normals.astype(np.float32))
    assert doc.triangles.tolist() == faces.tolist()
    ref = trimesh.load(path, process=False)
    np.testing.assert_array_equal(doc.positions, np.asarray(ref.vertices))
    assert doc.triangles.tolist() == np.asarray(ref.faces).tolist()


@pytest.mark.parametrize("order", ["<", ">"])
def test_deformed_binary_ply_keeps_its_layout_byte_for_byte(teapot_rig, tmp_path, rng, order):
    trimesh = pytest.importorskip("trimesh")
    pts, normals, faces = _mesh(rng)
    data, rows = _binary_ply(pts, normals, faces, order)
    src, out = tmp_path / "m.ply", tmp_path / "out.ply"
    src.write_bytes(data)
    cp = tmp_path / "cp.json"
    cp.write_text('{"deformations": [{"name": "lift", "targets": {"spout_tip": [0, 0.25, -0.3]}}]}')
    assert main(["deform", str(teapot_rig), str(src), "-d", f"{cp}:lift", "-o", str(out),
                 "-q"]) == 0
    assert src.read_bytes() == data
    got = out.read_bytes()
    assert len(got) == len(data)
    body = data.index(b"end_header\n") + len(b"end_header\n")
    assert got[:body] == data[:body]  # the header, comments included
    end = body + rows.nbytes
    assert got[end:] == data[end:]  # faces, their flags and the trailing element
    new = np.frombuffer(got, dtype=rows.dtype, count=len(rows), offset=body)
    for name in ("red", "green", "blue", "quality"):
        np.testing.assert_array_equal(new[name], rows[name])
    rig = Rig.load(teapot_rig)
    want = rig.deform(pts.astype(np.float32).astype(np.float64),
                      {"spout_tip": (0.0, 0.25, -0.3)})
    moved = np.stack([new[a].astype(np.float64) for a in "xyz"], axis=1)
    np.testing.assert_allclose(moved, want, atol=1e-6)
    turned = np.stack([new["n" + a].astype(np.float64) for a in "xyz"], axis=1)
    assert not np.allclose(turned, normals, atol=1e-4)  # refitted to the deformed faces
    np.testing.assert_allclose(np.linalg.norm(turned, axis=1), 1.0, atol=1e-5)
    back = trimesh.load(out, process=False)  # a real reader takes it
    np.testing.assert_allclose(np.asarray(back.vertices), moved)


def test_quads_are_fanned_and_mixed_polygons_are_read(tmp_path, rng):
    """Uniform quads as one view; mixed triangles and quads (as Blender writes them, and
    trimesh cannot read) by a pass over the counts."""
    pts, normals, quads = _mesh(rng, corners=4)
    path = tmp_path / "q.ply"
    path.write_bytes(_binary_ply(pts, normals, quads)[0])
    doc = read_ply(path)
    assert doc.encoding == "binary" and len(doc.triangles) == 2 * len(quads)
    assert doc.triangles[:2].tolist() == [quads[0][[0, 1, 2]].tolist(),
                                          quads[0][[0, 2, 3]].tolist()]
    counts = [3 if i % 2 else 4 for i in range(len(quads))]
    for flags in (False, True):
        path.write_bytes(_binary_ply(pts, normals, quads, face_counts=counts, flags=flags)[0])
        doc = read_ply(path)
        assert doc.encoding == "binary"
        assert len(doc.triangles) == sum(c - 2 for c in counts)
        assert doc.triangles[:3].tolist() == [quads[0][[0, 1, 2]].tolist(),
                                              quads[0][[0, 2, 3]].tolist(),
                                              quads[1][[0, 1, 2]].tolist()]
    asset = open_asset(path)
    assert len(asset.points) == len(pts)


def test_ascii_ply_goes_through_trimesh(tmp_path):
    pytest.importorskip("trimesh")
    path = tmp_path / "a.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                    "property float y\nproperty float z\nelement face 1\n"
                    "property list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    doc = read_ply(path)
    assert doc.encoding == "ascii" and doc.triangles.tolist() == [[0, 1, 2]]


@pytest.mark.parametrize("bad, needle", [(7, "face 2 refers to vertex 7"),
                                         (-1, "face 2 refers to vertex -1")])
def test_binary_face_naming_a_missing_vertex_is_one_line(teapot_rig, tmp_path, capsys, bad,
                                                        needle):
    pts = np.eye(3)
    faces = np.array([[0, 1, 2], [0, 1, bad]])
    path = tmp_path / "b.ply"
    path.write_bytes(_binary_ply(pts, np.eye(3), faces)[0])
    cp = tmp_path / "cp.json"
    cp.write_text('{"deformations": [{"name": "up", "offsets": {}}]}')
    out = tmp_path / "o.ply"
    assert main(["deform", str(teapot_rig), str(path), "-d", f"{cp}:up", "-o", str(out)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and not out.exists()


def _head(*lines, fmt="binary_little_endian"):
    return ("\n".join(["ply", f"format {fmt} 1.0", *lines, "end_header"]) + "\n").encode()


XYZ = ["property float x", "property float y", "property float z"]
FACES = ["element face 2", "property list uchar int vertex_indices"]
QUAD = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "<f4").tobytes()


def _tri(count, *corners, ctype="u1"):
    return np.array([count], ctype).tobytes() + np.array(corners, "<i4").tobytes()


GOOD_FACES = _tri(3, 0, 1, 2) + _tri(3, 0, 2, 3)

# (name, file bytes, message): every one is refused in one line (exit 3), nothing written
HOSTILE = [
    ("misspelled-property", _head("element vertex 4", *XYZ[:2], "proprety float z", *FACES)
     + QUAD + GOOD_FACES, "unknown PLY header line"),
    ("negative-corner-count", _head("element vertex 4", *XYZ, "element face 2",
                                    "property list char int vertex_indices")
     + QUAD + _tri(3, 0, 1, 2, ctype="i1") + _tri(-1, 0, 2, 3, ctype="i1"), "count of -1"),
    ("corner-count-past-the-end", _head("element vertex 4", *XYZ, *FACES)
     + QUAD + _tri(3, 0, 1, 2) + _tri(255, 0, 2, 3), "runs past the end"),
    ("duplicate-property", _head("element vertex 4", *XYZ, "property float z", *FACES)
     + QUAD + GOOD_FACES, "property 'z' of element 'vertex' twice"),
    ("duplicate-element", _head("element vertex 4", *XYZ, "element vertex 4", *XYZ, *FACES)
     + QUAD + QUAD + GOOD_FACES, "element 'vertex' twice"),
    ("short-list-property", _head("element vertex 4", *XYZ, "property list") + QUAD,
     "malformed PLY header line"),
    ("count-of-5000-digits", _head("element vertex " + "9" * 5000, *XYZ) + QUAD,
     "at most 18 digits"),
    ("unknown-format", _head("element vertex 4", *XYZ, fmt="binary_middle_endian") + QUAD,
     "unsupported PLY format"),
    ("no-format", b"ply\nelement vertex 4\n" + "\n".join(XYZ).encode() + b"\nend_header\n"
     + QUAD, "no 'format' line"),
    ("bytes-after-the-last-element", _head("element vertex 4", *XYZ) + QUAD + b"junk",
     "after the PLY's last element"),
    ("fewer-vertices-than-stored", _head("element vertex 2", *XYZ) + QUAD,
     "after the PLY's last element"),
    ("float-corner-indices", _head("element vertex 4", *XYZ, "element face 1",
                                   "property list uchar float vertex_indices")
     + QUAD + b"\x03" + np.array([0.9, 2.5, 3.0], "<f4").tobytes(), "must be integers"),
    ("integer-coordinates", _head("element vertex 4", "property int x", "property int y",
                                  "property int z") + np.zeros((4, 3), "<i4").tobytes(),
     "are integers"),
    ("face-naming-vertex-9", _head("element vertex 4", *XYZ, *FACES) + QUAD
     + _tri(3, 0, 1, 2) + _tri(3, 0, 2, 9), "face 2 refers to vertex 9"),
    ("truncated-vertices", _head("element vertex 4", *XYZ) + QUAD[:40], "truncated"),
]


@pytest.mark.parametrize("name, data, message", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_ply_is_refused_in_one_line(teapot_rig, tmp_path, capsys, name, data, message):
    assert_refused_in_one_line(teapot_rig, tmp_path, capsys, data, message)


def assert_refused_in_one_line(teapot_rig, tmp_path, capsys, data, message):
    """``neuralmls deform`` of a PLY holding ``data``: exit 3, one error line (holding
    ``message`` unless None), nothing written, the input as it was."""
    src, out = tmp_path / "h.ply", tmp_path / "o.ply"
    src.write_bytes(data)
    cp = tmp_path / "cp.json"
    cp.write_text('{"deformations": [{"name": "up", "offsets": {}}]}')
    rc = main(["deform", str(teapot_rig), str(src), "-d", f"{cp}:up", "-o", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 3 and len(err) == 1 and err[0].startswith("neuralmls: error: "), (rc, err)
    assert message is None or message in err[0], err[0]
    assert not out.exists() and src.read_bytes() == data


@pytest.mark.parametrize("comment", ["comment see end_header", "comment xend_header",
                                     "comment a\x0bproperty float w", "obj_info made\fby x"])
def test_header_lines_end_only_at_newlines(tmp_path, comment):
    """'end_header' inside a comment does not end the header, and other control
    characters do not split a line: the file is read as its header says."""
    path = tmp_path / "c.ply"
    path.write_bytes(_head("element vertex 4", *XYZ, comment, *FACES) + QUAD + GOOD_FACES)
    doc = read_ply(path)
    assert doc.positions.tolist() == np.frombuffer(QUAD, "<f4").reshape(4, 3).tolist()
    assert doc.triangles.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_elements_between_and_after_are_walked_and_kept(tmp_path):
    """An edge list between vertices and faces, a texcoord list on the faces, a trailing
    element: read (faces right), and the file comes back with only positions changed."""
    head = _head("element vertex 4", *XYZ, "element edge 1",
                 "property list uchar int vertex_indices", "element face 2",
                 "property list uchar int vertex_indices", "property list uchar float texcoord",
                 "element material 1", "property uchar shine")
    faces = (_tri(3, 0, 1, 2) + b"\x02" + np.array([0.5, 0.5], "<f4").tobytes()
             + _tri(4, 0, 1, 2, 3) + b"\x00")
    data = head + QUAD + _tri(2, 0, 1) + faces + b"\x07"
    path = tmp_path / "e.ply"
    path.write_bytes(data)
    doc = read_ply(path)
    assert doc.triangles.tolist() == [[0, 1, 2], [0, 1, 2], [0, 2, 3]]
    moved = doc.positions + 1.0
    got = doc.render_bytes(moved)
    assert len(got) == len(data) and got[len(head) + 48:] == data[len(head) + 48:]
    assert np.array_equal(np.frombuffer(got, "<f4", 12, len(head)).reshape(4, 3), moved)


def test_nan_normals_are_left_as_read_with_a_warning(tmp_path, rng):
    pts, normals, faces = _mesh(rng)
    normals[7, 1] = np.nan
    src = tmp_path / "n.ply"
    src.write_bytes(_binary_ply(pts, normals, faces)[0])
    asset = open_asset(src)
    assert asset.normals is None
    assert any("1 vertex normal(s) are NaN/inf" in w for w in asset.warnings)


def test_ascii_ply_whose_faces_all_have_two_corners_deforms(teapot_rig, tmp_path):
    """trimesh cannot export a mesh without triangles: the points are written as a cloud."""
    src, out = tmp_path / "a.ply", tmp_path / "o.ply"
    src.write_text("ply\nformat ascii 1.0\nelement vertex 3\n" + "\n".join(XYZ) + "\n"
                   "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
                   "0 0 0\n0.1 0 0\n0 0.1 0\n2 0 1\n2 1 2\n")
    cp = tmp_path / "cp.json"
    cp.write_text('{"deformations": [{"name": "up", "offsets": {}}]}')
    assert main(["deform", str(teapot_rig), str(src), "-d", f"{cp}:up", "-o", str(out),
                 "-q"]) == 0
    assert len(read_ply(out).positions) == 3
