"""The evaluation's geometry measures beyond the paper's: needle, bleed, folds, and the
owners along the surface that bleed is measured against."""

import numpy as np
import pytest

pytest.importorskip("scipy")


def _grid(nx=12, ny=12, z=0.0, x0=0.0):
    """A flat triangulated grid in [x0, x0 + 1] x [0, 1] at height z."""
    xs, ys = np.meshgrid(np.linspace(x0, x0 + 1, nx), np.linspace(0, 1, ny), indexing="ij")
    v = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)])
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return v, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def test_folds_count_flipped_triangles_and_the_largest_stretch():
    from neuralmls.evaluation import folds
    v, f = _grid()
    assert folds(v, v, f) == (0.0, 1.0)
    assert folds(v, v * [2.0, 1.0, 1.0], f)[1] == pytest.approx(2.0)
    mirrored = v * [-1.0, 1.0, 1.0]  # every normal turns by 180 degrees
    assert folds(v, mirrored, f)[0] == 1.0
    half = v.copy()
    half[:, 2] = np.where(v[:, 0] > 0.5, 0.0, 0.0)
    half[v[:, 0] > 0.55, 0] = 1.1 - v[v[:, 0] > 0.55, 0]  # fold the right part back over
    share, _ = folds(v, half, f)
    assert 0.2 < share < 0.6


def test_needle_is_one_for_a_lone_vertex_and_zero_for_a_rigid_move():
    from neuralmls.evaluation import needle_probes, needle_spike
    v, f = _grid(30, 30)
    cps = np.array([[0.5, 0.5, 0.0], [0.0, 0.0, 0.0]])
    targets = cps + [[0.0, 0.0, 0.2], [0.0, 0.0, 0.0]]
    probes, groups = needle_probes(v, f, cps, radius=0.05, samples=20_000)
    assert len(groups) == 2 and len(groups[0]) > 9
    assert np.allclose(probes[groups[0][0]], [0.5, 0.5, 0.0], atol=0.02)
    lone = probes.copy()
    lone[groups[0][0], 2] += 0.2  # only the centre vertex moves: a needle
    spikes = needle_spike(probes, lone, groups, cps, targets)
    assert spikes[0] == pytest.approx(1.0) and np.isnan(spikes[1])
    rigid = probes + [0.0, 0.0, 0.2]
    assert abs(needle_spike(probes, rigid, groups, cps, targets)[0]) < 1e-12
    # in units of the largest offset: a control point moving half as far counts half
    two = cps + [[0.0, 0.0, 0.2], [0.0, 0.0, 0.4]]
    assert needle_spike(probes, lone, groups, cps, two)[0] == pytest.approx(0.5)
    assert needle_spike(probes, lone, groups, cps, two, relative_to="own")[0] == pytest.approx(1.0)


def test_owners_follow_the_surface_not_the_straight_line():
    """Two sheets 0.2 apart joined only at x = 1 (a folded U): a point on the lower sheet
    near x = 0 is closer in space to the upper sheet's control point, but along the
    surface its own sheet's control point is nearer."""
    pytest.importorskip("torch")
    from neuralmls.evaluation import surface_owners
    lower, fl = _grid(40, 6, z=0.0)
    upper, fu = _grid(40, 6, z=0.2)
    bridge, fb = _grid(2, 6, z=0.0)
    bridge = np.column_stack([np.full(len(bridge), 1.0), bridge[:, 1], 0.2 * bridge[:, 0]])
    v = np.vstack([lower, upper, bridge])
    f = np.vstack([fl, fu + len(lower), fb + len(lower) + len(upper)])
    cps = np.array([[0.3, 0.5, 0.0], [0.0, 0.5, 0.2]])
    owners = surface_owners(v, f, cps)
    probe = np.argmin(np.linalg.norm(lower - [0.02, 0.5, 0.0], axis=1))
    assert np.linalg.norm(lower[probe] - cps[1]) < np.linalg.norm(lower[probe] - cps[0])
    assert owners[probe] == 0
    assert (owners[len(lower):len(lower) + len(upper)][upper[:, 0] < 0.3] == 1).all()


def test_bleed_is_the_movement_of_what_should_stay():
    from neuralmls.evaluation import bleed
    v, _ = _grid(10, 10)
    owners = (v[:, 0] > 0.5).astype(int)  # right half belongs to control point 1
    cps = np.array([[0.0, 0.5, 0.0], [1.0, 0.5, 0.0]])
    targets = cps + [[0.0, 0.0, 0.0], [0.0, 0.0, 0.4]]
    moved = v.copy()
    moved[owners == 1, 2] += 0.4
    assert bleed(v, moved, owners, cps, targets) == (0.0, 0.0)
    leaky = moved.copy()
    leaky[owners == 0, 2] += 0.04
    mean, p95 = bleed(v, leaky, owners, cps, targets)
    assert mean == pytest.approx(0.1) and p95 == pytest.approx(0.1)
    assert bleed(v, moved, owners, cps, cps + 0.1) == (None, None)  # everything moves
