"""The ``neuralmls`` command line: one module per verb, a thin layer over
:mod:`neuralmls.service`.

Every verb module has the same shape::

    NAME = "deform"                  # the verb
    def add_parser(sub): ...         # adds its parser to the subparsers, returns it
    def run(args, console) -> int    # the exit code; user errors raise neuralmls.runtime.errors
    def files(args): ...             # optional: (inputs, outputs, inputs an output may replace)

A verb is registered by adding its module name to ``VERBS``. :func:`main` (in ``_main``)
parses, runs the verb and turns errors into one line and an exit code. Verb modules import
what they need beyond argparse only when they run, so ``--help`` stays fast.
"""

import importlib

VERBS = ("train", "deform", "controls", "inspect", "export", "preview", "batch", "evaluate",
         "quantize", "bench", "demo", "view")


def verb_module(name):
    """The module of the verb ``name``."""
    return importlib.import_module(f"{__name__}.{name}")


def build_parser():
    from .args import Parser
    parser = Parser(prog="neuralmls",
                    description="NeuralMLS: train a learned weight field on a shape's control "
                                "points, export it to ONNX, deform OBJ/PLY/XYZ/STL/OFF/USD/glTF "
                                "assets with rigid MLS.")
    parser.add_argument("--version", action="store_true",
                        help="print the version and exit (with --verbose: the dependencies' "
                             "versions and which compiled kernels are active, and why not)")
    parser.add_argument("--verbose", action="store_true", help="with --version: the details")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name in VERBS:
        verb_module(name).add_parser(sub)
    return parser


from ._main import INTERNAL_ERROR, main, print_version  # noqa: E402

__all__ = ["INTERNAL_ERROR", "VERBS", "build_parser", "main", "print_version", "verb_module"]
