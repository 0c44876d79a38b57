"""The ``neuralmls`` command line: a thin layer over the Python API.

Every verb exits 0 on success. User mistakes end in one line on stderr
(``neuralmls: error: ...``) and the exit code of their error class (see
:mod:`neuralmls.runtime.errors`); nothing is half-written. ``NEURALMLS_DEBUG=1`` shows
tracebacks of unexpected errors.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

from neuralmls.runtime.errors import DependencyError, NeuralMLSError, UsageError
from neuralmls.runtime.engines import ENGINES
from neuralmls.runtime.rig_format import MLS_MODES
from neuralmls.training.temperature_rule import RULE_RANGE, defaults_text, describe_choice

from . import __version__, service

INTERNAL_ERROR = 70


class _Parser(argparse.ArgumentParser):
    """argparse with the one error form of every verb: ``neuralmls: error: <verb>:
    <problem> (see 'neuralmls <verb> --help')`` (the verb is left out for the top level)."""

    def error(self, message):
        verb = self.prog.split(" ", 1)[1] if " " in self.prog else ""
        self.exit(2, f"neuralmls: error: {verb + ': ' if verb else ''}{message} "
                     f"(see '{self.prog} --help')\n")


def _temperature(text):
    """A temperature in the documented range (see ``neuralmls.runtime.rig.check_temperature``)."""
    from neuralmls.runtime.rig import check_temperature
    try:
        return check_temperature(text)
    except UsageError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def _file_formats(text):
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if names == ("none",):
        return ()
    bad = sorted(set(names) - {"obj", "ply", "xyz", "usd"})
    if bad or not names:
        raise argparse.ArgumentTypeError(f"formats are obj, ply, xyz, usd or none, got {text!r}")
    return names


def _point_counts(text):
    if text.strip() in ("0", "none"):
        return ()
    return tuple(_positive_int(t) for t in text.split(",") if t.strip())


def _temperature_list(text):
    return [_temperature(t) for t in text.split(",") if t.strip()]


def _workers(text):
    from .batch import MAX_WORKERS
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 1 <= value <= MAX_WORKERS:
        raise argparse.ArgumentTypeError(f"must be between 1 and {MAX_WORKERS}, got {value}")
    return value


def _seconds(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not 0 < value <= 86400:
        raise argparse.ArgumentTypeError(f"must be in (0, 86400] seconds, got {text}")
    return value


class Console:
    """Human output on stdout, warnings on stderr, or one JSON document with --json."""

    def __init__(self, args):
        self.json = getattr(args, "json", False)
        self.quiet = getattr(args, "quiet", False) or self.json

    def info(self, text):
        if not self.quiet:
            print(text, flush=True)

    def warn(self, text):
        print(f"neuralmls: warning: {text}", file=sys.stderr, flush=True)

    def result(self, payload, text=None):
        if self.json:
            print(json.dumps(payload, indent=2, default=str))
        elif text is not None and not self.quiet:
            print(text)


# --------------------------------------------------------------------------- train
def cmd_train(args, console):
    training, _ = service.require_training()
    config = training.TrainConfig(max_steps=args.steps, lr=args.lr, seed=args.seed,
                                  objective=args.objective,
                                  target_confidence=args.confidence,
                                  fourier_frequencies=args.fourier_frequencies,
                                  fourier_sigma=args.fourier_sigma, threads=args.threads)
    report = service.train_rig(args.asset, args.control_points, args.output, config,
                       temperature=args.temperature, mode=args.mode,
                       progress=not console.quiet, prims=args.prim, purposes=args.purpose)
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


# --------------------------------------------------------------------------- deform
def _load_rig(args, console=None, cache=None):
    """The verb's rig with its --cache-dir, --engine and --expect-sha256; format notes
    are printed as warnings."""
    return service.load_rig(args.rig, cache_dir=getattr(args, "cache_dir", None),
                            engine=getattr(args, "engine", "auto"),
                            expect_sha256=getattr(args, "expect_sha256", None), cache=cache,
                            warn=console.warn if console is not None else None)


def _options(args):
    """The scene options the verb was given (formats without scenes refuse them)."""
    return service.asset_options(getattr(args, "prim", None), getattr(args, "purpose", None),
                                 getattr(args, "instancing", "transform"),
                                 getattr(args, "flatten", False))


def cmd_deform(args, console):
    service.prefetch(args.asset)  # compiled readers load while the rig does
    rig = _load_rig(args, console)
    name, report = service.deform(rig, args.asset, args.deformation, args.output,
                                  temperature=args.temperature, mode=args.mode,
                                  animate=args.animate, options=_options(args),
                                  force=args.force, warn=console.warn,
                                  require_source_asset=args.require_source_asset)
    for w in report.warnings:
        console.warn(w)
    _cache_warnings(rig, console)
    lines = [report.summary(), *report.notes,
             *(f"skipped {piece}: {why}" for piece, why in report.skipped)]
    console.result({"deformation": name, **report.as_dict()}, "\n  ".join(lines))
    return 0


def _cache_warnings(rig, console):
    if rig.cache is not None and hasattr(rig.cache, "take_warnings"):
        for w in rig.cache.take_warnings():
            console.warn(w)


# --------------------------------------------------------------------------- inspect
def cmd_inspect(args, console):
    from neuralmls.runtime.rig_format import manifest_summary
    if Path(args.rig).is_dir():  # a portable export (neuralmls export)
        portable = _portable()
        meta = portable.read_metadata(args.rig)
        if args.expect_sha256 is not None:
            from neuralmls.runtime.errors import RigError
            from neuralmls.runtime.rig_format import check_expected_digest
            if check_expected_digest(args.expect_sha256) != meta["rig"]["sha256"]:
                raise RigError(f"{args.rig}: exported from rig {meta['rig']['sha256']}, not "
                               f"the expected {args.expect_sha256}")
        print(json.dumps(meta, indent=2) if args.json else "\n".join(portable.describe(meta)))
        return 0
    rig = _load_rig(args, console, cache=False)  # verifies the package and the graph too
    if args.json:
        print(json.dumps(dict(rig.manifest, package_sha256=rig.sha256), indent=2))
        return 0
    print(manifest_summary(rig.manifest, digest=rig.sha256))
    print(f"weight engine: {rig.engine_note}")
    return 0


# --------------------------------------------------------------------------- export
def _portable():
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise DependencyError("export needs onnx (the 'train' extra)") from None
    from neuralmls.exporters import portable
    return portable


def cmd_export(args, console):
    portable = _portable()
    rig = _load_rig(args, console, cache=False)  # verifies the package and its graph
    meta = portable.export_portable(args.rig, args.output, anchors=rig.anchor_logits,
                                    modes=args.modes, expect_sha256=args.expect_sha256)
    graphs = meta["graphs"]
    console.result({"folder": args.output, **meta},
                   f"wrote {len(graphs)} ONNX graphs (opset {meta['opset']}) and "
                   f"{portable.METADATA} to {args.output}: "
                   + ", ".join(f"{g['file']} ({g['nodes']} nodes)" for g in graphs.values()))
    return 0


def _modes(text):
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = sorted(set(names) - set(MLS_MODES))
    if bad or not names:
        raise argparse.ArgumentTypeError(f"modes are {', '.join(MLS_MODES)}, got {text!r}")
    return tuple(m for m in MLS_MODES if m in names)


# --------------------------------------------------------------------------- demo
DEMO_TEMPERATURES = (0.25, 1.0, 4.0)


def cmd_demo(args, console):
    from neuralmls.runtime import Rig
    from neuralmls.runtime.deform import deform_file

    from neuralmls.runtime.control_points import load_control_points

    training, _ = service.require_training()
    asset, cp_path = service.demo_paths()
    out = Path(args.output)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        from neuralmls.runtime.errors import OutputError
        raise OutputError(f"{out}: cannot create the folder ({exc.strerror or exc})") from None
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
    rig = Rig.load(rig_path)
    cpf = load_control_points(cp_path)
    results = []
    for deformation in cpf.deformations:
        targets = deformation.resolve(rig.names, rig.control_points, source=str(cp_path))
        for t in args.temperatures:
            target = out / f"teapot_{deformation.name}_T{t:g}.obj"
            rep = deform_file(rig, asset, targets, target, temperature=t)
            results.append({"deformation": deformation.name, **rep.as_dict()})
            console.info(f"  {deformation.name:<11} T={t:<5g} -> {target}  (max displacement "
                         f"{rep.max_displacement:.4f}, control points within "
                         f"{rep.control_point_error:.2g} of targets)")
    preview = _demo_preview(rig, asset, cpf, out, console)
    console.info(f"done in {time.perf_counter() - start:.1f} s; results in {out}/")
    console.result({"rig": str(rig_path), "outputs": results, "preview": preview,
                    "seconds": time.perf_counter() - start})
    return 0


def _demo_preview(rig, asset, cpf, out, console):
    """A before/after picture when the preview extra is available; None otherwise."""
    try:
        from neuralmls.preview import render_comparison
    except ImportError:
        return None
    target = out / "teapot_preview.png"
    deformation = cpf.deformations[0]
    render_comparison(rig, asset, deformation.resolve(rig.names, rig.control_points), target)
    console.info(f"  preview of '{deformation.name}' -> {target}")
    return str(target)


# --------------------------------------------------------------------------- quantize
def cmd_quantize(args, console):
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise DependencyError("quantize needs onnx (the 'train' extra)") from None
    from neuralmls.quantize import quantize_rig
    figures = quantize_rig(args.rig, args.output, expect_sha256=args.expect_sha256)
    console.result({"rig": args.output, **figures},
                   f"wrote {args.output}: int8 weights {figures['speedup']:.2f}x faster; max "
                   f"|Δweight| {figures['max_abs_weight_difference']:.3g}, max deformation "
                   f"difference {100 * figures['max_deformation_difference_over_bbox_diagonal']:.3g}"
                   "% of the bounding-box diagonal")
    return 0


# --------------------------------------------------------------------------- preview
PREVIEW_SIZE = (1200, 600)  # --size's default, except for temperature strips (450x450 a panel)


def cmd_preview(args, console):
    from neuralmls import preview

    rig = _load_rig(args, console)
    size = args.size or PREVIEW_SIZE
    if args.weights:
        path = preview.render_weights(rig, args.asset, args.weights, args.output,
                                      temperature=args.temperature, log_scale=args.log,
                                      size=size)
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
                                             size=size)
    console.result({"preview": path}, f"wrote {path}")
    return 0


def _size(text):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size out of range: {text}")
    return (w, h)


# --------------------------------------------------------------------------- files
def _spec_file(spec):
    """The file of a ``JSON[:NAME]`` deformation argument."""
    if spec is None:
        return None
    from neuralmls.runtime.control_points import split_deformation_spec
    return split_deformation_spec(spec)[0]


def _evaluate_inputs(args):
    target = Path(args.asset)
    if not target.is_dir():
        return [args.asset, args.control_points, args.rig]
    from .evaluation import shape_folders
    return [f for d in shape_folders(target) for f in (d / "model.obj", d / "control_points.json")]


# verb -> args -> (inputs, outputs, inputs that --force lets an output replace)
VERB_FILES = {
    "train": lambda a: ([a.asset, a.control_points], [a.output], []),
    "deform": lambda a: ([a.rig, a.asset, _spec_file(a.deformation)], [a.output],
                         [a.asset] if a.force else []),
    "inspect": lambda a: ([a.rig], [], []),
    "export": lambda a: ([a.rig], [], []),  # the folder's files: checked by the exporter
    "preview": lambda a: ([a.rig, a.asset, _spec_file(a.deformation)], [a.output], []),
    "batch": lambda a: ([a.manifest], [a.report], []),  # jobs: checked by the manifest compiler
    "evaluate": lambda a: (_evaluate_inputs(a), [a.output], []),
    "quantize": lambda a: ([a.rig], [a.output], []),
    "bench": lambda a: ([a.rig], [a.output], []),
    "demo": lambda a: (list(service.demo_paths()), [a.output], []),
}


def check_verb_files(args):
    """One check for every verb: no output names an input or another output, and every
    path is one the operating system can represent (see :func:`atomic_io.check_outputs`)."""
    from neuralmls.runtime.atomic_io import check_outputs
    files = VERB_FILES.get(args.command)
    if files is None:
        return
    inputs, outputs, replaceable = files(args)
    check_outputs(outputs, inputs, replaceable=replaceable)


# --------------------------------------------------------------------------- parser
def _lazy(module, name):
    """A verb implemented in ``module`` that is imported only when the verb runs (so that
    ``--help`` and the runtime verbs never pay for Dask, libigl or torch)."""
    def run(args, console):
        import importlib
        return getattr(importlib.import_module(module), name)(args, console)
    return run


def _usd_filters(p):
    p.add_argument("--prim", action="append", default=None, metavar="PATTERN",
                   help="scenes (USD, glTF) only: use only prims (glTF: nodes) whose path (or "
                        "an ancestor's) matches this fnmatch pattern (repeatable)")
    p.add_argument("--purpose", action="append", default=None,
                   choices=("default", "render", "proxy", "guide"),
                   help="scenes (USD) only: use only prims of this purpose (repeatable)")


def _expect_sha256(p):
    p.add_argument("--expect-sha256", default=None, metavar="HEX",
                   help="refuse the rig unless its digest (shown by 'inspect') or the sha256 "
                        "of the .rig file equals HEX, a value you trust (see README: threat "
                        "model)")


def build_parser():
    parser = _Parser(prog="neuralmls",
                     description="NeuralMLS: train a learned weight field on a shape's control "
                                 "points, export it to ONNX, deform OBJ/PLY/XYZ/USD/glTF assets with "
                                 "rigid MLS.")
    parser.add_argument("--version", action="store_true",
                        help="print the version and exit (with --verbose: the dependencies' "
                             "versions and which compiled kernels are active, and why not)")
    parser.add_argument("--verbose", action="store_true", help="with --version: the details")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    def common(p, json_flag=True):
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bars or info lines")
        if json_flag:
            p.add_argument("--json", action="store_true",
                           help="print one JSON document on stdout (implies --quiet)")

    p = sub.add_parser("train", help="train a rig on an asset and its control points",
                       description="Train the weight network on the control points (the asset "
                                   "gives the normalisation box and the fingerprint) and write a "
                                   "rig package: ONNX model + metadata. Needs the 'train' extra.")
    p.add_argument("asset", help="OBJ, PLY, XYZ, USD or glTF asset")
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
    p.add_argument("--temperature", "-t", type=_temperature, default=None,
                   help="default temperature stored in the rig (default: surface objective, "
                        f"the largest T in [{RULE_RANGE[0]:g}, {RULE_RANGE[1]:g}] at which "
                        "every control point keeps --confidence on itself, before the lock "
                        "that makes it reach its target exactly; paper objective, 1)")
    p.add_argument("--mode", choices=MLS_MODES, default="rigid",
                   help="default MLS mode stored in the rig (default rigid)")
    p.add_argument("--threads", type=_positive_int, default=0, metavar="N",
                   help="CPU threads for the optimisation (default 1: its products are small, "
                        "and busy-waiting threads slow it down on a shared machine)")
    _usd_filters(p)
    common(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("deform", help="deform an asset with a rig",
                       description="Deform an asset so the rig's control points move to the "
                                   "targets of a deformation. The output has the input's format "
                                   "and topology; only positions (and normals) change.")
    p.add_argument("rig", help="rig file written by 'neuralmls train'")
    p.add_argument("asset", help="OBJ, PLY, XYZ, USD or glTF asset (rest pose)")
    p.add_argument("--deformation", "-d", required=True, metavar="JSON[:NAME]",
                   help="deformation file; ':NAME' picks one of its deformations")
    p.add_argument("--output", "-o", required=True, help="file to write (same format as input)")
    p.add_argument("--temperature", "-t", type=_temperature, default=None,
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
    _expect_sha256(p)
    _usd_filters(p)
    p.add_argument("--instancing", choices=("transform", "deinstance"), default="transform",
                   help="scenes (USD) only: move native instances rigidly at their root (default) or "
                        "de-instance them and deform their points")
    p.add_argument("--flatten", action="store_true",
                   help="scenes (USD) only: write one self-contained flattened layer")
    p.add_argument("--animate", action="store_true",
                   help="scenes (USD) only: the deformation file holds frames keyed by time code; "
                        "write time-sampled points")
    common(p)
    p.set_defaults(func=cmd_deform)

    p = sub.add_parser("inspect", help="describe a rig (or a folder written by 'export')",
                       description="Verify a rig (archive layout, format version, package "
                                   "checksum, graph) and print what it holds and its digest; "
                                   "for a folder written by 'export', check its graphs' "
                                   "sha256 and list their inputs and outputs.")
    p.add_argument("rig")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    _expect_sha256(p)
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("export", help="write a rig as standard ONNX graphs for any ONNX host",
                       description="Write the rig's whole deformation as self-contained "
                                   "ONNX graphs (opset 17, standard operators only): weights "
                                   "(with the rig's lock), MLS from logits and the composed "
                                   "deformation, for each mode, plus portable.json (control "
                                   "points, defaults, each graph's signature, the rig's "
                                   "digest). See README: using a rig without this package. "
                                   "Needs the 'train' extra (onnx).")
    p.add_argument("rig")
    p.add_argument("--output", "-o", required=True, metavar="DIR",
                   help="folder to write (created if missing; its parent must exist)")
    p.add_argument("--modes", type=_modes, default=MLS_MODES, metavar="M1,M2",
                   help="MLS modes to export (default rigid,similarity,affine)")
    _expect_sha256(p)
    common(p)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("preview", help="render a PNG of a deformation or a weight field",
                       description="Render headless PNG pictures: rest vs deformed side by side "
                                   "(--deformation), one control point's weight heat map "
                                   "(--weights NAME), or a temperature strip (--temperatures).")
    p.add_argument("rig")
    p.add_argument("asset", help="asset of any format (OBJ, PLY, XYZ, USD, glTF: their world "
                                 "space)")
    p.add_argument("--deformation", "-d", metavar="JSON[:NAME]")
    p.add_argument("--weights", metavar="NAME", help="heat map of this control point's weight")
    p.add_argument("--log", action="store_true", help="log-scale heat map")
    p.add_argument("--temperature", "-t", type=_temperature, default=None)
    p.add_argument("--temperatures", type=_temperature_list, default=None, metavar="T1,T2,...",
                   help="temperature strip: one panel per temperature")
    p.add_argument("--mode", choices=MLS_MODES, default=None)
    p.add_argument("--size", type=_size, default=None,
                   help="WIDTHxHEIGHT of the whole picture, a temperature strip's too (its "
                        f"panels share the width; default {PREVIEW_SIZE[0]}x{PREVIEW_SIZE[1]}, "
                        "a strip 450x450 per panel)")
    p.add_argument("--output", "-o", required=True, help="PNG file to write")
    _expect_sha256(p)
    common(p)
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("batch", help="run a manifest of train/deform jobs (Dask)",
                       description="Run a YAML/JSON manifest of train and deform jobs on Dask: an "
                                   "embedded local cluster of worker processes, or an existing "
                                   "scheduler. Resumable (a JSON-lines report and per-job "
                                   "completion records), failure-isolated, every failed job named "
                                   "at the end; exit 0 = all succeeded, 1 = some failed, "
                                   "2 = invalid manifest.")
    p.add_argument("manifest", help="jobs.yaml or jobs.json")
    p.add_argument("--workers", type=_workers, default=None,
                   help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--worker-wait", type=_seconds, default=120.0, metavar="S",
                   help="seconds the cluster may have no worker before the jobs left fail "
                        "(default 120)")
    p.add_argument("--report", default=None, metavar="JSONL",
                   help="report file (default: <manifest>.report.jsonl); reruns skip jobs it, "
                        "or their completion records (<output root>/.neuralmls-batch), record "
                        "as done with unchanged inputs and output")
    p.add_argument("--output-root", default=None,
                   help="outputs must stay under this folder (default: the manifest's folder)")
    p.add_argument("--allow-outside", action="store_true",
                   help="allow paths outside the manifest's folder and the output root")
    common(p)
    p.set_defaults(func=_lazy("neuralmls.batch", "cmd_batch"))

    p = sub.add_parser("evaluate", help="compare NeuralMLS with plain MLS and ARAP (paper metrics)",
                       description="Mean |Δ mean curvature|, mean |Δ Laplacian magnitude|, "
                                   "control-point error, needle, bleed (movement where the "
                                   "nearest control point along the surface stays put), folded "
                                   "triangles and edge stretch of NeuralMLS vs plain MLS (inverse "
                                   "distance weights 1/d² and 1/d), ARAP and BBW (libigl; "
                                   "manifold meshes only). "
                                   "ASSET may be a folder of shape folders (model.obj + "
                                   "control_points.json), e.g. ../shared/data/shapes.")
    p.add_argument("asset", help="OBJ mesh, or a folder of shape folders")
    p.add_argument("--control-points", "-c", default=None, metavar="JSON")
    p.add_argument("--deformation", "-d", action="append", default=None, metavar="NAME",
                   help="evaluate only this deformation (repeatable; default: all)")
    p.add_argument("--rig", default=None, help="use this rig (default: train one on the fly)")
    p.add_argument("--temperature", "-t", type=_temperature, default=None)
    p.add_argument("--temperatures", type=_temperature_list, default=None, metavar="T1,T2,...",
                   help="also evaluate NeuralMLS at each of these temperatures")
    p.add_argument("--alpha", type=float, default=1.0,
                   help="plain-MLS weights 1/(d^(2 alpha) + epsilon): alpha (default 1)")
    p.add_argument("--epsilon", type=float, default=1e-8, help="plain-MLS epsilon (default 1e-8)")
    p.add_argument("--output", "-o", default=None, help="write the markdown table here")
    common(p)
    p.set_defaults(func=_lazy("neuralmls.evaluation", "cmd_evaluate"))

    p = sub.add_parser("quantize", help="make an int8 variant of a rig, with its measured error",
                       description="Dynamic int8 quantisation of the weight network "
                                   "(onnxruntime). Measures and records the speed ratio and the "
                                   "error (max |Δweight|, max deformation difference relative "
                                   "to the bounding-box diagonal); 'inspect' shows them.")
    p.add_argument("rig")
    p.add_argument("--output", "-o", required=True, help="rig file to write")
    _expect_sha256(p)
    common(p)
    p.set_defaults(func=cmd_quantize)

    p = sub.add_parser("bench", help="measure speed against the hardware limit and a reference",
                       description="Benchmark in one process: weights vs numpy sgemm, MLS vs "
                                   "numpy+SVD and the research code's torch MLS, end-to-end cold "
                                   "and warm on a ~1.27M-point subdivided teapot, peak memory of "
                                   "a 1M-point deform, and that asset through OBJ/PLY/XYZ/USD "
                                   "files against Blender's import + export of them. Prints "
                                   "ratios (--json for all figures).")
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
    p.add_argument("--view-points", type=_point_counts, default=(50_000, 120_000),
                   metavar="N1,N2", help="mesh sizes of the 'neuralmls view' section (the page "
                   "in headless chromium: ready, pose update, temperature change; 0 = skip; "
                   "default 50000,120000)")
    p.add_argument("--files", type=_file_formats, default=("obj", "ply", "xyz", "usd"),
                   metavar="F1,F2", help="formats deformed through files, each in a fresh "
                   "process, cold and warm (default obj,ply,xyz,usd; 'none' to skip)")
    p.add_argument("--anchor", choices=("auto", "blender", "bytes"), default="auto",
                   help="what file deforms are compared with: Blender's import + export of "
                        "the same file where Blender reads the format (auto, default), or "
                        "reading and writing its bytes")
    p.add_argument("--output", "-o", default=None, metavar="JSON",
                   help="also write the full report to this JSON file")
    common(p)
    p.set_defaults(func=_lazy("neuralmls.bench", "cmd_bench"))

    p = sub.add_parser("demo", help="train and deform the bundled teapot",
                       description="Train a rig on the bundled Utah teapot, deform it with each "
                                   "of its deformations at several temperatures, and write the "
                                   "results to a folder.")
    p.add_argument("--output", "-o", default="neuralmls_demo", help="folder (default neuralmls_demo)")
    p.add_argument("--temperatures", type=_temperature_list, default=list(DEMO_TEMPERATURES),
                   help="comma-separated temperatures (default 0.25,1,4)")
    p.add_argument("--seed", type=int, default=0)
    common(p)
    p.set_defaults(func=cmd_demo)

    from .commands import view
    view.add_parser(sub)
    return parser


def print_version(verbose=False):
    """``neuralmls --version [--verbose]``: the version; verbose, also Python's and the
    dependencies' versions and each compiled kernel: active, or why not (loads them)."""
    print(f"neuralmls {__version__}")
    if not verbose:
        return
    info = service.installation()
    print(f"python {info['python']}; "
          + ", ".join(f"{dist} {version or 'not installed'}"
                      for dist, version in info["packages"].items()))
    print("compiled kernels (the 'fast' extra; where one is off, the numpy path runs):")
    kernels = service.compiled_kernels()
    width = max(len(k["name"]) for k in kernels)
    for k in kernels:
        state = "active" if k["active"] else "off"
        print(f"  {k['name']:<{width}}  {state:<6}  {k['status']}  - {k['does']}")


def main(argv=None):
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error already printed
        return exc.code if isinstance(exc.code, int) else 2
    if args.version:
        print_version(verbose=args.verbose)
        return 0
    if not args.command:
        parser.print_help()
        return 2
    console = Console(args)
    from neuralmls.runtime.cpu import tune_allocator
    tune_allocator()
    previous = _raise_on_termination()
    try:
        check_verb_files(args)
        return args.func(args, console)
    except NeuralMLSError as exc:
        print(f"neuralmls: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("neuralmls: interrupted", file=sys.stderr)
        return 130
    except Terminated as exc:
        print(f"neuralmls: terminated by signal {exc.signum}", file=sys.stderr)
        return 128 + exc.signum
    except MemoryError:
        print("neuralmls: error: out of memory", file=sys.stderr)
        return INTERNAL_ERROR
    except BrokenPipeError:  # the reader of stdout went away (`neuralmls inspect r | head`)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes at exit
        return 128 + 13  # as a shell tool killed by SIGPIPE
    except Exception as exc:  # a bug, not a user mistake: say so in one line
        if os.environ.get("NEURALMLS_DEBUG"):
            raise
        print(f"neuralmls: internal error: {type(exc).__name__}: {exc} "
              "(set NEURALMLS_DEBUG=1 for a traceback)", file=sys.stderr)
        return INTERNAL_ERROR
    finally:
        _restore_signals(previous)


class Terminated(BaseException):
    """SIGTERM/SIGHUP as an exception, so that ``finally`` blocks (temporary files of
    atomic writes) run before the process ends."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def _raise_on_termination():
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(signum, frame):
        raise Terminated(signum)

    previous = {}
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None and signal.getsignal(sig) in (signal.SIG_DFL, None):
            previous[sig] = signal.signal(sig, handler)
    return previous


def _restore_signals(previous):
    import signal
    for sig, old in previous.items():
        signal.signal(sig, old)


if __name__ == "__main__":
    sys.exit(main())
