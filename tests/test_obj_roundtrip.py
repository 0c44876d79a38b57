"""OBJ in, OBJ out: only positions (and normals) change; real shapes deform as asked."""

import shutil

import numpy as np
import pytest
from conftest import SHAPES, file_sha, shape_dir
from neuralmls.runtime import Rig, deform_obj
from neuralmls.runtime.formats.obj_document import parse_obj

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
    from neuralmls.runtime.formats.obj_document import _parse_lines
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
