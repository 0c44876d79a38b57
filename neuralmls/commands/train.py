"""Train the weight network on the control points (the asset gives the normalisation box and
the fingerprint) and write a rig package: ONNX model + metadata. Needs the 'train' extra.
"""

from neuralmls.runtime.rig_format import MLS_MODES
from neuralmls.training.temperature_rule import RULE_RANGE, defaults_text, describe_choice

from neuralmls import service

from . import args as a

NAME = "train"


def add_parser(sub):
    p = sub.add_parser(NAME, help="train a rig on an asset and its control points",
                       description=__doc__)
    p.add_argument("asset", help=f"{a.ASSETS} asset")
    p.add_argument("--control-points", "-c", required=True, metavar="JSON",
                   help="control-point JSON (see README: file formats)")
    p.add_argument("--output", "-o", required=True, metavar="RIG", help="rig file to write")
    p.add_argument("--objective", choices=("surface", "paper"), default="surface",
                   help="surface (default): fit the weights on the asset's own surface to "
                        "inverse graph-distance weights, plus the control points' cross-"
                        "entropy; paper: control points only (the paper's cross-entropy)")
    p.add_argument("--steps", type=int, default=None,
                   help="Adam steps: surface runs exactly this many (default 200); paper "
                        "stops at --confidence or after this many (default 2000)")
    p.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate (default 3e-4)")
    p.add_argument("--confidence", type=float, default=None, metavar="C",
                   help="surface objective: the temperature rule's confidence (see "
                        "--temperature); paper objective: stop once every control point has "
                        "this softmax confidence on itself at T = 1. Default: "
                        f"{defaults_text()}")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--fourier-frequencies", type=int, default=0, metavar="M",
                   help="random Fourier feature encoding with M frequencies (default 0 = off)")
    p.add_argument("--fourier-sigma", type=float, default=1.0, metavar="SIGMA",
                   help="standard deviation of the Fourier frequencies (default 1)")
    p.add_argument("--temperature", "-t", type=a.temperature, default=None,
                   help="default temperature stored in the rig (default: surface objective, "
                        f"the largest T in [{RULE_RANGE[0]:g}, {RULE_RANGE[1]:g}] at which "
                        "every control point keeps --confidence on itself, before the lock "
                        "that makes it reach its target exactly; paper objective, 1)")
    p.add_argument("--mode", choices=MLS_MODES, default="rigid",
                   help="default MLS mode stored in the rig (default rigid)")
    p.add_argument("--threads", type=a.positive_int, default=0, metavar="N",
                   help="CPU threads for the optimisation (default 1: its products are small, "
                        "and busy-waiting threads slow it down on a shared machine)")
    a.add_format_options(p, NAME)
    return a.common(p, run)


def files(args):
    return [args.asset, args.control_points], [args.output], []


def run(args, console):
    options = a.format_options(args, NAME, args.asset)
    training, _ = service.require_training()
    config = training.TrainConfig(max_steps=args.steps, lr=args.lr, seed=args.seed,
                                  objective=args.objective,
                                  target_confidence=args.confidence,
                                  fourier_frequencies=args.fourier_frequencies,
                                  fourier_sigma=args.fourier_sigma, threads=args.threads)
    report = service.train_rig(args.asset, args.control_points, args.output, config,
                               temperature=args.temperature, mode=args.mode,
                               progress=not console.quiet, prims=options.prims,
                               purposes=options.purposes)
    tr = report.manifest["training"]
    for w in tr.get("warnings", []):
        console.warn(f"{args.control_points}: {w}")
    temperature = report.manifest["defaults"]["temperature"]
    choice = describe_choice(tr, temperature)
    console.result(
        {"rig": report.path, "steps": tr["steps"], "final_loss": tr["final_loss"],
         "min_confidence": min(tr["confidence"]), "seconds": tr["seconds"],
         "objective": tr["objective"],
         "default_temperature": temperature, "temperature_choice": choice,
         "temperature_rule": tr["temperature_rule"],
         "default_min_confidence": tr["default_min_confidence"],
         "pose": tr.get("pose"), "warnings": tr.get("warnings", []),
         "parity_error": report.parity_error, "parity_max_abs": report.parity_max_abs,
         "model_sha256": report.manifest["model"]["sha256"],
         "rig_sha256": report.manifest["package_sha256"]},
        f"trained {len(tr['confidence'])} control points in {tr['steps']} steps "
        f"({tr['seconds']:.1f} s, {tr['objective']} objective): loss {tr['final_loss']:.3g}; "
        f"{choice}; {'at the ' + tr['pose'] + '; ' if tr.get('pose') else ''}ONNX parity "
        f"{report.parity_error:.1e}; wrote {report.path}")
    return 0
