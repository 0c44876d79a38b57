"""The ``neuralmls`` console script's entry point (``neuralmls.cli:main``); the verbs live
in :mod:`neuralmls.commands`, one module each."""

import sys

from neuralmls.commands import INTERNAL_ERROR, VERBS, build_parser, main, print_version

__all__ = ["INTERNAL_ERROR", "VERBS", "build_parser", "main", "print_version"]

if __name__ == "__main__":
    sys.exit(main())
