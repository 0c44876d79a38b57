"""Write the rig's whole deformation as self-contained ONNX graphs (opset 17, standard
operators only): weights (with the rig's lock), MLS from logits and the composed
deformation, for each mode, plus portable.json (control points, defaults, each graph's
signature, the rig's digest). See README: using a rig without this package. Needs the
'train' extra (onnx).
"""

from neuralmls.runtime.errors import require
from neuralmls.runtime.rig_format import MLS_MODES

from . import args as a

NAME = "export"


def add_parser(sub):
    p = sub.add_parser(NAME, help="write a rig as standard ONNX graphs for any ONNX host",
                       description=__doc__)
    p.add_argument("rig")
    p.add_argument("--output", "-o", required=True, metavar="DIR",
                   help="folder to write (created if missing; its parent must exist)")
    p.add_argument("--modes", type=a.modes, default=MLS_MODES, metavar="M1,M2",
                   help="MLS modes to export (default rigid,similarity,affine)")
    a.expect_sha256(p)
    return a.common(p, run)


def files(args):  # the folder's files are checked by the exporter
    return [args.rig], [], []


def portable():
    """The portable exporter (:mod:`neuralmls.exporters.portable`), which needs onnx."""
    require("export needs onnx (the 'train' extra)", "onnx")
    from neuralmls.exporters import portable
    return portable


def run(args, console):
    exporter = portable()
    rig = a.load_rig(args, console, cache=False)  # verifies the package and its graph
    meta = exporter.export_portable(args.rig, args.output, anchors=rig.anchor_logits,
                                    modes=args.modes, expect_sha256=args.expect_sha256)
    graphs = meta["graphs"]
    console.result({"folder": args.output, **meta},
                   f"wrote {len(graphs)} ONNX graphs (opset {meta['opset']}) and "
                   f"{exporter.METADATA} to {args.output}: "
                   + ", ".join(f"{g['file']} ({g['nodes']} nodes)" for g in graphs.values()))
    return 0
