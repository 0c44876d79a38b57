"""No needles at any temperature (issue: the singular lock pulled the vertex at a control
point all the way to its target at high T while its surroundings lagged).

The measure (neuralmls.evaluation.needle_spike): the share of a control point's offset
that the vertex nearest it moves, minus the mean share of the surface within 2 % of the
diagonal around it. Measured, not rendered, on every shared shape and deformation and on
shapes generated here that the defaults were never tuned on."""

import numpy as np
import pytest

from conftest import SHAPES, rewrite_rig, shape_dir
from generated_shapes import GENERATED

TEMPERATURES = (0.05, 0.1, 0.3, 1.0, 2.0, 4.0, 10.0)
LIMIT = 0.1
SHARED_SHAPES = ("chair_a", "chair_b", "shapenet_chair_1", "shapenet_chair_2", "airplane_a",
                 "shapenet_plane_2", "shapenet_plane_3", "teapot")


@pytest.fixture(scope="module")
def generated_rig(tmp_path_factory):
    cache = {}

    def get(name):
        if name not in cache:
            pytest.importorskip("torch")
            from neuralmls.service import train_rig
            folder = tmp_path_factory.mktemp(name)
            obj, cps = GENERATED[name](folder)
            rig = folder / f"{name}.rig"
            train_rig(obj, cps, rig)
            cache[name] = (obj, cps, rig)
        return cache[name]
    return get


def _spikes(obj, cps, rig_path, temperatures=TEMPERATURES):
    """{(deformation, T): max spike over the moved control points}."""
    pytest.importorskip("scipy")
    from neuralmls.evaluation import needle_probes, needle_spike
    from neuralmls.runtime import Rig
    from neuralmls.runtime.control_points import load_control_points
    from neuralmls.service import load_surface
    rig = Rig.load(rig_path, cache=False)
    surface = load_surface(obj)
    probes, groups = needle_probes(surface.points, surface.triangles(), rig.control_points)
    out = {}
    for d in load_control_points(cps).deformations:
        q = d.resolve(rig.names, rig.control_points)
        for t in temperatures:
            moved = rig.deform(probes, q, temperature=t)
            out[d.name, t] = float(np.nanmax(needle_spike(probes, moved, groups,
                                                          rig.control_points, q)))
    return out


@pytest.mark.parametrize("name", SHARED_SHAPES)
def test_no_needles_on_the_shared_shapes(trained_rig, name):
    folder = shape_dir(name)
    spikes = _spikes(folder / "model.obj", folder / "control_points.json", trained_rig(name))
    worst = max(spikes, key=spikes.get)
    assert spikes[worst] <= LIMIT, f"{name} {worst}: spike {spikes[worst]:.3f}"


@pytest.mark.parametrize("name", sorted(GENERATED))
def test_no_needles_on_shapes_nobody_tuned_the_defaults_on(generated_rig, name):
    obj, cps, rig = generated_rig(name)
    spikes = _spikes(obj, cps, rig)
    worst = max(spikes, key=spikes.get)
    assert spikes[worst] <= LIMIT, f"{name} {worst}: spike {spikes[worst]:.3f}"


def test_the_measure_sees_the_singular_locks_needle(trained_rig, tmp_path):
    """The same rig with the format-2 singular lock (radius 0.05 x the nearest-neighbour
    distance, what training wrote before) spikes far above the limit at high T."""
    from neuralmls.runtime.lock import nearest_distances
    if not (SHAPES / "teapot" / "model.obj").exists():
        pytest.skip("shared data not found")
    folder = shape_dir("teapot")

    def singular(m):
        m["defaults"].pop("lock")
        m["defaults"]["lock_radius"] = list(
            0.05 * nearest_distances(np.asarray(m["control_points"]["positions"])))
        m["format_version"] = 2
        return m
    old = rewrite_rig(trained_rig("teapot"), tmp_path / "old.rig", singular)
    spikes = _spikes(folder / "model.obj", folder / "control_points.json", old, (4.0, 10.0))
    assert max(spikes.values()) > 3 * LIMIT
