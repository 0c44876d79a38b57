"""The shot flags of ``neuralmls deform`` (``--controls``, ``--frames``, ``--clips``) and
their handler; the deform verb hands over to :func:`run_shot` when ``--controls`` is given."""

import argparse

from .args import whole_number

NAME = None  # not a verb of its own: part of 'deform'


def _frames(text):
    from neuralmls.runtime.errors import UsageError
    from neuralmls.runtime.formats.usd.controls import parse_frames
    try:
        return parse_frames(text)
    except UsageError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


_clips = whole_number(1, noun="a whole number of frames", bounds=">= 1 frame per clip")


def shot_arguments(p):
    """Add the shot flags to the deform parser."""
    p.add_argument("--controls", nargs="?", const="", default=None, metavar="USD",
                   help="USD shots: deform at every frame of the rig's animated control prims "
                        "(written by 'neuralmls controls', keyed in any DCC) in this file, or, "
                        "given without a file, on the shot's own composed stage; writes "
                        "time-sampled points, normals and extents (see docs/shots.md)")
    p.add_argument("--frames", type=_frames, default=None, metavar="A:B",
                   help="with --controls: the frames to deform, inclusive (default: the "
                        "controls' time-code range, else the span of their time samples)")
    p.add_argument("--clips", type=_clips, default=None, metavar="N",
                   help="with --controls: write the frames as USD value clips, one crate layer "
                        "per N frames, plus a clip manifest and a topology layer")


def run_shot(args, rig, console, options):
    from neuralmls import shots
    report = shots.deform_shot(rig, args.asset, args.output, controls=args.controls or None,
                               frames=args.frames, clips=args.clips,
                               temperature=args.temperature, mode=args.mode, options=options,
                               force=args.force,
                               require_source_asset=args.require_source_asset)
    for w in report.warnings:
        console.warn(w)
    if rig.cache is not None and hasattr(rig.cache, "take_warnings"):
        for w in rig.cache.take_warnings():
            console.warn(w)
    lines = [report.summary(), *report.notes,
             *(f"skipped {piece}: {why}" for piece, why in report.skipped)]
    console.result({"controls": args.controls or args.asset, **report.as_dict()},
                   "\n  ".join(lines))
    return 0
