"""Write one Xform prim per control point at its rest position (the rig's space) under
/NeuralMLS/<rig>, each named for USD with its own name kept in 'neuralmls:name', and the
rig's digest in the layer's metadata. Key them in any DCC, then 'neuralmls deform RIG SHOT
--controls FILE' (see docs/shots.md).
"""

from neuralmls.runtime.errors import UsageError

from . import args as a

NAME = "controls"


def add_parser(sub):
    p = sub.add_parser(NAME, help="write the rig's control points as USD prims to animate",
                       description=__doc__)
    a.rig(p)
    p.add_argument("--output", "-o", required=True, metavar="USD",
                   help="controls layer to write (.usda, .usdc or .usd)")
    p.add_argument("--stage", default=None, metavar="USD",
                   help="take upAxis and metersPerUnit from this stage (the shot the rig deforms); "
                        "default: Y up, and metersPerUnit 1 for a rig trained on a mesh file, "
                        "else USD's 0.01")
    a.expect_sha256(p)
    return a.common(p, run)


def files(args):
    return [args.rig] + ([args.stage] if args.stage else []), [args.output], []


def run(args, console):
    from neuralmls import shots
    if not str(args.output).lower().endswith((".usda", ".usdc", ".usd")):
        raise UsageError(f"{args.output}: the controls layer must be .usda, .usdc or .usd")
    summary = shots.write_controls(args.rig, args.output, stage=args.stage,
                                   expect_sha256=args.expect_sha256)
    console.result(summary, f"wrote {summary['controls']} control prims under "
                            f"{summary['scope']} to {args.output} (upAxis {summary['up_axis']}, "
                            f"metersPerUnit {summary['meters_per_unit']:g})")
    return 0
