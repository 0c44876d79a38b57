"""The server of ``neuralmls view``: one view's files, from memory, on the loopback only.

It is part of the untrusted-input surface (any page the user's browser has open can send
it requests), so it:

- binds a loopback address only (:func:`check_host` refuses any other, e.g. 0.0.0.0);
- answers only requests whose Host header names it (127.0.0.1:PORT, localhost:PORT or
  [::1]:PORT), so a DNS-rebinding page cannot read the view (421 otherwise);
- serves only the view's own files, looked up by exact name in memory: no path ever
  reaches the file system, so there is no traversal (404 for anything else);
- answers GET and HEAD only (405), writes nothing, logs nothing to disk;
- sends COOP/COEP (and CORP), which make the page cross-origin isolated so that
  onnxruntime-web may use wasm threads, plus a Content-Security-Policy that keeps the
  page to its own files.
"""

import ipaddress
import socket
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import unquote

from neuralmls.runtime.errors import UsageError

LOOPBACK_NAMES = {"localhost": "127.0.0.1"}
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".mjs": "text/javascript; charset=utf-8", ".wasm": "application/wasm",
                 ".json": "application/json", ".png": "image/png", ".jpg": "image/jpeg",
                 ".jpeg": "image/jpeg", ".webp": "image/webp", ".gltf": "model/gltf+json",
                 ".glb": "model/gltf-binary", ".mtl": "text/plain; charset=utf-8",
                 ".obj": "text/plain; charset=utf-8"}
SECURITY_HEADERS = {
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Embedder-Policy": "require-corp",
    "Cross-Origin-Resource-Policy": "same-origin",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
    "Content-Security-Policy": "default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; "
                               "worker-src 'self' blob:; img-src 'self' data: blob:; "
                               "style-src 'self' 'unsafe-inline'; connect-src 'self' data: blob:; "
                               "object-src 'none'; base-uri 'none'; frame-ancestors 'none'",
}


def check_host(host):
    """The loopback address to bind for ``host`` (127.0.0.1, ::1, localhost, 127.x.y.z);
    UsageError for any other: the view is for this machine only."""
    address = LOOPBACK_NAMES.get(str(host).lower(), str(host))
    try:
        ip = ipaddress.ip_address(address.strip("[]"))
    except ValueError:
        ip = None
    if ip is None or not ip.is_loopback:
        raise UsageError(f"view serves on the loopback interface only (127.0.0.1 or ::1), not "
                         f"{host!r}; to share a view, write it with --export DIR and put the "
                         "folder on a static file server")
    return str(ip)


def content_type(name):
    dot = name.rfind(".")
    return CONTENT_TYPES.get(name[dot:].lower() if dot >= 0 else "", "application/octet-stream")


class _Handler(BaseHTTPRequestHandler):
    server_version = "neuralmls-view"
    sys_version = ""
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):  # noqa: A002 - the base class's signature
        pass

    def _send(self, status, kind, body):
        """One response: ``body`` (bytes) of Content-Type ``kind``, with the security
        headers; a HEAD request gets the headers only."""
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        for key, value in SECURITY_HEADERS.items():
            self.send_header(key, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _refuse(self, status, text):
        self._send(status, "text/plain; charset=utf-8", (text + "\n").encode())

    def _serve(self):
        host = self.headers.get("Host", "")
        if host.lower() not in self.server.allowed_hosts:
            return self._refuse(HTTPStatus.MISDIRECTED_REQUEST,
                                "this server answers only to its own address")
        # origin-form only ("/name?query"): an absolute URI names another server
        raw = self.path.split("#", 1)[0].split("?", 1)[0]
        path = unquote(raw) if raw.startswith("/") else None
        name = None if path is None else "index.html" if path == "/" else path[1:]
        data = self.server.files.get(name) if name else None
        if data is None:
            return self._refuse(HTTPStatus.NOT_FOUND, "not a file of this view")
        self._send(HTTPStatus.OK, content_type(name), data)

    def do_GET(self):  # noqa: N802 - http.server's names
        self._serve()

    def do_HEAD(self):  # noqa: N802
        self._serve()

    def _not_allowed(self):
        self._refuse(HTTPStatus.METHOD_NOT_ALLOWED, "this server only serves files (GET, HEAD)")

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _not_allowed  # noqa: N815


class ViewServer(ThreadingHTTPServer):
    """Serve ``files`` ({URL path: bytes}) on ``host`` (loopback only) and ``port`` (0: a
    free one). ``url`` is the page's address; :meth:`start` serves in a background thread
    (tests), :meth:`serve_forever` in this one; :meth:`close` stops and frees the port."""

    daemon_threads = True
    allow_reuse_address = False

    def __init__(self, files, host="127.0.0.1", port=0):
        address = check_host(host)
        self.address_family = socket.AF_INET6 if ":" in address else socket.AF_INET
        self.files = dict(files)
        try:
            super().__init__((address, int(port)), _Handler)
        except OSError as exc:
            raise UsageError(f"cannot serve on {address} port {port}: {exc.strerror}") from None
        self.port = self.server_address[1]
        shown = f"[{address}]" if ":" in address else address
        names = {shown} | ({"localhost"} if address in ("127.0.0.1", "::1") else set())
        self.allowed_hosts = {f"{h}:{self.port}" for h in names}
        self.url = f"http://{shown}:{self.port}/"
        self._thread = None

    def start(self):
        self._thread = threading.Thread(target=self.serve_forever, name="neuralmls-view",
                                        daemon=True)
        self._thread.start()
        return self

    def close(self):
        if self._thread is not None:
            self.shutdown()
            self._thread.join()
            self._thread = None
        self.server_close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
