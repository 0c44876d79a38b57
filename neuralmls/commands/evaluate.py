"""Mean |Δ mean curvature|, mean |Δ Laplacian magnitude|, control-point error, needle, bleed
(movement where the nearest control point along the surface stays put), folded triangles and
edge stretch of NeuralMLS vs plain MLS (inverse distance weights 1/d² and 1/d), ARAP and BBW
(libigl; manifold meshes only). ASSET may be a folder of shape folders (model.obj +
control_points.json), e.g. ../shared/data/shapes.
"""

from pathlib import Path

from neuralmls.runtime.errors import UsageError

from . import args as a

NAME = "evaluate"


def add_parser(sub):
    p = sub.add_parser(NAME, help="compare NeuralMLS with plain MLS and ARAP (paper metrics)",
                       description=__doc__)
    p.add_argument("asset", help="OBJ mesh, or a folder of shape folders")
    p.add_argument("--control-points", "-c", default=None, metavar="JSON")
    p.add_argument("--deformation", "-d", action="append", default=None, metavar="NAME",
                   help="evaluate only this deformation (repeatable; default: all)")
    p.add_argument("--rig", default=None, help="use this rig (default: train one on the fly)")
    p.add_argument("--temperature", "-t", type=a.temperature, default=None)
    p.add_argument("--temperatures", type=a.temperature_list, default=None, metavar="T1,T2,...",
                   help="also evaluate NeuralMLS at each of these temperatures")
    p.add_argument("--alpha", type=float, default=1.0,
                   help="plain-MLS weights 1/(d^(2 alpha) + epsilon): alpha (default 1)")
    p.add_argument("--epsilon", type=float, default=1e-8, help="plain-MLS epsilon (default 1e-8)")
    p.add_argument("--output", "-o", default=None, help="write the markdown table here")
    return a.common(p, run)


def files(args):
    target = Path(args.asset)
    if not target.is_dir():
        return [args.asset, args.control_points, args.rig], [args.output], []
    from neuralmls.evaluation import shape_folders
    inputs = [f for d in shape_folders(target) for f in (d / "model.obj", d / "control_points.json")]
    return inputs, [args.output], []


def _jobs(args):
    """[(asset, control points, name)] to evaluate."""
    from neuralmls.evaluation import shape_folders
    target = Path(args.asset)
    if target.is_dir():
        if args.control_points or args.rig:
            raise UsageError("a folder of shapes takes neither --control-points nor --rig")
        jobs = [(d / "model.obj", d / "control_points.json", d.name) for d in shape_folders(target)]
        if not jobs:
            raise UsageError(f"{target}: no shape folders (model.obj + control_points.json)")
        return jobs
    if not args.control_points:
        raise UsageError("evaluate needs --control-points JSON for a single asset")
    return [(target, Path(args.control_points), target.parent.name or target.stem)]


def run(args, console):
    from neuralmls import evaluation
    from neuralmls.runtime import Rig
    from neuralmls.runtime.atomic_io import atomic_write_text
    rig = Rig.load(args.rig) if args.rig else None
    jobs = _jobs(args)
    results = []
    for asset, cp, name in jobs:
        console.info(f"evaluating {name} ...")
        results += evaluation.evaluate_shape(asset, cp, deformations=args.deformation, rig=rig,
                                             temperature=args.temperature, alpha=args.alpha,
                                             epsilon=args.epsilon, name=name,
                                             temperatures=args.temperatures)
    table = evaluation.results_markdown(results)
    ratio_text = "\n".join(
        f"- {m}: mean-curvature distortion {r['dH_ratio_to_MLS']:.3f}× plain MLS, Laplacian "
        f"{r['dL_ratio_to_MLS']:.3f}×"
        + (f", bleed {r['bleed_ratio_to_MLS']:.3f}×" if "bleed_ratio_to_MLS" in r else "")
        + f" (geometric mean over {r['deformations']} deformations)"
        for m, r in evaluation.summary_ratios(results).items())
    if args.output:
        atomic_write_text(args.output, table + "\n\n" + ratio_text + "\n")
    console.result(evaluation.results_json(results), table + "\n\n" + ratio_text)
    return 0
