"""Deform an asset so the rig's control points move to the targets of a deformation. The output
has the input's format and topology; only positions (and normals) change.
"""

from neuralmls.runtime.engines import ENGINES
from neuralmls.runtime.rig_format import MLS_MODES

from neuralmls import service
from neuralmls.runtime.errors import UsageError

from . import args as a
from .deform_shot import run_shot, shot_arguments

NAME = "deform"


def add_parser(sub):
    p = sub.add_parser(NAME, help="deform an asset with a rig",
                       description=__doc__)
    a.rig(p)
    a.rest_asset(p)
    a.deformation(p, "deformation file; ':NAME' picks one of its deformations (or --controls)")
    p.add_argument("--output", "-o", required=True, help="file to write (same format as input)")
    p.add_argument("--temperature", "-t", type=a.temperature, default=None,
                   help="softmax temperature in [1e-6, 1e6] (default: the rig's); low = "
                        "interpolating, high = smooth")
    p.add_argument("--mode", choices=MLS_MODES, default=None,
                   help="MLS mode (default: the rig's, normally rigid)")
    p.add_argument("--force", action="store_true",
                   help="allow the output to replace the asset itself (never the rig or the "
                        "deformation file)")
    p.add_argument("--require-source-asset", action="store_true",
                   help="refuse (exit 3, nothing written) an asset that is not the rig's "
                        "source asset (point count and positions); without it that is a "
                        "warning, for a rig trained on a proxy of this asset")
    p.add_argument("--cache-dir", default=None, metavar="DIR",
                   help="keep the network's logits for this asset in DIR (checksummed); later "
                        "deformations of the same asset with the same rig skip the network")
    p.add_argument("--engine", choices=ENGINES, default="auto",
                   help="how the weight network is evaluated: 'piecewise' skips its provably "
                        "linear work (same results, ~5-8x faster on large assets), "
                        "'onnxruntime' runs the ONNX graph; 'auto' (default) picks piecewise "
                        "where it applies")
    a.expect_sha256(p)
    a.add_format_options(p, NAME)
    p.add_argument("--animate", action="store_true",
                   help="scenes (USD) only: the deformation file holds frames keyed by time code; "
                        "write time-sampled points")
    shot_arguments(p)
    return a.common(p, run)


def files(args):
    return ([args.rig, args.asset, a.spec_file(args.deformation), args.controls or None],
            [args.output],
            [args.asset] if args.force else [])


def _check_sources(args):
    """UsageError unless exactly one of --deformation and --controls says where the targets
    come from, with the flags that go with it."""
    if (args.deformation is None) == (args.controls is None):
        raise UsageError("deform needs --deformation JSON[:NAME] or --controls [USD] (one of them)")
    if args.controls is None and (args.frames or args.clips):
        raise UsageError("--frames and --clips go with --controls")
    if args.controls is not None and args.animate:
        raise UsageError("--animate reads frames from a deformation file; --controls reads "
                         "them from USD: use one")


def run(args, console):
    _check_sources(args)
    options = a.format_options(args, NAME, args.asset)
    service.prefetch(args.asset)  # compiled readers load while the rig does
    rig = a.load_rig(args, console)
    if args.controls is not None:
        return run_shot(args, rig, console, options)
    name, report = service.deform(rig, args.asset, args.deformation, args.output,
                                  temperature=args.temperature, mode=args.mode,
                                  animate=args.animate, options=options,
                                  force=args.force, warn=console.warn,
                                  require_source_asset=args.require_source_asset)
    for w in report.warnings:
        console.warn(w)
    a.cache_warnings(rig, console)
    lines = [report.summary(), *report.notes,
             *(f"skipped {piece}: {why}" for piece, why in report.skipped)]
    console.result({"deformation": name, **report.as_dict()}, "\n  ".join(lines))
    return 0
