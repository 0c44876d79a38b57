"""Render headless PNG pictures: rest vs deformed side by side (--deformation), one control
point's weight heat map (--weights NAME), or a temperature strip (--temperatures).
"""

import argparse

from neuralmls.runtime.errors import UsageError
from neuralmls.runtime.rig_format import MLS_MODES

from neuralmls import service

from . import args as a

NAME = "preview"
PREVIEW_SIZE = (1200, 600)  # --size's default, except for temperature strips (450x450 a panel)


def size(text):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size out of range: {text}")
    return (w, h)


def add_parser(sub):
    p = sub.add_parser(NAME, help="render a PNG of a deformation or a weight field",
                       description=__doc__)
    p.add_argument("rig")
    p.add_argument("asset", help="asset of any format (OBJ, PLY, XYZ, USD, glTF: their world "
                                 "space)")
    a.deformation(p)
    p.add_argument("--weights", metavar="NAME", help="heat map of this control point's weight")
    p.add_argument("--log", action="store_true", help="log-scale heat map")
    p.add_argument("--temperature", "-t", type=a.temperature, default=None)
    p.add_argument("--temperatures", type=a.temperature_list, default=None, metavar="T1,T2,...",
                   help="temperature strip: one panel per temperature")
    p.add_argument("--mode", choices=MLS_MODES, default=None)
    p.add_argument("--size", type=size, default=None,
                   help="WIDTHxHEIGHT of the whole picture, a temperature strip's too (its "
                        f"panels share the width; default {PREVIEW_SIZE[0]}x{PREVIEW_SIZE[1]}, "
                        "a strip 450x450 per panel)")
    p.add_argument("--output", "-o", required=True, help="PNG file to write")
    a.expect_sha256(p)
    return a.common(p, run)


def files(args):
    return [args.rig, args.asset, a.spec_file(args.deformation)], [args.output], []


def run(args, console):
    from neuralmls import preview

    rig = a.load_rig(args, console)
    picture = args.size or PREVIEW_SIZE
    if args.weights:
        path = preview.render_weights(rig, args.asset, args.weights, args.output,
                                      temperature=args.temperature, log_scale=args.log,
                                      size=picture)
    else:
        if not args.deformation:
            raise UsageError("preview needs --deformation JSON[:NAME] or --weights NAME")
        _, targets, _ = service.targets_of(rig, args.deformation, warn=console.warn)
        if args.temperatures:
            path = preview.render_temperature_strip(rig, args.asset, targets, args.temperatures,
                                                    args.output, mode=args.mode, size=args.size)
        else:
            path = preview.render_comparison(rig, args.asset, targets, args.output,
                                             temperature=args.temperature, mode=args.mode,
                                             size=picture)
    console.result({"preview": path}, f"wrote {path}")
    return 0
