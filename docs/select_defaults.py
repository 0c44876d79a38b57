"""Choose the training defaults out of sample: leave one category out.

    .venv/bin/python docs/select_defaults.py [--shapes ../shared/data/shapes] [--work DIR]

Categories: the shared chairs, the shared airplanes, the teapot, and the shapes that
``tests/generated_shapes.py`` makes (a hand and a fork, which nobody tuned anything on).
Candidates: every combination of

- the temperature rule: the largest T in [0.1, 10] with every control point's weight on
  itself >= c, for c in RULE_CONFIDENCES; or a fixed T in FIXED_TEMPERATURES;
- the blend lock's radius, as a fraction of the distance to the nearest other control
  point (LOCK_FRACTIONS);
- the surface objective's target width (``softening``, SOFTENINGS; this one retrains).

Each candidate is scored on a set of categories by the geometric means, over their
deformations, of its mean-curvature and Laplacian distortion relative to plain rigid MLS
(1/d²), times a penalty of 1.10 for each deformation worse than 1.10x MLS on either
measure; a candidate with a needle (``neuralmls.evaluation.needle_spike`` above 0.1 at
any T in NEEDLE_TEMPERATURES) on any of those deformations is ruled out. For each
category the candidate that scores best on the *other* categories is
reported on the left-out one, next to T = 1 with the same lock and width; the candidate
best on all categories is what training ships. Output: a markdown report (stdout) and the
raw rows (``--json``).
"""

import argparse
import json
import sys
from itertools import product
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RULE_CONFIDENCES = (0.8, 0.9, 0.95)
FIXED_TEMPERATURES = (0.5, 1.0, 2.0)
LOCK_FRACTIONS = (0.25, 0.5)
SOFTENINGS = (0.15, 0.3)
CATEGORIES = {"chairs": ("chair_a", "chair_b", "shapenet_chair_1", "shapenet_chair_2"),
              "airplanes": ("airplane_a", "shapenet_plane_2", "shapenet_plane_3"),
              "teapot": ("teapot",), "generated": ("hand", "fork")}
LIMIT = 1.10
NEEDLE_LIMIT = 0.1
NEEDLE_TEMPERATURES = (0.05, 0.1, 0.3, 1.0, 2.0, 4.0, 10.0)


def rule_temperature(anchors, confidence):
    """The rule's T from the (k, k) logits at the control points, as training chooses it."""
    import torch

    from neuralmls.training.trainer import choose_temperature
    return choose_temperature(torch.as_tensor(anchors), confidence)


def shape_paths(name, shapes, work):
    if name in ("hand", "fork"):
        sys.path.insert(0, str(ROOT / "tests"))
        from generated_shapes import GENERATED
        return GENERATED[name](Path(work) / f"shape_{name}")
    return Path(shapes) / name / "model.obj", Path(shapes) / name / "control_points.json"


def candidate_rig(rig, temperature, fraction):
    """A Rig like ``rig`` with another default temperature and lock radius (in memory)."""
    from neuralmls.runtime import Rig
    from neuralmls.runtime.lock import nearest_distances
    from neuralmls.runtime.rig_format import read_rig
    manifest, model = read_rig(rig.path)
    radius = (fraction * nearest_distances(rig.control_points)).tolist()
    manifest = dict(manifest, defaults=dict(manifest["defaults"], temperature=temperature,
                                            lock={"form": "blend", "radius": radius}))
    return Rig(manifest, model, path=rig.path, cache=False)


def measure_shape(name, shapes, work):
    """Rows {shape, deformation, candidate..., dH, dL} of every candidate on one shape."""
    from neuralmls.evaluation import (check_triangles, curvature_and_laplacian, distortion,
                                      euclidean_weights, needle_probes, needle_spike)
    from neuralmls.runtime import Rig, mls
    from neuralmls.runtime.control_points import load_control_points
    from neuralmls.service import load_surface, train_rig
    from neuralmls.training import TrainConfig
    obj, cps = shape_paths(name, shapes, work)
    surface = load_surface(obj)
    v0 = surface.points
    tris = check_triangles(surface.triangles(), len(v0), obj)
    m0 = curvature_and_laplacian(v0, tris)
    probes, groups = None, None
    deformations = load_control_points(cps).deformations
    rows = []
    for softening in SOFTENINGS:
        path = Path(work) / f"{name}_s{softening}.rig"
        if not path.exists():
            train_rig(obj, cps, path, TrainConfig(softening=softening))
        base = Rig.load(path, cache=False)
        w_mls = euclidean_weights(v0, base.control_points)
        if probes is None:
            probes, groups = needle_probes(v0, tris, base.control_points)
        rules = [(f"rule c={c}", rule_temperature(base.anchor_logits, c)) for c in RULE_CONFIDENCES]
        rules += [(f"T={t:g}", t) for t in FIXED_TEMPERATURES]
        for d in deformations:
            q = d.resolve(base.names, base.control_points)
            h_mls, l_mls, _ = distortion(v0, mls.rigid(v0, w_mls, base.control_points, q), tris, m0)
            for (rule, t), fraction in product(rules, LOCK_FRACTIONS):
                rig = candidate_rig(base, t, fraction)
                h, lap, _ = distortion(v0, rig.deform(v0, q), tris, m0)
                needle = max(float(np.nanmax(needle_spike(
                    probes, rig.deform(probes, q, temperature=tn), groups, rig.control_points, q)))
                    for tn in NEEDLE_TEMPERATURES)
                rows.append({"shape": name, "deformation": d.name, "rule": rule, "T": t,
                             "lock": fraction, "softening": softening,
                             "dH": h / h_mls, "dL": lap / l_mls, "needle": needle})
    return rows


def key(row):
    return (row["rule"], row["lock"], row["softening"])


def score(rows):
    """Lower is better: geometric means of both ratios, with the 1.10 penalty."""
    dh = np.array([r["dH"] for r in rows])
    dl = np.array([r["dL"] for r in rows])
    bad = int(((dh > LIMIT) | (dl > LIMIT)).sum())
    needles = max(r["needle"] for r in rows) > NEEDLE_LIMIT
    return float(np.exp(np.log(dh).mean() + np.log(dl).mean())) * LIMIT ** bad * (1e6 if needles else 1)


def summary(rows):
    dh = np.array([r["dH"] for r in rows])
    dl = np.array([r["dL"] for r in rows])
    return {"deformations": len(rows), "median dH": float(np.median(dh)),
            "median dL": float(np.median(dl)), "worst dH": float(dh.max()),
            "worst dL": float(dl.max()), "needle": max(r["needle"] for r in rows)}


def select(rows, categories):
    """The candidate key with the best score on ``categories``."""
    shapes = {s for c in categories for s in CATEGORIES[c]}
    by = {}
    for r in rows:
        if r["shape"] in shapes:
            by.setdefault(key(r), []).append(r)
    return min(by, key=lambda k: score(by[k]))


def report(rows):
    lines = ["| left out | chosen on the others (rule, lock, softening) | median dH / MLS | "
             "median dL / MLS | worst dH | worst dL | needle | T = 1 (same lock, softening): "
             "median dH | median dL | worst dH | worst dL | needle |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for left in CATEGORIES:
        chosen = select(rows, [c for c in CATEGORIES if c != left])
        mine = [r for r in rows if r["shape"] in CATEGORIES[left] and key(r) == chosen]
        plain = [r for r in rows if r["shape"] in CATEGORIES[left]
                 and key(r) == ("T=1", chosen[1], chosen[2])]
        a, b = summary(mine), summary(plain)
        lines.append(f"| {left} ({a['deformations']}) | {chosen[0]}, {chosen[1]}, {chosen[2]} | "
                     f"{a['median dH']:.3f} | {a['median dL']:.3f} | {a['worst dH']:.3f} | "
                     f"{a['worst dL']:.3f} | {a['needle']:.3f} | {b['median dH']:.3f} | "
                     f"{b['median dL']:.3f} | {b['worst dH']:.3f} | {b['worst dL']:.3f} | "
                     f"{b['needle']:.3f} |")
    shipped = select(rows, list(CATEGORIES))
    every = summary([r for r in rows if key(r) == shipped])
    lines += ["", f"Chosen on all categories (what training ships): {shipped[0]}, lock "
              f"{shipped[1]}, softening {shipped[2]}: median dH {every['median dH']:.3f}, "
              f"median dL {every['median dL']:.3f}, worst {every['worst dH']:.3f} / "
              f"{every['worst dL']:.3f}, needle {every['needle']:.3f} over "
              f"{every['deformations']} deformations."]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shapes", default=str(ROOT.parent / "shared" / "data" / "shapes"))
    ap.add_argument("--work", default="select_defaults_work")
    ap.add_argument("--json", default=None, help="also write the raw rows here")
    args = ap.parse_args()
    Path(args.work).mkdir(parents=True, exist_ok=True)
    rows = []
    for names in CATEGORIES.values():
        for name in names:
            print(f"measuring {name} ...", file=sys.stderr, flush=True)
            rows += measure_shape(name, args.shapes, args.work)
    if args.json:
        Path(args.json).write_text(json.dumps(rows))
    print(report(rows))


if __name__ == "__main__":
    main()
