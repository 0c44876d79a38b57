"""Dynamic int8 quantisation of the weight network (onnxruntime). Measures and records the
speed ratio and the error (max |Δweight|, max deformation difference relative to the
bounding-box diagonal); 'inspect' shows them.
"""

from neuralmls.runtime.errors import require

from . import args as a

NAME = "quantize"


def add_parser(sub):
    p = sub.add_parser(NAME, help="make an int8 variant of a rig, with its measured error",
                       description=__doc__)
    p.add_argument("rig")
    p.add_argument("--output", "-o", required=True, help="rig file to write")
    a.expect_sha256(p)
    return a.common(p, run)


def files(args):
    return [args.rig], [args.output], []


def run(args, console):
    require("quantize needs onnx (the 'train' extra)", "onnx")
    from neuralmls.quantize import quantize_rig
    figures = quantize_rig(args.rig, args.output, expect_sha256=args.expect_sha256)
    console.result({"rig": args.output, **figures},
                   f"wrote {args.output}: int8 weights {figures['speedup']:.2f}x faster; max "
                   f"|Δweight| {figures['max_abs_weight_difference']:.3g}, max deformation "
                   f"difference {100 * figures['max_deformation_difference_over_bbox_diagonal']:.3g}"
                   "% of the bounding-box diagonal")
    return 0
