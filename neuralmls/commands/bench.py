"""Benchmark in one process: weights vs numpy sgemm, MLS vs numpy+SVD and the research code's
torch MLS, end-to-end cold and warm on a ~1.27M-point subdivided teapot, peak memory of a
1M-point deform, and that asset through OBJ/PLY/XYZ/USD files against Blender's import +
export of them. Prints ratios (--json for all figures).
"""

import argparse
import json

from . import args as a

NAME = "bench"
FILE_FORMATS = ("obj", "ply", "xyz", "usd")


def file_formats(text):
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if names == ("none",):
        return ()
    bad = sorted(set(names) - set(FILE_FORMATS))
    if bad or not names:
        raise argparse.ArgumentTypeError(f"formats are obj, ply, xyz, usd or none, got {text!r}")
    return names


def point_counts(text):
    if text.strip() in ("0", "none"):
        return ()
    return tuple(a.positive_int(t) for t in text.split(",") if t.strip())


def add_parser(sub):
    p = sub.add_parser(NAME, help="measure speed against the hardware limit and a reference",
                       description=__doc__)
    p.add_argument("--rig", default=None, help="rig to use (default: train the bundled teapot)")
    p.add_argument("--subdivisions", type=int, default=5,
                   help="subdivisions of the teapot for the large asset (default 5: 1.27M points)")
    p.add_argument("--repeat", type=int, default=2, help="best of N runs (default 2)")
    p.add_argument("--memory-points", type=int, default=1_000_000,
                   help="points in the peak-memory run (0 = skip; default 1,000,000)")
    p.add_argument("--int8", action="store_true",
                   help="also measure an int8 dynamically quantised weight network")
    p.add_argument("--portable-points", type=int, default=1_000_000, metavar="N",
                   help="points of the portable-graph run (neuralmls export's graphs under "
                        "onnxruntime against this runtime; 0 = skip; default 1,000,000)")
    p.add_argument("--view-points", type=point_counts, default=(50_000, 120_000),
                   metavar="N1,N2", help="mesh sizes of the 'neuralmls view' section (the page "
                   "in headless chromium: ready, pose update, temperature change; 0 = skip; "
                   "default 50000,120000)")
    p.add_argument("--files", type=file_formats, default=FILE_FORMATS,
                   metavar="F1,F2", help="formats deformed through files, each in a fresh "
                   "process, cold and warm (default obj,ply,xyz,usd; 'none' to skip)")
    p.add_argument("--anchor", choices=("auto", "blender", "bytes"), default="auto",
                   help="what file deforms are compared with: Blender's import + export of "
                        "the same file where Blender reads the format (auto, default), or "
                        "reading and writing its bytes")
    p.add_argument("--shot-subdivisions", type=int, default=3, metavar="N",
                   help="shots section: the teapot subdivided N times, twice on one stage "
                        "(default 3: 159k points; 0 = skip)")
    p.add_argument("--output", "-o", default=None, metavar="JSON",
                   help="also write the full report to this JSON file")
    return a.common(p, run)


def files(args):
    return [args.rig], [args.output], []


def run(args, console):
    from neuralmls.bench import run_bench  # torch, pxr and Blender only when the verb runs
    report = run_bench(rig_path=args.rig, subdivisions=args.subdivisions, repeat=args.repeat,
                       memory_points=args.memory_points, int8=args.int8,
                       console=None if console.quiet else console, files=args.files,
                       anchor=args.anchor, portable_points=args.portable_points,
                       shot_subdivisions=args.shot_subdivisions,
                       view_points=args.view_points)
    if args.output:
        from neuralmls.runtime.atomic_io import atomic_write_text
        atomic_write_text(args.output, json.dumps(report, indent=2))
    if args.json:
        print(json.dumps(report, indent=2))
    return 0
