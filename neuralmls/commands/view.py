"""Show the asset with the rig's control points as handles in a web page that deforms it
live with the rig's portable ONNX graphs (onnxruntime-web): temperature, MLS mode, weight
heat map, Save / Load pose. Served on 127.0.0.1 only; --export writes a static folder
instead. Needs onnx (the 'view' or 'train' extra). See docs/viewer.md.
"""

from . import args as a

NAME = "view"


_port = a.whole_number(0, 65535, noun="a port number", bounds="in 0-65535 (0: a free port)")


def add_parser(sub):
    from neuralmls.view.bundle import LOGITS_CHOICES, PAGE_NETWORK_POINTS
    p = sub.add_parser(NAME, help="pose a rig in the browser (three.js + onnxruntime-web)",
                       description=__doc__)
    a.rig(p)
    a.rest_asset(p)
    a.deformation(p, "deformation file whose poses the page offers; ':NAME' (or a file with "
                     "one deformation) shows that pose at start")
    p.add_argument("--port", type=_port, default=0, help="port (default: a free one)")
    p.add_argument("--host", default="127.0.0.1",
                   help="loopback address to serve on: 127.0.0.1 (default), ::1 or localhost; "
                        "any other is refused (share a view with --export)")
    p.add_argument("--no-browser", action="store_true", help="print the URL, open no browser")
    p.add_argument("--export", default=None, metavar="DIR",
                   help="write the view as a static folder instead of serving it (created if "
                        "missing; its parent must exist)")
    p.add_argument("--logits", choices=LOGITS_CHOICES, default="auto",
                   help="where the weight network runs: 'page' (onnxruntime-web), "
                        "'precomputed' (here, shipped checksummed), 'auto' (default): the "
                        f"page up to {PAGE_NETWORK_POINTS:,} points")
    a.expect_sha256(p)
    a.add_format_options(p, NAME)
    return a.common(p, run)


def files(args):
    """(inputs, outputs, replaceable): an export's files are checked by write_export."""
    return [args.rig, args.asset, a.spec_file(args.deformation)], [], []


def run(args, console):
    from neuralmls.view.bundle import build_view, write_export
    from neuralmls.view.server import ViewServer, check_host
    if args.export is None:
        check_host(args.host)  # before any work: a wrong bind is a usage mistake
    options = a.format_options(args, NAME, args.asset)
    view = build_view(args.rig, args.asset, deformation=args.deformation, logits=args.logits,
                      expect_sha256=args.expect_sha256,
                      options=options,
                      progress=console.info)
    for w in view.warnings:
        console.warn(w)
    meta = view.meta
    summary = {"points": meta["asset"]["points"], "control_points": len(meta["control_points"]["names"]),
               "logits": "precomputed" if meta["logits"] else "page", "files": len(view.files),
               "bytes": view.total_bytes}
    if args.export is not None:
        written = write_export(view, args.export, inputs=view.inputs)
        console.result({"folder": args.export, **summary},
                       f"wrote the view of {args.asset} ({summary['points']} points, weights "
                       f"{summary['logits']}) to {args.export}: {len(view.files)} files, "
                       f"{written / 1e6:.1f} MB; serve the folder with any static file server")
        return 0
    server = ViewServer(view.files, host=args.host, port=args.port)
    try:
        console.result({"url": server.url, **summary},
                       f"serving the view of {args.asset} at {server.url} (Ctrl-C stops)")
        if console.json:  # the URL is the one line a script waits for
            import sys
            sys.stdout.flush()
        if not args.no_browser:
            import webbrowser
            if not webbrowser.open(server.url):
                console.warn(f"no browser could be opened; open {server.url}")
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            console.info("stopped")
    finally:
        server.server_close()
    return 0
