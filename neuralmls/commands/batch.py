"""Run a YAML/JSON manifest of train and deform jobs on Dask: an embedded local cluster of
worker processes, or an existing scheduler. Resumable (a JSON-lines report and per-job
completion records), failure-isolated, every failed job named at the end; exit 0 = all
succeeded, 1 = some failed, 2 = invalid manifest.
"""

import argparse

from . import args as a

NAME = "batch"


def workers(text):
    from neuralmls.batch import MAX_WORKERS
    return a.whole_number(1, MAX_WORKERS, noun="a whole number")(text)


def seconds(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not 0 < value <= 86400:
        raise argparse.ArgumentTypeError(f"must be in (0, 86400] seconds, got {text}")
    return value


def add_parser(sub):
    p = sub.add_parser(NAME, help="run a manifest of train, deform and shot jobs (Dask)",
                       description=__doc__)
    p.add_argument("manifest", help="jobs.yaml or jobs.json")
    p.add_argument("--workers", type=workers, default=None,
                   help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler, e.g. tcp://host:8786")
    p.add_argument("--worker-wait", type=seconds, default=120.0, metavar="S",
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
    return a.common(p, run)


def files(args):  # the jobs' files are checked by the manifest compiler
    return [args.manifest], [args.report], []


def run(args, console):
    from neuralmls.batch import cmd_batch  # Dask only when the verb runs
    return cmd_batch(args, console)
