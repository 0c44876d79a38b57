"""Rig: a loaded rig package - the ONNX weighting model plus its control points.

Load once, evaluate many times::

    rig = Rig.load("chair.rig")
    w = rig.weights(points, temperature=0.5)        # (n, k) float32, rows sum to 1
    out = rig.deform(points, {"front_right_leg": (0.2, -0.6, 0.2)}, mode="rigid")

Weights are evaluated in bounded memory for any n and the network's logits are
cached per (rig digest, rest points), so re-deforming the same asset with new targets or
a new temperature skips the network entirely; an entry read from disk is spot-checked
against the network first (:mod:`neuralmls.runtime.weight_cache`).

Before onnxruntime sees the model, :mod:`neuralmls.runtime.graph_check` accepts only the
graphs the exporters write; every network output is checked for shape (n, k) and
finiteness. Failures are :class:`RigError`.

The network is evaluated by the rig's weight engines (:mod:`neuralmls.runtime.engines`):
``onnxruntime`` runs the ONNX graph; ``piecewise`` reads the same graph's parameters and
skips provably linear work, ~5-8x faster on large assets. ``auto`` (the default) prefers
piecewise for queries of at least PIECEWISE_MIN_POINTS points when the graph qualifies
(not Fourier-feature or quantised rigs) and a one-time self-check against onnxruntime
passes, and measures both engines on the first large query; otherwise onnxruntime.
"""

import math

import numpy as np

from .errors import RigError, UsageError
from .rig_format import (MLS_MODES, TEMPERATURE_RANGE, manifest_lock, manifest_lock_radius,
                         package_digest, points_fingerprint, read_rig, validate_manifest)

from . import mls
from .engines import DEFAULT_CHUNK, ENGINES, PIECEWISE_MIN_POINTS, WeightEngines  # noqa: F401
from .graph_check import GraphRejected, check_graph
from .lock import BlendLock, SingularLock
from .signature import OUTPUT_LOGITS
from .weight_cache import DEFAULT_CACHE, entry_binding

CACHE_MIN_POINTS = 256  # tiny queries (the control points themselves) are not worth a cache entry
SPOT_CHECK_ROWS = 64  # rows of a cache entry read from disk recomputed before it is used
SPOT_CHECK_TOLERANCE = 1e-3  # relative, like SELF_CHECK_TOLERANCE (engines differ by ~1e-6)
SPOT_CHECK_QUANTISED = 0.1   # int8 graphs quantise activations per chunk: measured <= 0.009 relative


def softmax(logits, temperature, lock=None):
    """softmax(logits / temperature) along the last axis, float32, numerically stable.

    lock : None, or the singular lock's terms for these rows
        (:func:`neuralmls.runtime.lock.lock_terms`), added after the division
    """
    z = np.asarray(logits, dtype=np.float32) * np.float32(1.0 / temperature)
    if lock is not None:
        rows, cols, values, exact_rows, exact_cols = lock
        z[rows, cols] += values  # each (row, control point) pair once
    z -= z.max(axis=1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=1, keepdims=True)
    if lock is not None and len(exact_rows):
        z[exact_rows] = 0.0
        z[exact_rows, exact_cols] = 1.0
    return z


def check_temperature(temperature):
    """The temperature as a float, or UsageError outside TEMPERATURE_RANGE (the one place
    every verb, the batch manifest and the Python API check it)."""
    lo, hi = TEMPERATURE_RANGE
    try:
        t = float(temperature)
    except (TypeError, ValueError, OverflowError):
        raise UsageError(f"temperature must be a number, got {temperature!r}") from None
    if isinstance(temperature, bool) or not math.isfinite(t) or not lo <= t <= hi:
        raise UsageError(f"temperature must be a number in [{lo:g}, {hi:g}], got {temperature}")
    return t


def check_points(points, what="points"):
    """(n, 3) finite float array or UsageError."""
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise UsageError(f"{what} must be an (n, 3) array of numbers") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise UsageError(f"{what} must have shape (n, 3), got {pts.shape}")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise UsageError(f"{what}: {int(bad.sum())} point(s) are NaN or infinite "
                         f"(first at index {int(np.argmax(bad))})")
    return pts


class Rig:
    """A verified rig package and its weight engines (``rig.engines``)."""

    def __init__(self, manifest, model_bytes, path=None, threads=0, chunk_size=DEFAULT_CHUNK,
                 cache=DEFAULT_CACHE, engine="auto"):
        self.path = str(path) if path is not None else None
        validate_manifest(manifest, self.path or "<rig>")  # (read_rig did; a caller's dict too)
        self.manifest = manifest
        self.model_sha256 = manifest["model"]["sha256"]
        self.sha256 = package_digest(manifest, model_bytes)  # the whole package: manifest + model
        cps = manifest["control_points"]
        self.names = list(cps["names"])
        self.control_points = np.asarray(cps["positions"], dtype=np.float64)
        self.control_points.setflags(write=False)
        self.default_temperature = float(manifest["defaults"]["temperature"])
        self.default_mode = manifest["defaults"]["mode"]
        # (k,) lock radii (:mod:`neuralmls.runtime.lock`), None: no lock
        singular = manifest_lock_radius(manifest, self.path or "<rig>")
        blend = manifest_lock(manifest, self.path or "<rig>")
        self.lock_radius = singular if blend is None else blend[1]
        self.space = manifest.get("space", "asset")
        self.cache = cache if cache is not False else None
        self.threads = int(threads)
        try:  # before onnxruntime sees the graph: only what the exporters write
            self.graph = check_graph(model_bytes, self.k)
        except GraphRejected as exc:
            raise RigError(f"{self.path or '<rig>'}: the model is not a graph this project "
                           f"exports ({exc})") from None
        self.engines = WeightEngines(model_bytes, self.k, engine, self.path or "<rig>",
                                     threads, chunk_size, anchors=self.control_points)
        self.requested_engine = engine
        self.weight_lock = self._make_lock(singular, blend)
        self._memo = None  # (cache key, temperature, logits, weights) of the last query

    @classmethod
    def load(cls, path, threads=0, chunk_size=DEFAULT_CHUNK, cache=DEFAULT_CACHE, engine="auto",
             expect_sha256=None):
        """Read, verify (package layout and digest, format version, graph) and load a rig.

        threads : threads for the network and the MLS solver (0 = one per core)
        cache : a WeightCache, or None/False to disable caching
        engine : "auto" (default), "onnxruntime" or "piecewise" (see the module docstring)
        expect_sha256 : a digest the caller trusts (the rig's digest shown by ``inspect``,
            or the sha256 of the .rig file); RigError unless the rig matches it
        """
        manifest, model_bytes = read_rig(path, expect_sha256=expect_sha256)
        return cls(manifest, model_bytes, path=path, threads=threads, chunk_size=chunk_size,
                   cache=cache, engine=engine)

    @property
    def engine(self):
        """The engine large queries use now: "piecewise" or "onnxruntime"."""
        return self.engines.order[0].name

    @property
    def engine_note(self):
        """Which engine large queries use, and why (str)."""
        return self.engines.note

    def engine_named(self, name):
        """The weight engine ``name`` ("onnxruntime" or "piecewise") if this rig uses it,
        else None; its ``logits(points)`` evaluates the network directly (no cache)."""
        return self.engines.named(name)

    @property
    def _output(self):
        return self.engines.reference.output

    @property
    def k(self):
        return len(self.names)

    # ------------------------------------------------------------------ weights
    def logits(self, points, engine=None):
        """Network logits (n, k) float32 for points in the rig's space.

        engine : None = the rig's engines (cached, see the module docstring); a name
            ("onnxruntime", "piecewise") = that engine, evaluated now, uncached (UsageError
            when this rig does not use it)
        Raises RigError for a model without a ``logits`` output.
        """
        pts = check_points(points)
        if engine is None:
            return self._logits(pts)[1]
        named = self.engines.named(engine)
        if named is None:
            raise UsageError(f"{self.path or '<rig>'}: the {engine!r} engine is not in use for "
                             f"this rig (engines: {', '.join(self.engines.names)}; "
                             f"{self.engine_note})")
        return named.logits(pts)

    def _logits(self, pts):
        """(cache key or None, logits) for checked points."""
        if self._output != OUTPUT_LOGITS:
            raise RigError(f"{self.path or '<rig>'}: model has no '{OUTPUT_LOGITS}' output")
        key = binding = None
        if self.cache is not None and len(pts) >= CACHE_MIN_POINTS:
            key, binding = entry_binding(self.sha256, pts, self.k)
            hit = self.cache.get(key, binding, check=lambda cached: self._spot_check(pts, cached))
            if hit is not None:
                return key, hit
        result = self.engines.logits(pts)
        if key is not None:
            result = self.cache.put(key, result, binding)
        return key, result

    def _spot_check(self, pts, cached):
        """None if SPOT_CHECK_ROWS random rows of ``cached`` (n, k) logits read from disk
        equal the network's on those points; otherwise the reason (str).

        The rows are drawn afresh on every use, so an entry that is wrong anywhere in a
        share f of its rows fails with probability 1 - (1 - f)^SPOT_CHECK_ROWS.
        """
        rows = np.sort(np.random.default_rng().choice(len(pts), min(SPOT_CHECK_ROWS, len(pts)),
                                                      replace=False))
        ref = self.engines.reference.logits(pts[rows])
        err = float(np.abs(cached[rows] - ref).max())
        quantised = "DynamicQuantizeLinear" in self.graph.ops
        limit = (SPOT_CHECK_QUANTISED if quantised else SPOT_CHECK_TOLERANCE) * max(
            1.0, float(np.abs(ref).max()))
        if not err <= limit:
            return (f"{len(rows)} recomputed rows differ from it by up to {err:.3g} "
                    f"(> {limit:.3g})")
        return None

    def _make_lock(self, singular, blend):
        """The rig's lock object (:mod:`neuralmls.runtime.lock`), or None."""
        if blend is not None:
            if self._output != OUTPUT_LOGITS:
                raise RigError(f"{self.path or '<rig>'}: a blend lock needs the model's "
                               f"'{OUTPUT_LOGITS}' output")
            anchors = self.engines.reference.logits(self.control_points)
            return BlendLock(self.control_points, blend[1], anchors, self.default_temperature)
        if singular is not None:
            return SingularLock(self.control_points, singular)
        return None

    @property
    def anchor_logits(self):
        """(k, k) float64 logits at the control points (the blend lock's L), or None."""
        lock = self.weight_lock
        return lock.anchor_logits if isinstance(lock, BlendLock) else None

    def weights_from_logits(self, points, logits, temperature):
        """The rig's weights (n, k) float32 from its network's ``logits`` (n, k) at
        ``points`` (n, 3): softmax(logits / T) with the rig's lock, if any. The one place
        the lock is applied (every engine, the cache, the add-on's binding go through it)."""
        if self.weight_lock is None:
            return softmax(logits, temperature)
        return self.weight_lock.weights(points, logits, temperature, softmax)

    def _weights(self, pts, t):
        """Weights for checked points and temperature; may be a read-only shared array.

        The last (points, temperature) result is kept while its logits stay in the cache,
        so re-deforming an asset with new targets skips the softmax too.
        """
        if self._output != OUTPUT_LOGITS:
            w = self.engines.reference.run(pts, t)
            if self.weight_lock is None:
                return w
            with np.errstate(divide="ignore"):  # only singular locks here (a blend needs logits)
                return self.weights_from_logits(pts, np.log(w), 1.0)  # same as (logits, t)
        key, logits = self._logits(pts)
        memo = self._memo
        if key is not None and memo is not None and memo[0] == key and memo[1] == t \
                and memo[2] is logits:
            return memo[3]
        w = self.weights_from_logits(pts, logits, t)
        if key is not None:
            w.setflags(write=False)
            self._memo = (key, t, logits, w)
        return w

    def weights(self, points, temperature=None, shared=False):
        """Weights softmax(logits / T) with the rig's lock (n, k) float32, rows sum to 1 (a new array,
        unless ``shared``).

        points : (n, 3) asset-space positions
        temperature : > 0; None = the rig's default. Low T -> nearly one-hot
            (interpolating), high T -> smooth (approximating).
        shared : True: the rig's own read-only array where it keeps one for re-deforming
            (no copy: a large asset's weights then exist once)
        """
        t = check_temperature(self.default_temperature if temperature is None else temperature)
        w = self._weights(check_points(points), t)
        return w if w.flags.writeable or shared else w.copy()

    # ------------------------------------------------------------------ deformation
    def targets(self, targets):
        """Normalise targets to a (k, 3) array in control-point order.

        targets : (k, 3) array, or {name: (x, y, z)} (unnamed control points stay put)
        """
        if isinstance(targets, dict):
            out = self.control_points.copy()
            index = {n: i for i, n in enumerate(self.names)}
            unknown = sorted(set(targets) - set(index))
            if unknown:
                raise UsageError(f"unknown control point(s) {', '.join(map(repr, unknown))} "
                                 f"(the rig has: {', '.join(self.names)})")
            for name, value in targets.items():
                out[index[name]] = value
            return check_points(out, "targets")
        arr = check_points(targets, "targets")
        if arr.shape != (self.k, 3):
            raise UsageError(f"targets must be ({self.k}, 3) for this rig, got {arr.shape}")
        return arr

    def deform(self, points, targets, temperature=None, mode=None, return_transforms=False):
        """Deform asset-space points so the control points move to ``targets``.

        points : (n, 3); targets : (k, 3) or {name: xyz}
        mode : "rigid" (default from the rig), "similarity" or "affine"
        return_transforms : also return the per-point linear maps (n, 3, 3)
        returns : (n, 3) float64 [, (n, 3, 3)]
        """
        mode = self.default_mode if mode is None else mode
        if mode not in MLS_MODES:
            raise UsageError(f"unknown mode {mode!r} (one of {', '.join(MLS_MODES)})")
        pts = check_points(points)
        q = self.targets(targets)
        t = check_temperature(self.default_temperature if temperature is None else temperature)
        w = self._weights(pts, t)
        return mls.deform(pts, w, self.control_points, q, mode=mode,
                          return_transforms=return_transforms, threads=self.threads or None)

    def deform_mesh(self, mesh, targets, temperature=None, mode=None):
        """A deformed copy of ``mesh`` (a ``trimesh.Trimesh``): its vertices moved so the
        control points reach ``targets``, its vertex normals refitted to the deformed faces
        as an OBJ's ``vn`` are (turned by the linear maps where the refit is undefined);
        faces, visuals and metadata as they were. Needs trimesh."""
        from .formats.base import check_asset_points
        from .normals import fitted_mesh_normals
        mode = self.default_mode if mode is None else mode
        if mode not in MLS_MODES:
            raise UsageError(f"unknown mode {mode!r} (one of {', '.join(MLS_MODES)})")
        pts = check_asset_points(mesh.vertices, "mesh")
        faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        q = self.targets(targets)
        t = check_temperature(self.default_temperature if temperature is None else temperature)
        w = self.weights(pts, t, shared=True)
        threads = self.threads or None
        moved = mls.deform(pts, w, self.control_points, q, mode=mode, threads=threads)
        maps = mls.PointMaps(pts, w, self.control_points, q, mode=mode, threads=threads)
        rest = np.asarray(mesh.vertex_normals, dtype=np.float64)
        normals = fitted_mesh_normals(  # vertex normals: one group per vertex
            rest, np.arange(len(rest)), faces.ravel(), np.full(len(faces), 3), faces.ravel(),
            pts, moved, lambda rows: mls.transform_normals(rest[rows], maps(rows)))
        out = mesh.copy()
        out.vertices = moved
        out.vertex_normals = normals
        return out

    def source_mismatch(self, points):
        """Why ``points`` (n, 3) are not the rig's source asset (its fingerprint), in a few
        words, or None when they are (or the rig records no fingerprint)."""
        src = self.manifest.get("asset") or {}
        if not src.get("points_sha256"):
            return None
        fp = points_fingerprint(points)
        if fp["points_sha256"] == src["points_sha256"]:
            return None
        if fp["vertex_count"] != src.get("vertex_count"):
            return f"{fp['vertex_count']} points, the rig was trained on {src.get('vertex_count')}"
        return "same point count but different positions"

    def fingerprint_warnings(self, points, label="asset"):
        """Warnings (list of str) when ``points`` do not look like the rig's source asset."""
        why = self.source_mismatch(points)
        if why is None:
            return []
        return [f"{label} does not match the rig's source asset ({why}); deforming anyway"]

    def __repr__(self):
        return (f"Rig({self.path!r}, k={self.k}, T={self.default_temperature:g}, "
                f"mode={self.default_mode!r})")
