"""The sixth room (runtime/formats/mesh/): STL (binary and ASCII) and OFF read through
trimesh and written back in the same format; hostile files refused in one line with
nothing written; and ``Rig.deform_mesh`` for a ``trimesh.Trimesh``."""

import json

import numpy as np
import pytest

from neuralmls.cli import main
from neuralmls.runtime import Rig

trimesh = pytest.importorskip("trimesh")

from neuralmls.runtime.formats import format_for  # noqa: E402


@pytest.fixture(scope="module")
def teapot_mesh(teapot_paths):
    """The bundled teapot as a triangle mesh (its quads split), vertices as in the file."""
    return trimesh.load(teapot_paths[0], force="mesh", process=False)


def _deform(rig, src, out, cp, *extra):
    return main(["deform", str(rig), str(src), "-d", f"{cp}:tall_lid", "-o", str(out), "-q",
                 *extra])


def _expected(rig, points, cp):
    spec = json.loads(open(cp).read())
    offsets = next(d for d in spec["deformations"] if d["name"] == "tall_lid")["offsets"]
    targets = {c["name"]: np.add(c["position"], offsets.get(c["name"], 0.0))
               for c in spec["control_points"]}
    return rig.deform(points, targets)


def test_the_room_registers_stl_and_off():
    assert format_for("a.STL").name == "stl" and format_for("b.off").name == "off"


def test_binary_stl_keeps_header_and_attributes_and_recomputes_facet_normals(
        teapot_rig, teapot_paths, teapot_mesh, tmp_path, capsys):
    src = tmp_path / "teapot.stl"
    raw = bytearray(trimesh.exchange.stl.export_stl(teapot_mesh))
    raw[:80] = b"made by a CAD tool".ljust(80, b" ")
    records = np.frombuffer(raw, np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)),
                                           ("a", "<u2")]), offset=84).copy()
    records["a"] = np.arange(len(records)) % 65535  # colour words
    src.write_bytes(bytes(raw[:84]) + records.tobytes())
    out = tmp_path / "out.stl"
    assert _deform(teapot_rig, src, out, teapot_paths[1], "--json") == 0
    report = json.loads(capsys.readouterr().out)
    assert any("facet normal(s) recomputed" in n for n in report["notes"])
    data = out.read_bytes()
    assert len(data) == len(src.read_bytes()) and data[:80] == bytes(raw[:80])
    got = np.frombuffer(data, records.dtype, offset=84)
    np.testing.assert_array_equal(got["a"], records["a"])
    rest = records["v"].reshape(-1, 3).astype(np.float64)
    want = _expected(Rig.load(teapot_rig), rest, teapot_paths[1]).astype(np.float32)
    np.testing.assert_array_equal(got["v"].reshape(-1, 3), want)
    moved = trimesh.Trimesh(got["v"].reshape(-1, 3), np.arange(len(rest)).reshape(-1, 3),
                            process=False)
    np.testing.assert_allclose(got["n"], moved.face_normals, atol=1e-6)
    assert not np.allclose(got["n"], records["n"], atol=1e-3)  # they did change


def test_ascii_stl_and_off_are_written_back_in_their_format(teapot_rig, teapot_paths,
                                                           teapot_mesh, tmp_path):
    rig = Rig.load(teapot_rig)
    stl = tmp_path / "t.stl"
    stl.write_text(trimesh.exchange.stl.export_stl_ascii(teapot_mesh).replace(
        "solid ", "solid teapot", 1))
    off = tmp_path / "t.off"
    off.write_text(trimesh.exchange.off.export_off(teapot_mesh, digits=9))
    for src, suffix in ((stl, ".stl"), (off, ".off")):
        out = tmp_path / f"out{suffix}"
        assert _deform(teapot_rig, src, out, teapot_paths[1]) == 0
        rest = trimesh.load(src, process=False)
        back = trimesh.load(out, process=False)
        np.testing.assert_array_equal(back.faces, rest.faces)
        want = _expected(rig, np.asarray(rest.vertices), teapot_paths[1])
        np.testing.assert_allclose(back.vertices, want, atol=1e-6)
        assert not np.allclose(back.vertices, rest.vertices, atol=1e-3)
    assert out.read_text().startswith("OFF\n")
    assert (tmp_path / "out.stl").read_text().startswith("solid teapot")


def test_an_stl_must_be_written_as_stl(teapot_rig, teapot_paths, teapot_mesh, tmp_path,
                                       capsys):
    src = tmp_path / "t.stl"
    src.write_bytes(trimesh.exchange.stl.export_stl(teapot_mesh))
    assert _deform(teapot_rig, src, tmp_path / "o.off", teapot_paths[1]) == 2
    assert "output must be the same format as the input (stl" in capsys.readouterr().err
    assert not (tmp_path / "o.off").exists()


HOSTILE = [
    ("truncated.stl", None, "not a readable STL file"),  # a binary STL cut short
    ("garbage.stl", bytes(range(256)) * 8, "not a readable STL file"),
    ("empty.stl", b"", "not a readable STL file"),
    ("index.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "not a readable OFF file"),
    ("short.off", b"OFF\n5 1 0\n0 0 0\n1 0 0\n", "not a readable OFF file"),
    ("nan.off", b"OFF\n3 1 0\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n", "NaN or infinite"),
    ("huge.off", b"OFF\n3 1 0\n0 0 0\n1e300 0 0\n0 1 0\n3 0 1 2\n", "out of range"),
    ("header.off", b"OFF\n-3 1 0\n", "no vertices"),
]


@pytest.mark.parametrize("name, data, message", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_meshes_are_one_line_errors_with_nothing_written(
        name, data, message, teapot_rig, teapot_paths, teapot_mesh, tmp_path, capsys):
    if data is None:
        data = trimesh.exchange.stl.export_stl(teapot_mesh)[:-7]
    src = tmp_path / name
    src.write_bytes(data)
    out = tmp_path / ("o" + src.suffix)
    assert _deform(teapot_rig, src, out, teapot_paths[1]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("neuralmls: error: ") and message in err[0], err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == [name]


def test_a_text_mesh_beyond_its_bound_is_refused_before_parsing(monkeypatch, tmp_path):
    from neuralmls.runtime.errors import AssetError
    from neuralmls.runtime.formats.mesh import format as mesh_format
    monkeypatch.setattr(mesh_format, "MAX_TEXT_BYTES", 64)
    src = tmp_path / "big.off"
    src.write_bytes(b"OFF\n3 1 0\n" + b"0 0 0\n" * 20 + b"3 0 1 2\n")
    with pytest.raises(AssetError, match="more than a text OFF file may hold"):
        mesh_format.read_mesh(src)


def test_deform_mesh_moves_vertices_and_refits_normals_as_the_obj_path_does(
        teapot_rig, teapot_paths, teapot_mesh, tmp_path):
    from neuralmls.runtime.deform import deform
    from neuralmls.runtime.formats.obj.document import parse_obj
    rig = Rig.load(teapot_rig)
    mesh = teapot_mesh.copy()
    rest_v, rest_n = mesh.vertices.copy(), mesh.vertex_normals.copy()
    spec = json.loads(open(teapot_paths[1]).read())
    offsets = next(d for d in spec["deformations"] if d["name"] == "tall_lid")["offsets"]
    targets = {c["name"]: np.add(c["position"], offsets.get(c["name"], 0.0))
               for c in spec["control_points"]}
    out = rig.deform_mesh(mesh, targets)
    assert isinstance(out, trimesh.Trimesh) and out is not mesh
    np.testing.assert_array_equal(mesh.vertices, rest_v)  # the input is not modified
    np.testing.assert_array_equal(out.faces, mesh.faces)
    np.testing.assert_array_equal(out.vertices, rig.deform(rest_v, targets))
    # the same mesh as an OBJ with one vn per vertex: its refitted normals are the same
    obj = tmp_path / "m.obj"
    lines = ["v %.17g %.17g %.17g" % tuple(p) for p in rest_v.tolist()]
    lines += ["vn %.17g %.17g %.17g" % tuple(n) for n in rest_n.tolist()]
    lines += ["f " + " ".join(f"{i + 1}//{i + 1}" for i in f) for f in mesh.faces.tolist()]
    obj.write_text("\n".join(lines) + "\n")
    deform(rig, obj, targets, tmp_path / "o.obj")
    doc = parse_obj(tmp_path / "o.obj")
    np.testing.assert_allclose(out.vertex_normals, doc.normals, atol=1e-6)
    assert not np.allclose(out.vertex_normals, rest_n, atol=1e-3)
