"""Every fuzz target, by name: a callable on bytes that drives one reader through the
project's public functions (``open_asset`` + the deform loop, ``Rig.load``, the JSON
readers, ``load_jobs``...).

This is the ONE module that knows where the readers live: when a reader moves, only the
imports and the compiled-path switch below change; the harness (:mod:`harness`), the
corpus builder (:mod:`corpus`) and the tests never name a reader.

A target returns normally or raises one of its ``accepts`` classes (the project's
documented one-line user errors). Anything else, an error message spanning several lines,
or a differential target's two paths disagreeing, raises :class:`Crash` (or escapes as
itself): a bug the fuzzer reports.

Targets work in a private folder (:class:`Workspace`) holding the fixtures they need: the
bundled teapot, its control points and a rig trained on it (``fixtures/teapot.rig``, made
by ``python fuzz/corpus.py``).
"""

import atexit
import contextlib
import json
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WORK = Path(os.environ.get("NEURALMLS_FUZZ_WORK", ROOT / "fuzz" / "work"))
FIXTURES = WORK / "fixtures"

# ---------------------------------------------------------------------------- the readers
# (the only place that names them; see the module docstring)
from neuralmls.runtime.errors import (AssetError, ControlPointError, NeuralMLSError,  # noqa: E402
                                      RigError, UsageError)


# Modules holding numba kernels: numba cannot compile bytecode that atheris has
# instrumented (the kernels would silently fall back to numpy), so the harness leaves them
# as they are; the differential targets cover them instead.
NOT_INSTRUMENTED = ("neuralmls.runtime.formats.text_kernel",  # before #22's rooms
                    "neuralmls.runtime.formats.text_io_kernel", "neuralmls.runtime.formats.obj.kernel",
                    "neuralmls.runtime.formats.ply.kernel", "neuralmls.runtime.formats.xyz.kernel",
                    "neuralmls.runtime.normals", "neuralmls.runtime.mls_kernel")


class Crash(Exception):
    """A finding: the input made the reader fail other than with a documented error."""


@dataclass(frozen=True)
class Target:
    fn: object             # callable(data: bytes, ws: Workspace) -> None
    accepts: tuple         # the documented error classes
    suffix: str            # file suffix the seeds of this target have ("" = any)
    differential: bool = False
    max_len: int = 1 << 18  # libFuzzer's -max_len (seeds larger than this are cut)
    needs_rig: bool = False
    doc: str = ""
    reads: tuple = ()       # path fragments of the reader's own files (coverage_report.py)


class Workspace:
    """A private folder for one fuzzing process: fixtures copied in once, a scratch folder
    emptied after every input."""

    def __init__(self, fixtures=FIXTURES):
        (WORK / "tmp").mkdir(parents=True, exist_ok=True)  # (run_all.py removes it at exit)
        self.root = Path(tempfile.mkdtemp(prefix=f"ws-{os.getpid()}-", dir=WORK / "tmp"))
        atexit.register(self.close)
        self.fixtures = Path(fixtures)
        self.scratch = self.root / "s"
        self._rig = None
        self._rig_parts = None
        self._teapot = None

    def close(self):
        shutil.rmtree(self.root, ignore_errors=True)

    @contextlib.contextmanager
    def fresh(self):
        """The scratch folder, empty, for one input."""
        shutil.rmtree(self.scratch, ignore_errors=True)
        self.scratch.mkdir(parents=True)
        try:
            yield self.scratch
        finally:
            shutil.rmtree(self.scratch, ignore_errors=True)

    # ------------------------------------------------------------------ fixtures
    @property
    def rig_path(self):
        p = self.fixtures / "teapot.rig"
        if not p.is_file():
            raise FileNotFoundError(f"{p} missing: run `python fuzz/corpus.py` first")
        return p

    def rig(self):
        """The fixture rig, loaded once (no weight cache: memory stays flat)."""
        if self._rig is None:
            from neuralmls.runtime.rig import Rig
            self._rig = Rig.load(self.rig_path, threads=1, cache=False)
        return self._rig

    def rig_parts(self):
        """(manifest dict, model bytes) of the fixture rig."""
        if self._rig_parts is None:
            from neuralmls.runtime.rig_format import read_rig
            self._rig_parts = read_rig(self.rig_path)
        return self._rig_parts

    def teapot(self):
        """(names, positions (k, 3)) of the bundled teapot's control points."""
        if self._teapot is None:
            from neuralmls.runtime.control_points import load_control_points
            from neuralmls.service import demo_paths
            cpf = load_control_points(demo_paths()[1])
            self._teapot = (list(cpf.names), np.asarray(cpf.positions))
        return self._teapot


def _write(folder, name, data):
    p = folder / name
    p.write_bytes(data)
    return p


def _targets(rig):
    """A real deformation: every control point moved by a few percent of the rig's size."""
    cps = rig.control_points
    size = float(np.ptp(cps, axis=0).max()) or 1.0
    offsets = np.sin(np.arange(cps.size, dtype=np.float64)).reshape(cps.shape) * 0.05 * size
    return cps + offsets


# ------------------------------------------------------------------- compiled switch
def _text_layout():
    """(kernel modules, [(module, size threshold name)]) of the compiled text readers and
    writers: the rooms' kernels (formats/<format>/kernel.py + text_io_kernel, after #22)
    or the one text_kernel module before."""
    try:
        from neuralmls.runtime.formats import text_io, text_io_kernel
        from neuralmls.runtime.formats.obj import kernel as obj_kernel
        from neuralmls.runtime.formats.ply import ascii as ply_ascii
        from neuralmls.runtime.formats.ply import kernel as ply_kernel
        from neuralmls.runtime.formats.xyz import kernel as xyz_kernel
        return ((text_io_kernel, obj_kernel, ply_kernel, xyz_kernel),
                [(text_io_kernel, "MIN_BYTES"), (text_io, "FORMAT_MIN_ROWS"),
                 (ply_ascii, "WALK_ROWS")])
    except ImportError:
        from neuralmls.runtime.formats import ply_ascii, text_kernel
        return ((text_kernel,), [(text_kernel, "MIN_BYTES"), (text_kernel, "FORMAT_MIN_ROWS"),
                                 (ply_ascii, "WALK_ROWS")])


def compiled_available():
    """None when every compiled text kernel loads, else why not (the differential targets
    need them)."""
    modules, _ = _text_layout()
    for m in modules:
        if m.kernels() is None:
            return f"{m.__name__}: {m._KERNELS.error}"
    return None


@contextlib.contextmanager
def text_path(compiled):
    """Force the OBJ/PLY/.xyz text readers and writers onto the compiled (numba) path for
    inputs of any size (``compiled=True``), or onto the numpy/Python path (False)."""
    why = compiled_available() if compiled else None
    if why is not None:
        raise RuntimeError(f"compiled text kernels unavailable: {why}")
    _, switches = _text_layout()
    saved = [getattr(m, name) for m, name in switches]
    for m, name in switches:
        setattr(m, name, 0 if compiled else 1 << 62)
    try:
        yield
    finally:
        for (m, name), value in zip(switches, saved, strict=True):
            setattr(m, name, value)


# ------------------------------------------------------------------------ the targets
def _deform(ws, folder, name, data):
    """open_asset -> the deform loop -> write: what `neuralmls deform` does with a file.
    Returns (asset, output bytes)."""
    from neuralmls.runtime.deform import deform_asset
    from neuralmls.runtime.formats import open_asset
    path = _write(folder, name, data)
    asset = open_asset(path)
    asset.triangles()
    rig = ws.rig()
    out = folder / ("out" + Path(name).suffix)
    deform_asset(rig, asset, out, targets=_targets(rig))
    return asset, out.read_bytes()


def asset_target(name):
    """`deform` on one file; also a finding: the input changed, or an error that leaves
    anything behind (an output, a temporary file)."""
    def run(data, ws):
        with ws.fresh() as folder:
            try:
                _deform(ws, folder, name, data)
            except NeuralMLSError:
                left = sorted(p.name for p in folder.iterdir() if p.name != name)
                if left:
                    raise Crash(f"the error left {', '.join(left)} behind") from None
                raise
            finally:
                if (folder / name).read_bytes() != data:
                    raise Crash("the input file was modified")
    return run


def _summary(asset):
    tri = asset.triangles()
    normals = None
    fn = getattr(asset, "point_normals", None)
    if fn is not None:
        normals = fn()
    return [np.asarray(asset.points), np.asarray(tri),
            None if normals is None else np.asarray(normals), list(asset.pieces)]


def _same(a, b):
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (a is not None and b is not None and a.shape == b.shape and a.dtype == b.dtype
                and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    return a == b


def differential_target(name):
    """The same bytes read (and written back, deformed) on the compiled path and on the
    numpy path: the same arrays and output bytes, or the same error class and message."""
    what = ("points", "triangles", "normals", "pieces", "output")

    def one(data, ws, compiled):
        with text_path(compiled), ws.fresh() as folder:
            try:
                asset, out = _deform(ws, folder, name, data)
            except NeuralMLSError as exc:
                return ("error", type(exc).__name__, str(exc).replace(str(folder), "<ws>"))
            return ("ok", *_summary(asset), out)

    def run(data, ws):
        fast = one(data, ws, True)
        slow = one(data, ws, False)
        if fast[0] != slow[0]:
            raise Crash(f"compiled path: {fast[0]} {fast[1:] if fast[0] == 'error' else ''}; "
                        f"numpy path: {slow[0]} {slow[1:] if slow[0] == 'error' else ''}")
        if fast[0] == "error":
            if fast[1:] != slow[1:]:
                raise Crash(f"the paths fail differently: compiled {fast[1]}: {fast[2]!r}; "
                            f"numpy {slow[1]}: {slow[2]!r}")
            raise_error(fast)
        for label, a, b in zip(what, fast[1:], slow[1:], strict=True):
            if not _same(a, b):
                raise Crash(f"the paths disagree on {label}")
    return run


def raise_error(result):
    """Re-raise a differential result's (agreed) error as its class, so the harness counts
    it as a documented error."""
    from neuralmls.runtime import errors
    raise getattr(errors, result[1])(result[2])


def rig_target(data, ws):
    """A .rig file: Rig.load (layout, digests, manifest, graph, engines), then weights."""
    from neuralmls.runtime.rig import Rig
    from neuralmls.runtime.rig_format import manifest_summary
    with ws.fresh() as folder:
        rig = Rig.load(_write(folder, "r.rig", data), threads=1, cache=False)
        manifest_summary(rig.manifest, rig.sha256)
        rig.weights(rig.control_points)


def manifest_target(data, ws):
    """rig.json as a hostile author writes it: any JSON, with valid checksums (the model's
    sha256 and the package digest recomputed) beside the fixture's real model; then what
    `inspect` and `deform` do with the rig."""
    from neuralmls.runtime.rig import Rig
    from neuralmls.runtime.rig_format import (DIGEST_FIELD, MANIFEST_NAME, MODEL_NAME,
                                              manifest_summary, package_digest, sha256_bytes)
    _, model = ws.rig_parts()
    try:
        manifest = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        manifest = None
    if isinstance(manifest, dict):
        if isinstance(manifest.get("model"), dict):
            manifest["model"]["sha256"] = sha256_bytes(model)
        with contextlib.suppress(Exception):  # (a manifest canonical JSON cannot hold)
            manifest[DIGEST_FIELD] = package_digest(manifest, model)
        with contextlib.suppress(ValueError, RecursionError):
            data = json.dumps(manifest).encode()
    with ws.fresh() as folder:
        path = folder / "m.rig"
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr(MANIFEST_NAME, data)
            zf.writestr(MODEL_NAME, model)
        rig = Rig.load(path, threads=1, cache=False)
        manifest_summary(rig.manifest, rig.sha256)
        points = rig.control_points + 0.01
        rig.deform(points, _targets(rig))


WEIGHT_CACHE_SPLIT = b"\n==neuralmls-fuzz: npy follows==\n"


def weight_cache_target(data, ws):
    """A weight-cache entry on disk (metadata JSON + .npy, split at WEIGHT_CACHE_SPLIT)
    for the fixture rig and 300 fixed points: a bad entry is a warning and a recompute,
    never an error."""
    from neuralmls.runtime.weight_cache import WeightCache, entry_binding
    rig = ws.rig()
    meta, sep, npy = data.partition(WEIGHT_CACHE_SPLIT)
    if not sep:
        meta, npy = b"", data
    points = cache_points(rig)
    with ws.fresh() as folder:
        cache = WeightCache(directory=folder / "cache")
        key, _ = entry_binding(rig.sha256, points, rig.k)
        (folder / "cache").mkdir()
        data_path, meta_path = cache._paths(key)
        data_path.write_bytes(npy)
        meta_path.write_bytes(meta)
        rig.cache, saved = cache, rig.cache
        try:
            logits = rig.logits(points)
        finally:
            rig.cache = saved
        if logits.shape != (len(points), rig.k) or not np.isfinite(logits).all():
            raise Crash(f"the cache gave logits of shape {logits.shape} "
                        f"(finite: {bool(np.isfinite(logits).all())})")


def cache_points(rig):
    """300 fixed points around the rig's control points (over CACHE_MIN_POINTS)."""
    rng = np.random.default_rng(7)
    cps = rig.control_points
    return cps[rng.integers(0, len(cps), 300)] + rng.normal(0, 0.05, (300, 3))


def cache_entry(rig, points, logits=None):
    """The bytes of a valid cache entry (for the seeds): meta + split + npy."""
    from neuralmls.runtime.weight_cache import WeightCache, entry_binding
    with tempfile.TemporaryDirectory() as tmp:
        cache = WeightCache(directory=Path(tmp))
        key, binding = entry_binding(rig.sha256, points, rig.k)
        logits = rig.logits(points) if logits is None else logits
        cache.put(key, logits, binding)
        data_path, meta_path = cache._paths(key)
        return meta_path.read_bytes() + WEIGHT_CACHE_SPLIT + data_path.read_bytes()


def control_points_target(data, ws):
    """A control-point file (what `train -c` reads), every deformation resolved."""
    from neuralmls.runtime.control_points import load_control_points
    with ws.fresh() as folder:
        cpf = load_control_points(_write(folder, "cp.json", data))
        for d in cpf.deformations:
            cpf.deformation(d.name).resolve(cpf.names, cpf.positions)


def deformation_target(data, ws):
    """A deformation file against the teapot's control points: `deform -d FILE[:NAME]`
    (every named deformation) and `--animate FILE`."""
    from neuralmls.runtime.control_points import load_control_points, load_deformation, load_frames
    names, positions = ws.teapot()
    with ws.fresh() as folder:
        path = _write(folder, "d.json", data)
        warnings = []
        load_deformation(str(path), names, positions, warnings)
        try:
            cpf = load_control_points(path, require_points=False)
        except ControlPointError:
            cpf = None
        for d in (cpf.deformations if cpf else [])[:8]:
            load_deformation(f"{path}:{d.name}", names, positions, warnings)
        load_frames(str(path), names, positions)


def batch_target(data, ws):
    """A batch manifest (YAML, or JSON when it starts with '{') in a folder holding the
    teapot, its control points and a rig: validated and expanded, nothing run."""
    from neuralmls.manifest import load_jobs
    from neuralmls.service import demo_paths
    with ws.fresh() as folder:
        obj, cp = demo_paths()[:2]
        shutil.copy(obj, folder / "teapot.obj")
        shutil.copy(cp, folder / "cp.json")
        shutil.copy(ws.rig_path, folder / "t.rig")
        suffix = ".json" if data.lstrip()[:1] == b"{" else ".yaml"
        load_jobs(_write(folder, "jobs" + suffix, data))


ASSET_ERRORS = (AssetError,)
# the reader's own files (path fragments, before and after #22's rooms), for coverage_report
OBJ_FILES = ("formats/obj", "formats/mtl", "text_kernel", "text_io")
PLY_FILES = ("formats/ply", "text_kernel", "text_io")
XYZ_FILES = ("formats/xyz", "formats/point_cloud", "text_kernel", "text_io")
GLTF_FILES = ("formats/gltf", "scene_common")


def _asset(name, suffix, reads, doc):
    return Target(asset_target(name), ASSET_ERRORS, suffix, needs_rig=True, reads=reads,
                  doc=doc)


def _diff(name, suffix, reads, doc):
    return Target(differential_target(name), ASSET_ERRORS, suffix, differential=True,
                  needs_rig=True, reads=reads, doc=doc)


TARGETS = {
    "obj": _asset("a.obj", ".obj", OBJ_FILES, "OBJ: open_asset + deform + write"),
    "ply_ascii": _asset("a.ply", ".ply", PLY_FILES, "ASCII PLY: open_asset + deform + write"),
    "ply_binary": _asset("a.ply", ".ply", PLY_FILES, "binary PLY: open_asset + deform + write"),
    "xyz": _asset("a.xyz", ".xyz", XYZ_FILES, ".xyz point cloud: open_asset + deform + write"),
    "glb": _asset("a.glb", ".glb", GLTF_FILES, "binary glTF: open_asset + deform + write"),
    "gltf": _asset("a.gltf", ".gltf", GLTF_FILES,
                   "JSON glTF (data: URIs): open_asset + deform + write"),
    "rig": Target(rig_target, (RigError,), ".rig", max_len=1 << 20, needs_rig=True,
                  reads=("runtime/rig", "graph_check", "onnx_reader", "bounded_read"),
                  doc="the rig zip: Rig.load + inspect summary + weights"),
    "rig_manifest": Target(manifest_target, (RigError,), ".json", max_len=1 << 16,
                           needs_rig=True, reads=("runtime/rig", "lock.py"),
                           doc="rig.json with valid checksums: Rig.load + summary + deform"),
    "weight_cache": Target(weight_cache_target, (), ".entry", max_len=1 << 16, needs_rig=True,
                           reads=("weight_cache",),
                           doc="a weight-cache entry: Rig.logits through the disk cache"),
    "control_points": Target(control_points_target, (ControlPointError,), ".json",
                             reads=("control_points",),
                             doc="control-point JSON: load_control_points"),
    "deformation": Target(deformation_target, (ControlPointError,), ".json",
                          reads=("control_points",),
                          doc="deformation JSON: load_deformation + load_frames"),
    "batch": Target(batch_target, (UsageError,), "", max_len=1 << 16, needs_rig=True,
                    reads=("neuralmls/manifest",), doc="batch manifest (YAML/JSON): load_jobs"),
    "diff_obj": _diff("a.obj", ".obj", OBJ_FILES, "OBJ: compiled scanner/writer vs numpy"),
    "diff_ply_ascii": _diff("a.ply", ".ply", PLY_FILES,
                            "ASCII PLY: compiled row scanner/writer vs numpy"),
    "diff_xyz": _diff("a.xyz", ".xyz", XYZ_FILES, ".xyz: compiled scanner/renderer vs numpy"),
}


def check(name, data, ws):
    """Run target ``name`` on ``data``: None when it passed or failed as documented;
    raises Crash (or the unexpected exception itself) otherwise."""
    target = TARGETS[name]
    try:
        target.fn(data, ws)
    except target.accepts as exc:
        text = str(exc)
        if not text.strip() or "\n" in text or "\r" in text:
            raise Crash(f"{type(exc).__name__} message is not one line: {text[:300]!r}") from exc
        if "Traceback" in text:
            raise Crash(f"{type(exc).__name__} message holds a traceback") from exc
    return None
