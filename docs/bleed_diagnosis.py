"""Where the bleed of the generated shapes comes from, and three changes to the weights
or to rigid MLS measured against it (EVALUATION.md, "Where the bleed comes from").

    .venv/bin/python docs/bleed_diagnosis.py [--shapes ../shared/data/shapes] [--work DIR]

Rigs: the surface objective with the shipped width (``softening`` 0.3), at the shipped
rule's temperature (c = 0.8) with the shipped blend lock (0.5 × the nearest-neighbour
distance), trained into ``--work`` under the names ``docs/select_defaults.py`` uses, so a
work folder of that script is reused. Part 1: per owner (the unmoved control point nearest
along the surface), how far its points move (in units of the largest offset) and how
much of their weight is on moved control points. Part 2: every deformation of every shape
under each variant, as ratios to plain rigid MLS (1/d²) plus bleed and folds:

- ``rig``: the rig as it deforms today;
- ``× 1/d²``: the rig's weights times 1/d² (d over the bounding-box diagonal), rows
  renormalised: the tail falls off as MLS's does;
- ``mix γ``: (1 - γ) × the rig's weights + γ × MLS's normalised weights;
- ``rotation at k·T``: rigid MLS whose centroids p*, q* use the rig's weights and whose
  rotation uses the same network at k times the temperature (a smoother field); control
  points still land on their targets where the lock makes the weights one-hot;
- ``rotation from MLS``: the same, the rotation from MLS's 1/d² weights.

Part 3: folds at the default temperature under other temperature choices (the rule with
c in FOLD_CONFIDENCES, a fixed T in FOLD_TEMPERATURES; the lock as shipped): on how many
of the shared deformations more triangles fold than with plain MLS.

Output: markdown (stdout).
"""

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs"))
import select_defaults as sd  # noqa: E402  (its shapes, rigs and rule)

SOFTENING, CONFIDENCE, LOCK = 0.3, 0.8, 0.5
VARIANTS = ("rig", "× 1/d²", "mix 0.1", "mix 0.3", "rotation at 2·T", "rotation at 10·T",
            "rotation from MLS")
FOLD_CONFIDENCES = (0.5, 0.6, 0.7, 0.8)
FOLD_TEMPERATURES = (1.0, 1.5, 2.0, 3.0)


def split_rigid(x, w, v, p, q):
    """Rigid MLS of points x (n, 3): centroids from weights w (n, k), the rotation from the
    covariance weighted by v (n, k) about those centroids (best rotation by SVD)."""
    w = w / w.sum(1, keepdims=True)
    v = v / v.sum(1, keepdims=True)
    ps, qs = w @ p, w @ q
    s = np.einsum("nk,nki,nkj->nij", v, p[None] - ps[:, None], q[None] - qs[:, None])
    u, _, vt = np.linalg.svd(s)
    flip = np.ones((len(x), 3))
    flip[:, 2] = np.sign(np.linalg.det(u @ vt))
    r = np.einsum("nij,nj,njk->nik", u, flip, vt)  # row vectors: y = (x - p*) r + q*
    return np.einsum("ni,nij->nj", x - ps, r) + qs


def shape_case(name, shapes, work):
    """One shape with its rig at the shipped defaults: a namespace of rig, t (its
    temperature), v0 (rest vertices), tris, cp (control points) and deformations."""
    from types import SimpleNamespace

    from neuralmls.evaluation import check_triangles
    from neuralmls.runtime import Rig
    from neuralmls.runtime.control_points import load_control_points
    from neuralmls.service import load_surface, train_rig
    from neuralmls.training import TrainConfig
    obj, cps = sd.shape_paths(name, shapes, work)
    path = Path(work) / f"{name}_s{SOFTENING}.rig"
    if not path.exists():
        train_rig(obj, cps, path, TrainConfig(softening=SOFTENING))
    base = Rig.load(path, cache=False)
    t = sd.rule_temperature(base.anchor_logits, CONFIDENCE)
    surface = load_surface(obj)
    rig = sd.candidate_rig(base, t, LOCK)
    return SimpleNamespace(rig=rig, t=t, v0=surface.points, cp=rig.control_points,
                           tris=check_triangles(surface.triangles(), len(surface.points), obj),
                           deformations=load_control_points(cps).deformations)


def deformed(variant, v0, rig, t, cp, q, w_rig, w_mls, diag):
    from neuralmls.runtime import mls
    if variant == "rig":
        return rig.deform(v0, q)
    if variant == "× 1/d²":
        d2 = ((v0[:, None, :] - cp[None]) ** 2).sum(2) / diag ** 2
        w = w_rig / (d2 + 1e-12)
        return mls.rigid(v0, w / w.sum(1, keepdims=True), cp, q)
    if variant.startswith("mix"):
        g = float(variant.split()[1])
        return mls.rigid(v0, (1 - g) * w_rig + g * w_mls / w_mls.sum(1, keepdims=True), cp, q)
    if variant == "rotation from MLS":
        return split_rigid(v0, w_rig, w_mls, cp, q)
    k = float(variant.split()[2].split("·")[0])
    return split_rigid(v0, w_rig, rig.weights(v0, k * t).astype(np.float64), cp, q)


def owners_report(name, c):
    """Markdown lines: per unmoved owner of shape ``name`` (case ``c``, :func:`shape_case`),
    how far its points move and where their weight is, with the rig and plain MLS."""
    from neuralmls.evaluation import euclidean_weights
    from neuralmls.measures import surface_owners
    from neuralmls.runtime import mls
    rig, t, v0, cp = c.rig, c.t, c.v0, c.cp
    owners = surface_owners(v0, c.tris, cp)
    lines = [f"**{name}** (T = {t:.2f}): per unmoved owner, its points' mean movement / the "
             "largest offset, their mean weight on the moved control points, and their median "
             "weight on each control point (rig | plain MLS)", "",
             "| deformation | owner | points | moves: rig | MLS | weight on moved: rig | MLS | "
             f"median weights ({', '.join(rig.names)}): rig | MLS |",
             "|---|---|---:|---:|---:|---:|---:|---|---|"]
    fields = {"rig": rig.weights(v0, t).astype(np.float64), "MLS": euclidean_weights(v0, cp)}
    for d in c.deformations:
        q = d.resolve(rig.names, cp)
        offsets = np.linalg.norm(q - cp, axis=1)
        moves, on_moved, normed = {}, {}, {}
        for label, w in fields.items():
            w = normed[label] = w / w.sum(1, keepdims=True)
            moves[label] = np.linalg.norm(mls.rigid(v0, w, cp, q) - v0, axis=1) / offsets.max()
            on_moved[label] = w[:, offsets > 0].sum(1)
        for i in np.flatnonzero(offsets == 0):
            sel = owners == i
            if sel.any():
                medians = [" ".join(f"{m:.3f}" for m in np.median(normed[f][sel], axis=0))
                           for f in ("rig", "MLS")]
                lines.append(f"| {d.name} | {rig.names[i]} | {int(sel.sum())} | "
                             f"{moves['rig'][sel].mean():.3f} | {moves['MLS'][sel].mean():.3f} | "
                             f"{on_moved['rig'][sel].mean():.3f} | "
                             f"{on_moved['MLS'][sel].mean():.3f} | {medians[0]} | {medians[1]} |")
    return lines


def measure_shape(name, c):
    """(rows of every variant on every deformation, rows of every temperature choice's
    folds on every deformation) of shape ``name`` (case ``c``, :func:`shape_case`)."""
    from neuralmls.evaluation import curvature_and_laplacian, distortion, euclidean_weights
    from neuralmls.measures import bleed, folds, surface_owners
    from neuralmls.runtime import mls
    rig, t, v0, cp, tris = c.rig, c.t, c.v0, c.cp, c.tris
    m0 = curvature_and_laplacian(v0, tris)
    owners = surface_owners(v0, tris, cp)
    w_mls = euclidean_weights(v0, cp)
    w_rig = rig.weights(v0, t).astype(np.float64)
    diag = float(np.linalg.norm(v0.max(0) - v0.min(0)))
    choices = [(f"rule c = {conf}", sd.rule_temperature(rig.anchor_logits, conf))
               for conf in FOLD_CONFIDENCES] + [(f"T = {tf:g}", tf) for tf in FOLD_TEMPERATURES]
    rows, fold = [], []
    for d in c.deformations:
        q = d.resolve(rig.names, cp)
        v_mls = mls.rigid(v0, w_mls, cp, q)
        h0, l0, _ = distortion(v0, v_mls, tris, m0)
        base = {"bleed": bleed(v0, v_mls, owners, cp, q)[0], "fold": folds(v0, v_mls, tris)[0]}
        for variant in VARIANTS:
            v1 = deformed(variant, v0, rig, t, cp, q, w_rig, w_mls, diag)
            h, lap, _ = distortion(v0, v1, tris, m0)
            rows.append({"shape": name, "deformation": d.name, "variant": variant,
                         "dH": h / h0, "dL": lap / l0, "bleed": bleed(v0, v1, owners, cp, q)[0],
                         "bleed MLS": base["bleed"], "fold": folds(v0, v1, tris)[0],
                         "fold MLS": base["fold"]})
        for label, tf in choices:
            mine = folds(v0, sd.candidate_rig(rig, tf, LOCK).deform(v0, q), tris)[0]
            fold.append({"choice": label, "case": f"{name} / {d.name}", "fold": mine,
                         "fold MLS": base["fold"]})
    return rows, fold


def summary_lines(rows):
    generated = set(sd.CATEGORIES["generated"])

    def order(r):
        return (r["shape"] != "fork", r["shape"], r["deformation"])
    cases = sorted((r for r in rows if r["variant"] == "rig" and r["shape"] in generated),
                   key=order)
    names = ", ".join(f"{r['shape']} {r['deformation']}" for r in cases)
    mls_bleed = " / ".join(f"{r['bleed MLS']:.3f}" for r in cases)
    mls_fold = " / ".join(f"{100 * r['fold MLS']:.2f}" for r in cases)
    shared_n = sum(r["variant"] == "rig" and r["shape"] not in generated for r in rows)
    lines = [f"Generated cases, in this order: {names}. Plain MLS on them: bleed {mls_bleed}, "
             f"folded {mls_fold} %.", "",
             "| variant | generated: dH / MLS | dL / MLS | bleed | folded % | shared "
             f"({shared_n}): median dH | median dL | worst dH / dL | folds above MLS | "
             "bleed / MLS (geometric mean) |",
             "|---|---|---|---|---|---:|---:|---|---:|---:|"]
    for variant in VARIANTS:
        mine = [r for r in rows if r["variant"] == variant]
        gen = sorted((r for r in mine if r["shape"] in generated), key=order)
        shared = [r for r in mine if r["shape"] not in generated]
        dh = np.array([r["dH"] for r in shared])
        dl = np.array([r["dL"] for r in shared])
        bl = [r["bleed"] / r["bleed MLS"] for r in shared if r["bleed"] and r["bleed MLS"]]

        def each(key, fmt, gen=gen, scale=1.0):
            return " / ".join(format(scale * r[key], fmt) for r in gen)
        lines.append(
            f"| {variant} | {each('dH', '.2f')} | {each('dL', '.2f')} | "
            f"{each('bleed', '.3f')} | {each('fold', '.2f', scale=100.0)} | "
            f"{np.median(dh):.3f} | {np.median(dl):.3f} | {dh.max():.2f} / {dl.max():.2f} | "
            f"{sum(r['fold'] > r['fold MLS'] for r in shared)} | "
            f"{float(np.exp(np.mean(np.log(bl)))):.3f} |")
    return lines


def fold_lines(rows):
    lines = ["| temperature at the default | shared deformations folding more than MLS | "
             "the largest excess |", "|---|---:|---|"]
    for choice in dict.fromkeys(r["choice"] for r in rows):
        worse = [r for r in rows if r["choice"] == choice and r["fold"] > r["fold MLS"]]
        top = max(worse, key=lambda r: r["fold"] - r["fold MLS"], default=None)
        excess = "-" if top is None else (f"{top['case']}: {100 * top['fold']:.2f} % "
                                          f"against {100 * top['fold MLS']:.2f} %")
        total = sum(r["choice"] == choice for r in rows)
        lines.append(f"| {choice} | {len(worse)} of {total} | {excess} |")
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shapes", default=str(ROOT.parent / "shared" / "data" / "shapes"))
    ap.add_argument("--work", default="select_defaults_work")
    args = ap.parse_args()
    Path(args.work).mkdir(parents=True, exist_ok=True)
    lines, rows, fold = [], [], []
    for category, names in sd.CATEGORIES.items():
        for name in names:
            print(f"measuring {name} ...", file=sys.stderr, flush=True)
            case = shape_case(name, args.shapes, args.work)
            if category == "generated":
                lines += owners_report(name, case) + [""]
            mine, folded = measure_shape(name, case)
            rows += mine
            fold += folded if category != "generated" else []
    print("\n".join(lines + summary_lines(rows) + [""] + fold_lines(fold)))


if __name__ == "__main__":
    main()
