"""The compiled OBJ reader/writer (numba, the 'fast' extra) gives exactly what the
numpy/Python path gives: the same document, the same bytes, the same errors."""

import numpy as np
import pytest

from neuralmls.runtime.errors import AssetError
from neuralmls.runtime.formats import text_io, text_io_kernel
from neuralmls.runtime.formats.obj import document as obj_document
from neuralmls.runtime.formats.obj import kernel as obj_kernel

pytestmark = pytest.mark.skipif(
    text_io_kernel.kernels() is None or obj_kernel.kernels() is None,
    reason=f"compiled kernels unavailable ({text_io_kernel._KERNELS.error or obj_kernel._KERNELS.error})")

FIELDS = ("positions", "normals", "v_line", "vn_line", "vn_vertex", "face_sizes",
          "face_vertices", "face_normal_index", "mtllib_line", "face_count", "has_cr")


def _both(path, monkeypatch):
    """(compiled document or None, numpy/Python document)."""
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 0)
    fast = obj_document.parse_obj(path)
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 1 << 62)
    slow = obj_document.parse_obj(path)
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 0)
    return (fast if fast.raw is not None else None), slow


@pytest.mark.parametrize("prec", [9, 7])
def test_numbers_are_written_exactly_as_percent_g(prec):
    rng = np.random.default_rng(prec)
    values = np.concatenate([
        rng.normal(size=30000) * 10.0 ** rng.integers(-16, 32, size=30000),  # every range
        rng.uniform(-1, 1, 30000), np.round(rng.uniform(-50, 50, 30000), 6),  # typical
        np.round(rng.uniform(-1, 1, 3000), 3) + 5e-10,  # near rounding boundaries
        [0.5, 1.5, 2.5, 0.125, -0.0, 0.0, 1e-5, 1e-4, 99999999.5, 999999999.5, 1e9, 1e16,
         123456789.0, 5e-324, 1.7e308, 0.1, 0.3, 1 / 3, 9.9999999995, 0.00012345678949]])
    values = values[: len(values) // 3 * 3].reshape(-1, 3)
    text, offsets = text_io.format_lines(values, b"v ", prec, threads=2)
    fmt = "v " + " ".join([f"%.{prec}g"] * 3)
    got = bytes(text).decode()
    want = "".join(fmt % tuple(row) for row in values.tolist())
    assert got == want
    assert offsets[-1] == len(text) and (np.diff(offsets) > 0).all()


def _write_random_obj(path, rng, crlf, last_newline):
    nv = 40
    lines = ["# random", "mtllib a.mtl", "o x"]
    for i in range(nv):
        lines.append("v " + " ".join(rng.choice(["%.6f", "%.17g", "%g", "%.3e", "%d"]) %
                                     x for x in rng.normal(scale=10, size=3)))
        if i % 5 == 0:
            lines.append("vn %.6f %.6f %.6f" % tuple(rng.normal(size=3)))
        if i % 4 == 0:
            lines.append("vt %.4f %.4f" % tuple(rng.uniform(size=2)))
    seen_v = seen_vn = seen_vt = 0
    for line in lines:
        seen_v += line.startswith("v ")
        seen_vn += line.startswith("vn ")
        seen_vt += line.startswith("vt ")
    for _ in range(30):
        n = int(rng.integers(3, 6))
        style = int(rng.integers(4))

        def corner(style=style):
            v = int(rng.integers(1, seen_v + 1))
            v = v if rng.random() < 0.7 else v - seen_v - 1  # negative (relative) indices
            t = int(rng.integers(1, seen_vt + 1))
            nn = int(rng.integers(1, seen_vn + 1))
            return [f"{v}", f"{v}/{t}", f"{v}//{nn}", f"{v}/{t}/{nn}"][style]
        lines.append(rng.choice(["f", "f", "l", "p"]) + " " + " ".join(corner() for _ in range(n)))
    lines += ["usemtl m", "s 1", "g end"]
    sep = "\r\n" if crlf else "\n"
    text = sep.join(lines) + (sep if last_newline else "")
    path.write_bytes(text.encode())
    return path


@pytest.mark.parametrize("seed", range(12))
def test_reading_and_writing_match_the_numpy_path(tmp_path, monkeypatch, seed):
    rng = np.random.default_rng(seed)
    path = _write_random_obj(tmp_path / "r.obj", rng, crlf=seed % 3 == 0,
                             last_newline=seed % 2 == 0)
    fast, slow = _both(path, monkeypatch)
    assert fast is not None
    for name in FIELDS:
        assert np.array_equal(getattr(fast, name), getattr(slow, name)), name
    moved = slow.positions + rng.normal(size=slow.positions.shape)
    normals = rng.normal(size=slow.normals.shape)
    replaced = {int(slow.mtllib_line[0]): "mtllib b.mtl" + ("\r\n" if seed % 3 == 0 else "\n")}
    assert bytes(fast.render_bytes(moved, normals, replaced)) == \
        slow.render_bytes(moved, normals, replaced)
    want = slow.render_bytes(moved, normals, replaced)
    raw = np.frombuffer(fast.raw, np.uint8)
    for per_piece, gap, budget in ((1, 1 << 20, 1 << 26), (2, 1 << 20, 1 << 26),
                                   (7, 1 << 20, 1 << 26), (1, 1, 1 << 26), (3, 16, 1 << 26),
                                   (7, 64, 1 << 26), (1 << 18, 1 << 20, 40), (5, 16, 90)):
        # pieces end mid-file, before a replaced line's ending, after ``per_piece`` replaced
        # lines or ``budget`` input bytes; untouched stretches of at least ``gap`` bytes go
        # out as views of the input (the rest as spliced copies)
        monkeypatch.setattr(text_io, "SPLICE_LINES", per_piece)
        monkeypatch.setattr(text_io, "SPLICE_GAP", gap)
        monkeypatch.setattr(text_io, "SPLICE_BYTES", budget)
        pieces = list(fast.render_pieces(moved, normals, replaced))
        assert len(pieces) > 1
        assert b"".join(bytes(p) for p in pieces) == want
        views = [p for p in pieces if np.shares_memory(p, raw)]
        assert all(not p.flags.writeable for p in views)
        if gap == 1:  # every untouched stretch is a view (so pieces alternate), the tail too
            assert views and bytes(views[-1]) == want[len(want) - len(views[-1]):]
            assert not any(np.shares_memory(a, raw) and np.shares_memory(b, raw)
                           for a, b in zip(pieces, pieces[1:], strict=False))


def test_splicing_without_replaced_lines_gives_the_input(monkeypatch):
    raw = b"vt 0 1\nf 1 2 3\n"
    empty = (np.zeros(0, np.int64), text_io.given([]))
    starts, ends = np.array([0, 7]), np.array([6, 13])
    assert b"".join(bytes(p) for p in text_io.splice_pieces(raw, starts, ends, [empty])) \
        == raw


@pytest.mark.parametrize("text, needle", [
    ("v 1 2 3\nf 1 2 3\n", "face refers to vertex 2"),
    ("v 1 2 3\nv 1 2 3\nv 1 2 3\nf 1 0 3\n", "index 0 is not valid"),
    ("v 1 2 nan\n", "not finite"),
    ("v 1 2\n", "malformed vertex"),
    ("v 1 2 3\nv 4 5 6\nv 7 8 9\nf 1//4 2 3\n", "face refers to normal"),
])
def test_irregular_files_get_the_numpy_paths_errors(tmp_path, monkeypatch, text, needle):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 0)
    with pytest.raises(AssetError, match=needle):
        obj_document.parse_obj(path)


def test_tails_and_unusual_numbers_fall_back_or_stay_exact(tmp_path, monkeypatch):
    path = tmp_path / "t.obj"
    path.write_text("v 1 2 3 1.0\nv 0.1234567890123456789 2e400 3\nf 1 2 1\n")
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 0)
    with pytest.raises(AssetError, match="not finite"):  # 2e400 overflows: the error stays
        obj_document.parse_obj(path)
    path.write_text("v 0.12345678901234567890 1e-30 -3.5E+2\nv 1 1 1\nf 1 2 1\n")
    fast, slow = _both(path, monkeypatch)
    assert fast is not None and np.array_equal(fast.positions, slow.positions)
    assert fast.positions[0].tolist() == [float("0.12345678901234567890"), 1e-30, -350.0]


def test_large_deform_through_the_cli_is_byte_identical(tmp_path, monkeypatch, teapot_rig,
                                                        teapot_paths):
    from neuralmls.cli import main
    asset, cp = teapot_paths
    outs = []
    for limit, name in ((0, "fast.obj"), (1 << 62, "slow.obj")):
        monkeypatch.setattr(text_io_kernel, "MIN_BYTES", limit)
        assert main(["deform", str(teapot_rig), str(asset), "-d", f"{cp}:tall_lid", "-o",
                     str(tmp_path / name), "-q"]) == 0
        outs.append((tmp_path / name).read_bytes())
    assert outs[0] == outs[1]


def test_without_numba_the_numpy_path_is_used(monkeypatch):
    from neuralmls.runtime.compiled import Kernels
    fresh = Kernels(vars(text_io_kernel), {"format": text_io_kernel._format_rows})
    monkeypatch.setattr(text_io_kernel, "_KERNELS", fresh)
    monkeypatch.setenv("NEURALMLS_NO_NUMBA", "1")
    assert text_io_kernel.kernels() is None and not text_io_kernel.worth_it(1 << 40)
    assert "NEURALMLS_NO_NUMBA" in fresh.error


def test_compiled_normal_sums_are_numpys_bit_for_bit(monkeypatch):
    from neuralmls.runtime import normals
    if normals._KERNELS.get() is None:
        pytest.skip(f"normals kernel unavailable ({normals._KERNELS.error})")
    rng = np.random.default_rng(3)
    n = 3000
    pts = [rng.normal(size=(n, 3)), rng.normal(size=(n, 3))]
    pts[0][:100] = 0.0  # signed zeros and degenerate faces
    sizes = rng.integers(1, 8, size=60000)
    corners = rng.integers(0, n, size=int(sizes.sum()))
    group = rng.integers(-1, n, size=len(corners))
    monkeypatch.setattr(normals, "COMPILED_MIN_CORNERS", 0)
    monkeypatch.setattr(normals, "CHUNK_CORNERS", 50000)  # several blocks
    fast = normals.corner_weighted_normals(pts, sizes, corners, group, n)
    monkeypatch.setattr(normals, "COMPILED_MIN_CORNERS", 1 << 62)
    slow = normals.corner_weighted_normals(pts, sizes, corners, group, n)
    for a, b in zip(fast, slow, strict=True):
        assert np.array_equal(a, b)


def _write_random_xyz(path, rng, normals, extra, crlf, last_newline):
    lines = ["# a cloud", "", "   "]
    for _ in range(60):
        cols = list(rng.normal(scale=5, size=3))
        row = [rng.choice(["%.6f", "%.17g", "%g", "%d"]) % c for c in cols]
        if normals:
            n = rng.normal(size=3)
            row += ["%.6f" % c for c in n / np.linalg.norm(n)]
        if extra:
            row += [str(int(rng.integers(0, 255))) for _ in range(int(rng.integers(1, 4)))]
        sep = rng.choice([" ", "  ", "\t", " \t "])
        lines.append(rng.choice(["", " ", "\t"]) + sep.join(row) + rng.choice(["", " ", "\t"]))
        if rng.random() < 0.1:
            lines.append("# comment " + str(rng.random()))
    eol = "\r\n" if crlf else "\n"
    path.write_bytes((eol.join(lines) + (eol if last_newline else "")).encode())
    return path


@pytest.mark.parametrize("seed", range(8))
def test_xyz_reading_and_writing_match_the_python_path(tmp_path, monkeypatch, seed):
    from neuralmls.runtime.formats.xyz import document as point_cloud
    rng = np.random.default_rng(100 + seed)
    path = _write_random_xyz(tmp_path / "c.xyz", rng, normals=seed % 2 == 0,
                             extra=seed % 4 < 2, crlf=seed % 3 == 0, last_newline=seed % 5 != 0)
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 0)
    fast = point_cloud.parse_xyz(path)
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 1 << 62)
    slow = point_cloud.parse_xyz(path)
    assert fast.raw is not None and slow.raw is None
    assert np.array_equal(fast.positions, slow.positions)
    assert np.array_equal(fast.point_line, slow.point_line)
    assert (fast.normals is None) == (slow.normals is None) == (seed % 2 == 1)
    if slow.normals is not None:
        assert np.array_equal(fast.normals, slow.normals)
    moved = slow.positions * 1.5 + 0.25
    turned = None if slow.normals is None else slow.normals[:, [1, 2, 0]]
    assert bytes(fast.render_bytes(moved, turned)) == slow.render_bytes(moved, turned)


def test_xyz_outside_the_fast_path_is_read_by_python(tmp_path, monkeypatch):
    from neuralmls.runtime.formats.xyz import document as point_cloud
    monkeypatch.setattr(text_io_kernel, "MIN_BYTES", 0)
    for text in ("1,2,3\n4,5,6\n", "1 2 3 label\n", "1 2 3\x0b\n", "1 2 3 é\n", "1 2 nan\n"):
        (tmp_path / "c.xyz").write_bytes(text.encode())
        doc = point_cloud.parse_xyz(tmp_path / "c.xyz")
        assert doc.raw is None
    (tmp_path / "c.xyz").write_text("1 2 x\n")
    with pytest.raises(AssetError, match="expected 'x y z"):
        point_cloud.parse_xyz(tmp_path / "c.xyz")


def test_a_room_whose_kernel_fails_its_self_test_turns_off_only_its_own(monkeypatch):
    """Each compiled half has its own self-test: a PLY scanner that fails it leaves the OBJ
    and .xyz scanners and the shared writers compiled."""
    from neuralmls.runtime.formats.ply import kernel as ply_kernel
    from neuralmls.runtime.formats.xyz import kernel as xyz_kernel

    def failing(found):
        raise RuntimeError("PLY row scanner self-test failed")
    broken = text_io_kernel.TextKernels(vars(ply_kernel), {"scan_ply": ply_kernel._scan_ply},
                                        helpers=ply_kernel._HELPERS, self_test=failing)
    assert broken.get() is None and "self-test failed" in broken.error
    assert not broken.worth_it(1 << 40)
    for other in (obj_kernel, xyz_kernel, text_io_kernel):
        assert other.kernels() is not None and other.worth_it(1 << 40)
