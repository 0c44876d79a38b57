"""Verify a rig (archive layout, format version, package checksum, graph) and print what it
holds and its digest; for a folder written by 'export', check its graphs' sha256 and list
their inputs and outputs.
"""

import json
from pathlib import Path

from . import args as a
from .export import portable

NAME = "inspect"


def add_parser(sub):
    p = sub.add_parser(NAME, help="describe a rig (or a folder written by 'export')",
                       description=__doc__)
    p.add_argument("rig")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    a.expect_sha256(p)
    p.set_defaults(func=run)
    return p


def files(args):
    return [args.rig], [], []


def run(args, console):
    from neuralmls.runtime.rig_format import manifest_summary
    if Path(args.rig).is_dir():  # a portable export (neuralmls export)
        return _inspect_portable(args)
    rig = a.load_rig(args, console, cache=False)  # verifies the package and the graph too
    if args.json:
        print(json.dumps(dict(rig.manifest, package_sha256=rig.sha256), indent=2))
        return 0
    print(manifest_summary(rig.manifest, digest=rig.sha256))
    print(f"weight engine: {rig.engine_note}")
    return 0


def _inspect_portable(args):
    exporter = portable()
    meta = exporter.read_metadata(args.rig)
    if args.expect_sha256 is not None:
        from neuralmls.runtime.errors import RigError
        from neuralmls.runtime.rig_format import check_expected_digest
        if check_expected_digest(args.expect_sha256) != meta["rig"]["sha256"]:
            raise RigError(f"{args.rig}: exported from rig {meta['rig']['sha256']}, not "
                           f"the expected {args.expect_sha256}")
    print(json.dumps(meta, indent=2) if args.json else "\n".join(exporter.describe(meta)))
    return 0
