"""The compiled kernels' self-tests hold on every CPU, and the CLI says which are active.

The normal sums' self-test compares the compiled kernel with the numpy path bit for bit.
That is only sound if neither path leaves an order of operations to the CPU: the numpy
path writes every sum out in one order (no reduceat, einsum or norm, whose order follows
the SIMD width), and both take their angles from the same ``np.arctan2``. These tests
check that by construction, so they mean something on any CPU: the numpy path equals a
plain scalar evaluation (Python floats: no SIMD at all) on inputs where any other order
shows, and the self-test notices a difference of one unit in the last place.
"""

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from neuralmls.cli import main
from neuralmls.runtime import normals


def _scalar_sums(pts, sizes, corners, group, n_groups):
    """The corner-weighted normal sums in plain Python floats, in the written order."""
    pts = pts.tolist()
    out = [[0.0, 0.0, 0.0] for _ in range(n_groups)]
    ys, xs, where = [], [], []  # angle arguments; np.arctan2 is applied to all at once
    start = 0
    for m in sizes.tolist():
        face = corners[start:start + m].tolist()
        if m >= 3:
            o = pts[face[0]]
            s = None
            for c in range(m):
                a, b = pts[face[c]], pts[face[(c + 1) % m]]
                ax, ay, az = a[0] - o[0], a[1] - o[1], a[2] - o[2]
                bx, by, bz = b[0] - o[0], b[1] - o[1], b[2] - o[2]
                t = (ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx)
                s = t if s is None else (s[0] + t[0], s[1] + t[1], s[2] + t[2])
            length = math.sqrt((s[0] * s[0] + s[1] * s[1]) + s[2] * s[2])
            n = tuple(v / length for v in s) if length > 1e-300 else (0.0, 0.0, 0.0)
            for c in range(m):
                g = int(group[start + c])
                if g < 0:
                    continue
                p, q, r = pts[face[c]], pts[face[(c + 1) % m]], pts[face[(c - 1) % m]]
                e1 = (q[0] - p[0], q[1] - p[1], q[2] - p[2])
                e2 = (r[0] - p[0], r[1] - p[1], r[2] - p[2])
                k = (e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2],
                     e1[0] * e2[1] - e1[1] * e2[0])
                ys.append(math.sqrt((k[0] * k[0] + k[1] * k[1]) + k[2] * k[2]))
                xs.append(((0.0 + e1[0] * e2[0]) + e1[2] * e2[2]) + (0.0 + e1[1] * e2[1]))
                where.append((g, n))
        start += m
    angles = np.arctan2(np.array(ys), np.array(xs)).tolist()
    for (g, n), angle in zip(where, angles, strict=True):
        for axis in range(3):
            out[g][axis] += n[axis] * angle
    return np.array(out)


def _numpy_sums(pts, sizes, corners, group, n_groups):
    got = [np.zeros((n_groups, 3))]
    normals._accumulate(got, [pts], sizes, corners, group)
    return got[0]


def test_numpy_normal_sums_follow_the_written_order_exactly():
    """The vectorised numpy path gives the scalar evaluation's floats bit for bit, on the
    self-test's inputs and on another draw: its result does not depend on the CPU's
    vector width."""
    for seed in (0, 7):
        pts, sizes, corners, group = normals.self_test_inputs(seed)
        want = _scalar_sums(pts, sizes, corners, group, len(pts))
        assert np.array_equal(_numpy_sums(pts, sizes, corners, group, len(pts)), want)


def test_self_test_inputs_expose_any_other_summation_order():
    """On the self-test's inputs, other orders (reduceat's pairwise Newell sums, a dot of
    3 added left to right, the groups' sums taken over the faces in reverse) change the
    floats: a kernel or a numpy build that reordered anything would fail the self-test."""
    pts, sizes, corners, group = normals.self_test_inputs()
    ours = _numpy_sums(pts, sizes, corners, group, len(pts))
    starts = np.cumsum(sizes) - sizes
    tri = sizes >= 3
    terms = np.zeros((len(corners), 3))
    for f in np.flatnonzero(tri):  # the Newell terms, then numpy's reduceat over them
        face = corners[starts[f]:starts[f] + sizes[f]]
        o = pts[face[0]]
        terms[starts[f]:starts[f] + sizes[f]] = np.cross(pts[face] - o, pts[np.roll(face, -1)] - o)
    ours_newell = normals._newell_sums(terms, starts, sizes)
    theirs_newell = np.add.reduceat(terms, starts, axis=0)
    assert not np.array_equal(ours_newell[tri], theirs_newell[tri])
    big = np.flatnonzero(sizes > 8)
    assert not np.array_equal(ours_newell[big], theirs_newell[big])
    e1, e2 = np.random.default_rng(1).normal(size=(2, 20000, 3))
    written = normals._dot3(*e1.T, *e2.T)
    left_to_right = (e1[:, 0] * e2[:, 0] + e1[:, 1] * e2[:, 1]) + e1[:, 2] * e2[:, 2]
    assert not np.array_equal(written, left_to_right)
    # the same faces listed in reverse: the same contributions, added to each group in
    # another order
    faces = np.split(np.arange(len(corners)), np.cumsum(sizes)[:-1])[::-1]
    order = np.concatenate(faces)
    reversed_sums = _numpy_sums(pts, sizes[::-1].copy(), corners[order], group[order], len(pts))
    assert not np.array_equal(reversed_sums, ours)
    np.testing.assert_allclose(reversed_sums, ours, rtol=1e-9, atol=1e-12)


def test_self_test_notices_one_unit_in_the_last_place(monkeypatch):
    """A reference off by one ulp in a single group makes the self-test fail (so a real
    difference between the paths would switch the kernel off, not go unseen)."""
    found = normals._KERNELS.get()
    if found is None:
        pytest.skip(f"normals kernel unavailable ({normals._KERNELS.error})")
    normals._self_test(found)  # passes as is
    exact = normals._accumulate

    def nudged(out, sets, sizes, corners, group):
        exact(out, sets, sizes, corners, group)
        row = int(np.flatnonzero(np.abs(out[0]).sum(axis=1) > 0)[0])
        out[0][row, 1] = np.nextafter(out[0][row, 1], np.inf)

    monkeypatch.setattr(normals, "_accumulate", nudged)
    with pytest.raises(RuntimeError, match="differ from numpy"):
        normals._self_test(found)


def test_every_compiled_kernel_passes_its_self_test_where_numba_is_installed():
    """With numba there, no kernel is off: on a CPU whose numpy orders sums differently
    the normal sums' self-test used to fail and the slow path ran without a word."""
    pytest.importorskip("numba")
    if os.environ.get("NEURALMLS_NO_NUMBA"):
        pytest.skip("NEURALMLS_NO_NUMBA is set")
    from neuralmls.service import compiled_kernels
    kernels = compiled_kernels()
    assert [k["name"] for k in kernels] == ["mls", "normals", "text", "obj", "ply", "xyz"]
    for k in kernels:
        assert k["active"] and k["status"].startswith("compiled (numba "), k


def test_compiled_and_numpy_normal_sums_agree_on_hard_inputs(monkeypatch):
    """Large polygons, 40 orders of magnitude, several blocks: the same floats."""
    if normals._KERNELS.get() is None:
        pytest.skip(f"normals kernel unavailable ({normals._KERNELS.error})")
    pts, sizes, corners, group = normals.self_test_inputs(seed=3, n=4000, faces=20000)
    sets = [pts, pts[::-1].copy()]
    monkeypatch.setattr(normals, "CHUNK_CORNERS", 5000)
    monkeypatch.setattr(normals, "COMPILED_MIN_CORNERS", 0)
    fast = normals.corner_weighted_normals(sets, sizes, corners.astype(np.int32), group, len(pts))
    monkeypatch.setattr(normals, "COMPILED_MIN_CORNERS", 1 << 62)
    slow = normals.corner_weighted_normals(sets, sizes, corners, group, len(pts))
    for a, b in zip(fast, slow, strict=True):
        assert np.array_equal(a, b)


def test_version(capsys):
    assert main(["--version"]) == 0
    from neuralmls import __version__
    assert capsys.readouterr().out == f"neuralmls {__version__}\n"


def _version_verbose(no_numba):
    env = {k: v for k, v in os.environ.items() if k != "NEURALMLS_NO_NUMBA"}
    if no_numba:
        env["NEURALMLS_NO_NUMBA"] = "1"
    proc = subprocess.run([sys.executable, "-m", "neuralmls.cli", "--version", "--verbose"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    return proc.stdout.splitlines()


def test_version_verbose_names_every_kernel_and_why_one_is_off():
    from neuralmls import __version__
    lines = _version_verbose(True)
    assert lines[0] == f"neuralmls {__version__}"
    assert lines[1].startswith("python ") and "numpy " in lines[1] and "onnxruntime " in lines[1]
    rows = {ln.split()[0]: ln for ln in lines[3:]}
    assert sorted(rows) == ["mls", "normals", "obj", "ply", "text", "xyz"], lines
    for row in rows.values():
        assert row.split()[1] == "off" and "numba disabled by NEURALMLS_NO_NUMBA" in row


def test_version_verbose_with_numba_reports_each_kernel_active():
    pytest.importorskip("numba")
    lines = _version_verbose(False)
    rows = {ln.split()[0]: ln.split(None, 2) for ln in lines[3:]}
    assert sorted(rows) == ["mls", "normals", "obj", "ply", "text", "xyz"], lines
    for name, (_, state, rest) in rows.items():
        assert state == "active" and rest.startswith("compiled (numba "), (name, lines)
