"""OBJ in, OBJ out: only positions (and normals) change; real shapes deform as asked."""

import os
import shutil

import numpy as np
import pytest
from conftest import SHAPES, file_sha, shape_dir
from neuralmls.runtime import Rig, deform_obj
from neuralmls.runtime.formats.obj.document import parse_obj

from neuralmls.runtime.control_points import load_control_points

SHAPE_DEFORMATIONS = [("chair_a", "paper"), ("chair_b", "paper"), ("shapenet_plane_2", "user_study_1"),
                      ("shapenet_chair_2", "user_study_2"), ("teapot", "long_spout")]


def _non_vertex_lines(path):
    return [ln for ln in open(path, encoding="utf-8", errors="replace").read().splitlines()
            if not ln.startswith(("v ", "vn "))]


@pytest.mark.parametrize("name,deformation", SHAPE_DEFORMATIONS)
def test_obj_round_trip_on_real_shapes(trained_rig, tmp_path, name, deformation):
    trimesh = pytest.importorskip("trimesh")
    folder = shape_dir(name)
    work = tmp_path / name
    shutil.copytree(folder, work)  # the output sits beside the .mtl and textures it uses
    src = work / "model.obj"
    before = file_sha(src)
    rig = Rig.load(trained_rig(name))
    cpf = load_control_points(folder / "control_points.json")
    targets = cpf.deformation(deformation).resolve(rig.names, rig.control_points)
    out = work / "out.obj"
    report = deform_obj(rig, src, targets, out)
    assert file_sha(src) == before  # input untouched

    a, b = parse_obj(src), parse_obj(out)
    assert len(a.positions) == len(b.positions)
    assert _non_vertex_lines(src) == _non_vertex_lines(out)  # faces, vt, groups, materials
    assert not np.allclose(a.positions, b.positions)
    # trimesh reads both with identical topology and UVs
    ma = trimesh.load(src, process=False, force="mesh")
    mb = trimesh.load(out, process=False, force="mesh")
    np.testing.assert_array_equal(ma.faces, mb.faces)
    if getattr(ma.visual, "uv", None) is not None:
        np.testing.assert_array_equal(ma.visual.uv, mb.visual.uv)

    # deformed control points move toward their targets (nearest source vertex of each)
    moved = np.linalg.norm(targets - rig.control_points, axis=1) > 1e-9
    nearest = np.argmin(np.linalg.norm(a.positions[:, None] - rig.control_points[None], axis=2),
                        axis=0)
    d_before = np.linalg.norm(a.positions[nearest] - targets, axis=1)
    d_after = np.linalg.norm(b.positions[nearest] - targets, axis=1)
    assert d_after[moved].mean() < 0.5 * d_before[moved].mean()
    assert report.control_point_error < 0.05 * report.target_displacement


def test_vertex_normals_follow_the_face_and_w_and_comments_kept(teapot_rig, tmp_path):
    src = tmp_path / "quad.obj"
    src.write_text("# comment kept\nmtllib m.mtl\no quad\n"
                   "v 0 0 0 1.0\nv 0.1 0 0\nv 0.1 0.1 0\nv 0 0.1 0\n"
                   "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\nvn 0 0 1\n"
                   "usemtl red\ns 1\nf 1/1/1 2/2/1 3/3/2 4/4/2\n", encoding="utf-8")
    rig = Rig.load(teapot_rig)
    targets = rig.control_points.copy()
    targets[0] += (0.0, 0.05, -0.1)
    out = tmp_path / "quad_out.obj"
    deform_obj(rig, src, targets, out)
    text = out.read_text()
    assert text.startswith("# comment kept\nmtllib m.mtl\no quad\n")
    assert "f 1/1/1 2/2/1 3/3/2 4/4/2" in text and "usemtl red" in text
    doc = parse_obj(out)
    assert doc.v_tail[0] == " 1.0"
    np.testing.assert_allclose(np.linalg.norm(doc.normals, axis=1), 1.0, atol=1e-6)
    # both normals see only the one (flat) quad: they become its deformed face normal,
    # not the rotation at their first vertex
    p = doc.positions
    face_n = np.cross(p[2] - p[0], p[3] - p[1])
    face_n /= np.linalg.norm(face_n)
    np.testing.assert_allclose(doc.normals[0], face_n, atol=1e-6)
    np.testing.assert_allclose(doc.normals[1], face_n, atol=1e-6)


def test_point_clouds_xyz_and_ply(teapot_rig, teapot_paths, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    from neuralmls.runtime import deform_file
    pts = parse_obj(teapot_paths[0]).positions
    rig = Rig.load(teapot_rig)
    targets = {"spout_tip": (0.0, 0.2, -0.35)}
    expected = rig.deform(pts, targets)

    xyz = tmp_path / "cloud.xyz"
    xyz.write_text("# teapot points\n" + "".join(f"{x} {y} {z} 255 0 0\n" for x, y, z in pts))
    deform_file(rig, xyz, targets, tmp_path / "cloud_out.xyz")
    lines = (tmp_path / "cloud_out.xyz").read_text().splitlines()
    assert lines[0] == "# teapot points" and lines[1].endswith(" 255 0 0")
    got = np.array([[float(v) for v in ln.split()[:3]] for ln in lines[1:]])
    np.testing.assert_allclose(got, expected, atol=1e-7)

    ply = tmp_path / "cloud.ply"
    trimesh.PointCloud(pts).export(ply)
    deform_file(rig, ply, targets, tmp_path / "cloud_out.ply")
    back = trimesh.load(tmp_path / "cloud_out.ply", process=False)
    np.testing.assert_allclose(np.asarray(back.vertices), expected, atol=1e-5)


def test_shared_shapes_present_or_skipped():
    if not SHAPES.exists():
        pytest.skip("no shared data")
    assert len(list(SHAPES.glob("*/model.obj"))) >= 8


@pytest.mark.parametrize("name", ["chair_a", "shapenet_chair_1", "teapot"])
def test_bulk_parser_equals_line_by_line_parser(name):
    from neuralmls.runtime.formats.obj.document import _parse_lines
    path = shape_dir(name) / "model.obj"
    fast = parse_obj(path)
    slow = _parse_lines(str(path), fast.lines)
    np.testing.assert_array_equal(fast.positions, slow.positions)
    np.testing.assert_array_equal(fast.face_sizes, slow.face_sizes)
    np.testing.assert_array_equal(fast.face_vertices, slow.face_vertices)
    np.testing.assert_array_equal(fast.v_line, slow.v_line)
    assert fast.face_count == slow.face_count


@pytest.mark.parametrize("layout", ["shared", "interleaved", "no_final_newline", "crlf", "tails"])
def test_bulk_writer_equals_line_by_line_writer(layout, tmp_path, rng):
    """render() formats uniform files in bulk; the text equals the line-by-line writer's."""
    if layout == "shared":
        text = (shape_dir("chair_a") / "model.obj").read_text()
    else:
        rows = ["# test", "o thing"]
        for i in range(40):
            rows.append(f"v {i * 0.1:.3f} {i % 7:.1f} {-i * 0.5:.2f}"
                        + (" 0.5 0.2 0.1" if layout == "tails" and i % 3 == 0 else ""))
            if layout == "interleaved" and i % 5 == 0:
                rows.append(f"vn 0 0 1\nvt 0.{i} 0.5\nf {i + 1} {max(1, i)} {max(1, i - 1)}")
        rows.append("vn 0 1 0")
        rows.append("f 1//1 2//1 3//1")
        rows.append("v 9 9 9")
        end = "\r\n" if layout == "crlf" else "\n"
        text = end.join(rows) + ("" if layout == "no_final_newline" else end)
    path = tmp_path / "m.obj"
    path.write_bytes(text.encode())
    doc = parse_obj(path)
    assert doc.has_cr == (layout == "crlf")
    pos = doc.positions + rng.normal(size=doc.positions.shape)
    nrm = rng.normal(size=doc.normals.shape)
    fast = doc.render(pos, nrm)
    doc.has_cr = True  # forces the line-by-line writer
    assert fast == doc.render(pos, nrm)
    assert fast.count("\n") == text.count("\n") and fast.count("\r") == text.count("\r")
    out = tmp_path / "out.obj"
    out.write_bytes(fast.encode())
    again = parse_obj(out)
    np.testing.assert_array_equal(again.v_line, doc.v_line)
    np.testing.assert_allclose(again.positions, pos, rtol=1e-8, atol=1e-12)
    assert again.v_tail == doc.v_tail


def _reader_paths(monkeypatch):
    """Run a test on the numpy/Python reader whatever the file size (and numba)."""
    from neuralmls.runtime.formats import text_io_kernel
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 1 << 62)


def test_eight_bit_names_and_comments_come_back_byte_for_byte(teapot_rig, tmp_path, monkeypatch):
    """A Latin-1 OBJ: its comment and mtllib name are written as read, and its material
    library (a Latin-1 file name) is found and copied beside an output elsewhere."""
    from neuralmls.cli import main
    _reader_paths(monkeypatch)
    src = tmp_path / "src"
    src.mkdir()
    mtl = b"caf\xe9.mtl"
    (src / "a.obj").write_bytes(b"mtllib " + mtl + b"\n# caf\xe9\nv 0 0 0\nv 1 0 0\nv 0 1 0\n"
                                b"f 1 2 3\n")
    (src.joinpath(os.fsdecode(mtl))).write_bytes(b"newmtl m\nKd 1 0 0\n")
    cp = tmp_path / "cp.json"
    cp.write_text('{"deformations": [{"name": "up", "offsets": {}}]}')
    out = tmp_path / "out" / "a.obj"
    out.parent.mkdir()
    assert main(["deform", str(teapot_rig), str(src / "a.obj"), "-d", f"{cp}:up", "-o", str(out),
                 "-q"]) == 0
    data = out.read_bytes()
    assert data.startswith(b"mtllib a.mtl\n# caf\xe9\n") and (out.parent / "a.mtl").is_file()


def test_faces_mixing_corner_formats_are_read_corner_by_corner(tmp_path, monkeypatch):
    _reader_paths(monkeypatch)
    path = tmp_path / "m.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvn 0 0 1\nf 1/1/1 2 3/1\n")
    doc = parse_obj(path)
    assert doc.face_vertices.tolist() == [0, 1, 2]
    assert doc.face_normal_index.tolist() == [0, -1, -1]


def test_a_short_vertex_line_is_an_error_not_a_shift(tmp_path, monkeypatch):
    from neuralmls.runtime.errors import AssetError
    _reader_paths(monkeypatch)
    path = tmp_path / "s.obj"
    path.write_text("v 0 0 0 1\nv 1 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(AssetError, match=r"s.obj:2: malformed vertex"):
        parse_obj(path)


def test_empty_face_lines_leave_the_normals_refit_alone(teapot_rig, tmp_path, monkeypatch):
    """'f' lines without corners (legal, no face) between and after faces: the normal sums
    are those of the file without them (the numpy path crashed or mixed faces up)."""
    from neuralmls.runtime import normals
    monkeypatch.setattr(normals, "COMPILED_MIN_CORNERS", 1 << 62)
    body = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvn 0 0 1\nvn 1 0 0\n"
            "f 1//1 2//1 3//1\n{gap}f 1//2 3//2 4//2\n{gap}")
    docs = []
    for name, gap in (("plain.obj", ""), ("gaps.obj", "f \n")):
        (tmp_path / name).write_text(body.format(gap=gap))
        docs.append(parse_obj(tmp_path / name))
    sums = [normals.corner_weighted_normals([d.positions], d.face_sizes, d.face_vertices,
                                            d.face_normal_index, 2)[0] for d in docs]
    assert np.array_equal(sums[0], sums[1])
    rig = Rig.load(teapot_rig)
    report = deform_obj(rig, tmp_path / "gaps.obj", rig.control_points, tmp_path / "o.obj")
    assert report.points == 4


def test_a_missing_output_folder_names_the_output(trained_rig, tmp_path, capsys):
    """chair_a has a material library, copied beside an output elsewhere: the error for a
    missing folder names the output, not the copy."""
    from neuralmls.cli import main
    asset = shape_dir("chair_a") / "model.obj"
    if not asset.exists():
        pytest.skip("shared data not found")
    cp = shape_dir("chair_a") / "control_points.json"
    out = tmp_path / "nodir" / "a.obj"
    assert main(["deform", str(trained_rig("chair_a")), str(asset), "-d", f"{cp}:paper",
                 "-o", str(out)]) == 6
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a.obj" in err[0] and "a.mtl" not in err[0]


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("suffix", [".obj", ".xyz"])
def test_a_byte_order_mark_keeps_the_first_vertex(teapot_rig, tmp_path, monkeypatch, compiled,
                                                  suffix):
    """A UTF-8 BOM (Windows tools) before the first ``v`` line: that vertex is read (faces
    keep their meaning), and the output starts with the BOM, every other byte as read."""
    from neuralmls.cli import main
    from neuralmls.runtime.formats import open_asset, text_io_kernel
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 0 if compiled else 1 << 62)
    bom = b"\xef\xbb\xbf"
    if suffix == ".obj":
        body = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n"
    else:
        body = b"0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n0 0 1 0 0 1\n"
    src = tmp_path / f"a{suffix}"
    src.write_bytes(bom + body)
    asset = open_asset(src)
    assert len(asset.points) == 4 and asset.points[0].tolist() == [0.0, 0.0, 0.0]
    if suffix == ".obj":
        assert asset.triangles().tolist() == [[0, 1, 2], [0, 2, 3]]
    cp = tmp_path / "cp.json"
    cp.write_text('{"deformations": [{"name": "up", "offsets": {}}]}')
    out = tmp_path / f"out{suffix}"
    assert main(["deform", str(teapot_rig), str(src), "-d", f"{cp}:up", "-o", str(out),
                 "-q"]) == 0
    data = out.read_bytes()
    assert data.startswith(bom) and not data[3:].startswith(bom)
    assert data.count(b"\n") == body.count(b"\n")
    if suffix == ".obj":
        assert data.endswith(b"f 1 2 3\nf 1 3 4\n")
    assert src.read_bytes() == bom + body
