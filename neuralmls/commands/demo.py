"""Train a rig on the bundled Utah teapot, deform it with each of its deformations at several
temperatures, and write the results to a folder.
"""

import time

from neuralmls.training.temperature_rule import describe_choice

from neuralmls import service

from . import args as a

NAME = "demo"
DEMO_TEMPERATURES = (0.25, 1.0, 4.0)


def add_parser(sub):
    p = sub.add_parser(NAME, help="train and deform the bundled teapot",
                       description=__doc__)
    p.add_argument("--output", "-o", default="neuralmls_demo", help="folder (default neuralmls_demo)")
    p.add_argument("--temperatures", type=a.temperature_list, default=list(DEMO_TEMPERATURES),
                   help="comma-separated temperatures (default 0.25,1,4)")
    p.add_argument("--seed", type=int, default=0)
    return a.common(p, run)


def files(args):
    return list(service.demo_paths()), [args.output], []


def run(args, console):
    training, _ = service.require_training()
    asset, cp_path = service.demo_paths()
    out = service.make_folder(args.output)
    start = time.perf_counter()
    console.info(f"NeuralMLS demo: the Utah teapot (CC0), {asset.name} with {cp_path.name}")
    rig_path = out / "teapot.rig"
    report = service.train_rig(asset, cp_path, rig_path, training.TrainConfig(seed=args.seed),
                               progress=not console.quiet)
    tr = report.manifest["training"]
    console.info(f"  trained {len(tr['confidence'])} control points in {tr['steps']} steps "
                 f"({tr['seconds']:.1f} s): "
                 f"{describe_choice(tr, report.manifest['defaults']['temperature'])}; "
                 f"ONNX parity {report.parity_error:.1e} -> {rig_path}")
    rig = service.load_rig(rig_path)
    deformations = service.deformations(rig, cp_path)
    results = []
    for name, targets in deformations:
        for t in args.temperatures:
            target = out / f"teapot_{name}_T{t:g}.obj"
            rep = service.deform_to(rig, asset, targets, target, temperature=t)
            results.append({"deformation": name, **rep.as_dict()})
            console.info(f"  {name:<11} T={t:<5g} -> {target}  (max displacement "
                         f"{rep.max_displacement:.4f}, control points within "
                         f"{rep.control_point_error:.2g} of targets)")
    preview = _preview(rig, asset, deformations[0], out, console)
    console.info(f"done in {time.perf_counter() - start:.1f} s; results in {out}/")
    console.result({"rig": str(rig_path), "outputs": results, "preview": preview,
                    "seconds": time.perf_counter() - start})
    return 0


def _preview(rig, asset, deformation, out, console):
    """A before/after picture of the (name, targets) ``deformation`` when the preview extra
    is available; None otherwise."""
    try:
        from neuralmls.preview import render_comparison
    except ImportError:
        return None
    target = out / "teapot_preview.png"
    name, targets = deformation
    render_comparison(rig, asset, targets, target)
    console.info(f"  preview of '{name}' -> {target}")
    return str(target)


