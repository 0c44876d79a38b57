"""``neuralmls`` itself: parse, run the verb, and turn what goes wrong into one line on
stderr and an exit code.

Every verb exits 0 on success. User mistakes end in one line on stderr
(``neuralmls: error: ...``) and the exit code of their error class (see
:mod:`neuralmls.runtime.errors`); nothing is half-written. ``NEURALMLS_DEBUG=1`` shows
tracebacks of unexpected errors.
"""

import os
import sys

from neuralmls.runtime.errors import NeuralMLSError

from neuralmls import __version__, service

from .console import Console

INTERNAL_ERROR = 70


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


def check_verb_files(args):
    """One check for every verb: no output names an input or another output, and every
    path is one the operating system can represent (see :func:`atomic_io.check_outputs`).
    A verb says which are which in its module's ``files(args)``."""
    from neuralmls.runtime.atomic_io import check_outputs

    from . import verb_module
    files = getattr(verb_module(args.command), "files", None)
    if files is None:
        return
    inputs, outputs, replaceable = files(args)
    check_outputs(outputs, inputs, replaceable=replaceable)


def main(argv=None):
    from . import build_parser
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
