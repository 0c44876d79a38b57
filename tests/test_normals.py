"""Written normals fit the deformed surface (OBJ vn, PLY/XYZ point clouds, USD normals).

The reference is the deformed mesh's own normals, recomputed from its faces the way
DCCs do (angle-weighted vertex normals, here through trimesh).
"""


import numpy as np
import pytest

from neuralmls.runtime import deform_file, deform_obj
from neuralmls.runtime.mls import transform_normals
from neuralmls.runtime.formats.obj.document import parse_obj

trimesh = pytest.importorskip("trimesh")
from conftest import lift_targets, vertex_normals, write_smooth_obj  # noqa: E402

def degrees(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def test_smooth_obj_normals_fit_the_deformed_faces(ball, tmp_path):
    folder, rig, obj, v, f, vn = ball
    q = lift_targets(rig)
    out = tmp_path / "lifted.obj"
    report = deform_obj(rig, obj, q, out)
    assert any("refitted to the deformed faces" in n for n in report.notes)
    doc = parse_obj(out)
    truth = vertex_normals(doc.positions, f)
    err = degrees(doc.normals, truth)
    assert err.mean() <= 0.5 and np.percentile(err, 99) <= 2.0, (err.mean(), err.max())
    # the deformation is one where turning by the MLS rotation alone is visibly off
    _, maps = rig.deform(v, q, return_transforms=True)
    old = degrees(transform_normals(vn, maps), truth)
    assert old.mean() > 1.0 and np.percentile(old, 99) > 4.0
    # vt lines and faces stay byte for byte
    keep = [ln for ln in obj.read_text().splitlines() if not ln.startswith(("v ", "vn "))]
    assert [ln for ln in out.read_text().splitlines() if not ln.startswith(("v ", "vn "))] == keep


def test_authored_deviation_is_carried_over(ball, tmp_path):
    """Normals that differ from the recomputed ones at rest keep that difference."""
    folder, rig, obj, v, f, vn = ball
    tilt = vn + 0.05 * np.cross(vn, [0.3, 0.5, 0.8])
    tilt /= np.linalg.norm(tilt, axis=1, keepdims=True)
    src = write_smooth_obj(tmp_path / "tilted.obj", v, f, tilt)
    deform_obj(rig, src, lift_targets(rig), tmp_path / "out.obj")
    doc = parse_obj(tmp_path / "out.obj")
    before = degrees(tilt, vn)
    after = degrees(doc.normals, vertex_normals(doc.positions, f))
    np.testing.assert_allclose(after, before, atol=1e-3)


def test_rest_pose_changes_no_normal(ball, tmp_path):
    folder, rig, obj, v, f, vn = ball
    deform_obj(rig, obj, rig.control_points, tmp_path / "rest.obj")
    doc, src = parse_obj(tmp_path / "rest.obj"), parse_obj(obj)
    np.testing.assert_allclose(doc.positions, src.positions, atol=1e-9)
    np.testing.assert_allclose(doc.normals, src.normals, atol=2e-6)


CUBE = ("v -0.5 -0.5 -0.5\nv 0.5 -0.5 -0.5\nv 0.5 0.5 -0.5\nv -0.5 0.5 -0.5\n"
        "v -0.5 -0.5 0.5\nv 0.5 -0.5 0.5\nv 0.5 0.5 0.5\nv -0.5 0.5 0.5\n"
        "vn 0 0 -1\nvn 0 0 1\nvn 0 -1 0\nvn 1 0 0\nvn 0 1 0\nvn -1 0 0\ns off\n"
        "f 1//1 4//1 3//1 2//1\nf 5//2 6//2 7//2 8//2\nf 1//3 2//3 6//3 5//3\n"
        "f 2//4 3//4 7//4 6//4\nf 3//5 4//5 8//5 7//5\nf 4//6 1//6 5//6 8//6\n")
CUBE_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6],
                       [3, 0, 4, 7]])


def newell(points, quads):
    p = points[quads]
    n = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_cube_hard_edges_stay_sharp(ball, tmp_path):
    folder, rig, obj, v, f, vn = ball
    src = tmp_path / "cube.obj"
    src.write_text(CUBE)
    deform_obj(rig, src, lift_targets(rig), tmp_path / "cube_out.obj")
    doc = parse_obj(tmp_path / "cube_out.obj")
    faces = newell(doc.positions, CUBE_FACES)
    # each split normal is its own deformed face's normal: the edges stay ~90° sharp
    assert degrees(doc.normals, faces).max() < 1e-3
    assert degrees(doc.normals[[0, 1, 2, 3]], doc.normals[[2, 2, 3, 4]]).min() > 60.0


def test_point_cloud_normals_follow_the_jacobian(ball, tmp_path):
    """XYZ (x y z nx ny nz r g b) and PLY point clouds: normals fit the deformed surface."""
    folder, rig, obj, v, f, vn = ball
    q = lift_targets(rig)
    expected_points = rig.deform(v, q)
    truth = vertex_normals(expected_points, f)

    xyz = tmp_path / "cloud.xyz"
    xyz.write_text("# points with normals and colours\n" + "".join(
        f"{a:.9g} {b:.9g} {c:.9g} {x:.7g} {y:.7g} {z:.7g} 200 10 10\n"
        for (a, b, c), (x, y, z) in zip(v, vn, strict=True)))
    report = deform_file(rig, xyz, q, tmp_path / "cloud_out.xyz")
    assert any("Jacobian" in n for n in report.notes)
    rows = np.array([ln.split() for ln in (tmp_path / "cloud_out.xyz").read_text().splitlines()[1:]],
                    dtype=np.float64)
    np.testing.assert_allclose(rows[:, :3], expected_points, atol=1e-6)
    assert (rows[:, 6:] == [200, 10, 10]).all()
    err = degrees(rows[:, 3:6], truth)
    assert err.mean() <= 0.5 and np.percentile(err, 99) <= 2.0, (err.mean(), err.max())

    ply = tmp_path / "cloud.ply"
    header = ("ply\nformat ascii 1.0\nelement vertex %d\nproperty float x\nproperty float y\n"
              "property float z\nproperty float nx\nproperty float ny\nproperty float nz\n"
              "end_header\n" % len(v))
    ply.write_text(header + "".join("%.9g %.9g %.9g %.7g %.7g %.7g\n" % tuple(r)
                                    for r in np.hstack([v, vn])))
    deform_file(rig, ply, q, tmp_path / "cloud_out.ply")
    from neuralmls.runtime.formats.ply.document import read_ply
    back = read_ply(tmp_path / "cloud_out.ply")
    pts, got = back.positions, back.normals
    np.testing.assert_allclose(pts, expected_points, atol=1e-5)
    assert got is not None, "the PLY's normals were dropped"
    err = degrees(got, truth)
    assert err.mean() <= 0.5 and np.percentile(err, 99) <= 2.0, (err.mean(), err.max())


def test_jacobian_probes_in_blocks_give_the_same_maps(ball, monkeypatch):
    """Probed in blocks of a few points or all at once: the same maps (with a deformation
    that does not depend on its batch)."""
    from neuralmls.runtime import normals as N
    _, rig, _, v, _, vn = ball
    rng = np.random.default_rng(3)
    a = rng.normal(size=(3, 3)) * 0.1 + np.eye(3)

    def deform(x):  # smooth, batch-independent
        return x @ a.T + 0.05 * np.sin(3.0 * x)
    maps = np.repeat(a[None], len(v), axis=0)
    step = N.difference_step(v)
    whole = N.jacobian_maps(v, vn, deform, maps, step)
    monkeypatch.setattr(N, "CHUNK_PROBED", 7)
    np.testing.assert_array_equal(N.jacobian_maps(v, vn, deform, maps, step), whole)


def test_ply_mesh_vertex_normals_kept_and_refitted(ball, tmp_path):
    folder, rig, obj, v, f, vn = ball
    q = lift_targets(rig)
    src = tmp_path / "ball.ply"
    src.write_bytes(trimesh.Trimesh(v, f, vertex_normals=vn, process=False)
                    .export(file_type="ply", encoding="binary", vertex_normal=True))
    deform_file(rig, src, q, tmp_path / "ball_out.ply")
    from neuralmls.runtime.formats.ply.document import read_ply
    back = read_ply(tmp_path / "ball_out.ply")
    pts, got = back.positions, back.normals
    assert got is not None, "the PLY's normals were dropped"
    err = degrees(got, vertex_normals(pts, f))
    assert err.mean() <= 0.5 and np.percentile(err, 99) <= 2.0


# ----------------------------------------------------------------------------- USD
def _usd_mesh_stage(path, points, counts, indices, normals, interpolation, as_primvar):
    pxr = pytest.importorskip("pxr")
    from pxr import Sdf, Usd, UsdGeom, Vt
    del pxr
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.Xform.Define(stage, "/World")
    xf = UsdGeom.Xform.Define(stage, "/World/Obj")
    xf.AddTranslateOp().Set((0.1, 0.0, 0.0))
    mesh = UsdGeom.Mesh.Define(stage, "/World/Obj/Shape")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, np.float32) - [0.1, 0, 0]))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, np.int32)))
    values = Vt.Vec3fArray.FromNumpy(np.asarray(normals, np.float32))
    if as_primvar:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray,
                                                     interpolation)
        pv.Set(values)
    else:
        mesh.CreateNormalsAttr(values)
        mesh.SetNormalsInterpolation(interpolation)
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    stage.GetRootLayer().Save()
    return path


def _read_normals(path, prim="/World/Obj/Shape"):
    from pxr import Usd, UsdGeom
    stage = Usd.Stage.Open(str(path))
    p = stage.GetPrimAtPath(prim)
    pv = UsdGeom.PrimvarsAPI(p).GetPrimvar("normals")
    attr = pv.GetAttr() if pv and pv.HasAuthoredValue() else UsdGeom.Mesh(p).GetNormalsAttr()
    pts = np.array(UsdGeom.Mesh(p).GetPointsAttr().Get(), dtype=np.float64)
    return pts, np.array(attr.Get(), dtype=np.float64)


@pytest.mark.parametrize("interpolation,as_primvar", [("faceVarying", True), ("vertex", False)])
def test_usd_smooth_normals_fit_the_deformed_faces(ball, tmp_path, interpolation, as_primvar):
    pytest.importorskip("pxr")
    from neuralmls.runtime import deform_usd
    folder, rig, obj, v, f, vn = ball
    normals = vn[f.ravel()] if interpolation == "faceVarying" else vn
    src = _usd_mesh_stage(tmp_path / "ball.usda", v, np.full(len(f), 3), f.ravel(), normals,
                          interpolation, as_primvar)
    out = tmp_path / "ball_out.usda"
    deform_usd(rig, src, targets=lift_targets(rig), output=out)
    pts, got = _read_normals(out)
    truth = vertex_normals(pts, f)
    truth = truth[f.ravel()] if interpolation == "faceVarying" else truth
    err = degrees(got, truth)
    assert err.mean() <= 0.5 and np.percentile(err, 99) <= 2.0, (err.mean(), err.max())


def test_usd_split_normals_stay_split(ball, tmp_path):
    pytest.importorskip("pxr")
    from neuralmls.runtime import deform_usd
    folder, rig, obj, v, f, vn = ball
    doc = parse_obj_text(tmp_path, CUBE)
    face_normals = np.repeat(doc.normals, 4, axis=0)  # faceVarying: 24 corner normals
    src = _usd_mesh_stage(tmp_path / "cube.usda", doc.positions, np.full(6, 4),
                          CUBE_FACES.ravel(), face_normals, "faceVarying", True)
    deform_usd(rig, src, targets=lift_targets(rig), output=tmp_path / "cube_out.usda")
    pts, got = _read_normals(tmp_path / "cube_out.usda")
    expected = np.repeat(newell(pts, CUBE_FACES), 4, axis=0)
    assert degrees(got, expected).max() < 1e-2


def parse_obj_text(folder, text):
    path = folder / "tmp_cube.obj"
    path.write_text(text)
    return parse_obj(path)


def test_usd_points_normals_follow_the_jacobian(ball, tmp_path):
    """A Points prim (no faces) under a non-uniform scale: normals by the Jacobian."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom, Vt

    from neuralmls.runtime import deform_usd
    folder, rig, obj, v, f, vn = ball
    scale = np.array([2.0, 1.0, 0.5])
    stage = Usd.Stage.CreateNew(str(tmp_path / "cloud.usda"))
    xf = UsdGeom.Xform.Define(stage, "/Cloud")
    xf.AddScaleOp().Set(tuple(scale))
    pts = UsdGeom.Points.Define(stage, "/Cloud/Pts")
    pts.CreatePointsAttr(Vt.Vec3fArray.FromNumpy((v / scale).astype(np.float32)))
    local_n = vn * scale  # world normals n_w ∝ S⁻¹ n_l for x_w = S x_l
    pts.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(
        (local_n / np.linalg.norm(local_n, axis=1, keepdims=True)).astype(np.float32)))
    stage.GetRootLayer().Save()
    q = lift_targets(rig)
    deform_usd(rig, tmp_path / "cloud.usda", targets=q, output=tmp_path / "out.usda")
    out = Usd.Stage.Open(str(tmp_path / "out.usda"))
    got = np.array(out.GetPrimAtPath("/Cloud/Pts").GetAttribute("normals").Get(), dtype=np.float64)
    world_truth = vertex_normals(rig.deform(v, q), f)
    err = degrees(got / scale, world_truth)  # back to world: S⁻¹ n_l
    assert err.mean() <= 0.5 and np.percentile(err, 99) <= 2.0, (err.mean(), err.max())


# ----------------------------------------------------------------------------- lazy fallback
def _two_triangles_and_a_loose_point():
    """A square of two triangles plus a point no face uses, and rest/deformed points."""
    rest = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [5, 5, 5]], dtype=np.float64)
    moved = rest + [[0, 0, 0], [0, 0, 0.3], [0, 0, 0.3], [0, 0, 0], [0, 0, 0]]
    return rest, moved, np.array([3, 3]), np.array([0, 1, 2, 0, 2, 3])


def test_callable_fallback_is_asked_only_for_undefined_groups():
    from neuralmls.runtime.normals import fitted_mesh_normals
    rest, moved, sizes, corners = _two_triangles_and_a_loose_point()
    normals = np.array([[0, 0, 1.0]] * 4 + [[0, 1.0, 0]])
    normals[2] = 0.0  # a zero authored normal needs no fallback either
    asked = []

    def fallback(elements):
        asked.append(np.array(elements))
        return np.tile([1.0, 0.0, 0.0], (len(elements), 1))

    groups = np.arange(5)
    got = fitted_mesh_normals(normals, groups, corners, sizes, corners, rest, moved, fallback)
    assert len(asked) == 1 and asked[0].tolist() == [4]  # the loose point only
    full = np.zeros((5, 3))
    full[4] = [1.0, 0.0, 0.0]
    want = fitted_mesh_normals(normals, groups, corners, sizes, corners, rest, moved, full)
    assert np.array_equal(got, want)
    assert np.array_equal(got[4], [1.0, 0.0, 0.0]) and np.array_equal(got[2], [0.0, 0.0, 0.0])


def test_fitted_normals_blocks_give_identical_results(ball, monkeypatch):
    """Element blocks (normals turned block by block, on threads) and corner blocks
    whose groups are a narrow range, or only -1, give the single-block results."""
    from neuralmls.runtime import normals as nm
    folder, rig, obj, v, f, vn = ball
    moved = rig.deform(v, lift_targets(rig))
    corners = f.ravel()
    sizes = np.full(len(f), 3)
    fallback = np.tile([0.0, 1.0, 0.0], (len(vn), 1))
    whole = nm.fitted_mesh_normals(vn, np.arange(len(vn)), corners, sizes, corners, v, moved,
                                   fallback)
    monkeypatch.setattr(nm, "CHUNK_ELEMENTS", 7)
    blocks = nm.fitted_mesh_normals(vn, np.arange(len(vn)), corners, sizes, corners, v, moved,
                                    fallback)
    assert np.array_equal(blocks, whole)
    # compiled sums (where numba is there) over many corner blocks: sorted groups (narrow
    # ranges per block) and a stretch of corners in no group, against numpy's
    if nm._KERNELS.get() is None:
        pytest.skip(f"normals kernel unavailable ({nm._KERNELS.error})")
    monkeypatch.setattr(nm, "CHUNK_CORNERS", 40)
    group = np.sort(corners)
    group[: len(group) // 3] = -1
    sets = [v, moved]
    monkeypatch.setattr(nm, "COMPILED_MIN_CORNERS", 1 << 62)
    slow = nm.corner_weighted_normals(sets, sizes, corners, group, len(v))
    monkeypatch.setattr(nm, "COMPILED_MIN_CORNERS", 0)
    fast = nm.corner_weighted_normals(sets, sizes, corners, group, len(v))
    for a, b in zip(fast, slow, strict=True):
        assert np.array_equal(a, b)


def test_usd_mesh_solves_maps_only_where_the_refit_is_undefined(ball, tmp_path, monkeypatch):
    """A mesh's MLS skips the per-point maps; the linear fallback is solved afterwards for
    the one point no face uses, and equals the eager solve's rotated normal."""
    pytest.importorskip("pxr")
    from neuralmls.runtime import deform_usd, mls
    folder, rig, obj, v, f, vn = ball
    loose = v.mean(axis=0)
    points = np.vstack([v, loose])
    normals = np.vstack([vn, [[0.0, 0.6, 0.8]]])
    src = _usd_mesh_stage(tmp_path / "loose.usda", points, np.full(len(f), 3), f.ravel(),
                          normals, "vertex", False)
    asked, solves = [], []
    call, solve = mls.PointMaps.__call__, mls.deform

    def record_call(self, index):
        asked.append(np.array(index))
        return call(self, index)

    def record_solve(*args, return_transforms=False, **kw):
        solves.append((len(args[0]), return_transforms))
        return solve(*args, return_transforms=return_transforms, **kw)

    monkeypatch.setattr(mls.PointMaps, "__call__", record_call)
    monkeypatch.setattr(mls, "deform", record_solve)
    q = lift_targets(rig)
    deform_usd(rig, src, targets=q, output=tmp_path / "loose_out.usda")
    assert [a.tolist() for a in asked] == [[len(v)]]
    assert (len(points), False) in solves and (len(points), True) not in solves
    _, got = _read_normals(tmp_path / "loose_out.usda")
    monkeypatch.setattr(mls, "deform", solve)
    _, maps = rig.deform(points + [0.0, 0.0, 0.0], q, return_transforms=True)
    want = transform_normals(normals[-1:], maps[-1:])
    np.testing.assert_allclose(got[-1], want[0], atol=1e-6)


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_mesh_files_solve_no_per_point_maps_where_the_refit_is_defined(ball, tmp_path,
                                                                      monkeypatch, suffix):
    """An OBJ with vn (or a PLY mesh with normals) refits its normals from the faces: the
    3x3 maps are solved only where that is undefined (nowhere on the ball), not for every
    point, and the normals are the same as with every map solved."""
    from neuralmls.runtime import deform_file, mls
    from neuralmls.runtime.formats import format_for
    folder, rig, obj, v, f, vn = ball
    src = tmp_path / f"ball{suffix}"
    if suffix == ".obj":
        src.write_bytes(obj.read_bytes())
    else:
        src.write_bytes(trimesh.Trimesh(v, f, vertex_normals=vn, process=False)
                        .export(file_type="ply", encoding="binary", vertex_normal=True))
    q = lift_targets(rig)
    solved, real = [], mls.deform

    def spy(points, *args, return_transforms=False, **kwargs):
        if return_transforms:
            solved.append(len(points))
        return real(points, *args, return_transforms=return_transforms, **kwargs)

    monkeypatch.setattr(mls, "deform", spy)
    deform_file(rig, src, q, tmp_path / f"lazy{suffix}")
    assert solved == []
    from neuralmls.runtime.formats import ALL_MAPS
    monkeypatch.setattr(format_for(src).opener, "needs", lambda self: ALL_MAPS)
    deform_file(rig, src, q, tmp_path / f"eager{suffix}")
    assert solved == [len(v)]
    assert (tmp_path / f"lazy{suffix}").read_bytes() == (tmp_path / f"eager{suffix}").read_bytes()
