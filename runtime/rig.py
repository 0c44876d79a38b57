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

Two engines evaluate the network, with the same results up to float32 rounding:
``onnxruntime`` runs the ONNX graph in chunks; ``piecewise`` (see
:mod:`neuralmls.runtime.piecewise`) reads the same graph's parameters and skips the
first hidden layer's provably linear work, ~5-8x faster on large assets. The default
``auto`` uses ``piecewise`` for queries of at least PIECEWISE_MIN_POINTS points when
the graph qualifies (not for Fourier-feature or quantised rigs) and after a one-time
self-check against onnxruntime passes; otherwise onnxruntime.
"""

import math

import numpy as np
import onnxruntime as ort

from .errors import RigError, UsageError
from .rig_format import MLS_MODES, package_digest, points_fingerprint, read_rig

from . import mls
from .graph_check import GraphRejected, check_graph
from .piecewise import NotPiecewise, PiecewiseMLP
from .weight_cache import DEFAULT_CACHE, entry_binding

ORT_SILENT = 4  # onnxruntime's own log lines (coloured, multi-line) never reach stderr
ort.set_default_logger_severity(ORT_SILENT)

DEFAULT_CHUNK = 512  # measured: onnxruntime was fastest on blocks of 512 points in every bench run
INPUTS = ("points", "temperature")
CACHE_MIN_POINTS = 256  # tiny queries (the control points themselves) are not worth a cache entry
ENGINES = ("auto", "onnxruntime", "piecewise")
PIECEWISE_MIN_POINTS = 4096  # below this onnxruntime is as fast (measured)
SELF_CHECK_POINTS = 2048
SELF_CHECK_TOLERANCE = 1e-4  # max |logit difference| relative to max(1, max |logit|)
SPOT_CHECK_ROWS = 64  # rows of a cache entry read from disk recomputed before it is used
SPOT_CHECK_TOLERANCE = 1e-3  # relative, like SELF_CHECK_TOLERANCE (engines differ by ~1e-6)
SPOT_CHECK_QUANTISED = 0.1   # int8 graphs quantise activations per chunk: measured <= 0.009 relative


def softmax(logits, temperature):
    """softmax(logits / temperature) along the last axis, float32, numerically stable."""
    z = np.asarray(logits, dtype=np.float32) * np.float32(1.0 / temperature)
    z -= z.max(axis=1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=1, keepdims=True)
    return z


TEMPERATURE_RANGE = (1e-6, 1e6)  # logits / T stays far inside float32 at both ends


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
    """A verified rig package with an onnxruntime session."""

    def __init__(self, manifest, model_bytes, path=None, threads=0, chunk_size=DEFAULT_CHUNK,
                 cache=DEFAULT_CACHE, engine="auto"):
        self.manifest = manifest
        self.path = str(path) if path is not None else None
        self.model_sha256 = manifest["model"]["sha256"]
        self.sha256 = package_digest(manifest, model_bytes)  # the whole package: manifest + model
        cps = manifest["control_points"]
        self.names = list(cps["names"])
        self.control_points = np.asarray(cps["positions"], dtype=np.float64)
        self.control_points.setflags(write=False)
        self.default_temperature = float(manifest["defaults"]["temperature"])
        self.default_mode = manifest["defaults"]["mode"]
        self.space = manifest.get("space", "asset")
        self.chunk_size = int(chunk_size)
        self.cache = cache if cache is not False else None
        self.threads = int(threads)
        try:  # before onnxruntime sees the graph: only what the exporters write
            self.graph = check_graph(model_bytes, self.k)
        except GraphRejected as exc:
            raise RigError(f"{self.path or '<rig>'}: the model is not a graph this project "
                           f"exports ({exc})") from None
        self._session = self._make_session(model_bytes, threads)
        self._piecewise, self.engine_note = self._make_piecewise(model_bytes, engine)
        self.requested_engine = engine
        self._checked = False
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

    def _make_piecewise(self, model_bytes, engine):
        if engine not in ENGINES:
            raise UsageError(f"unknown engine {engine!r} (one of {', '.join(ENGINES)})")
        if engine == "onnxruntime":
            return None, "onnxruntime (requested)"
        if self._output != "logits":
            if engine == "piecewise":
                raise RigError(f"{self.path or '<rig>'}: the piecewise engine needs a model "
                               "with a 'logits' output")
            return None, "onnxruntime (the model has no logits output)"
        try:
            engine_ = PiecewiseMLP.from_model(model_bytes)
        except NotPiecewise as exc:
            if engine == "piecewise":
                raise RigError(f"{self.path or '<rig>'}: the piecewise engine cannot evaluate "
                               f"this model: {exc}") from None
            return None, f"onnxruntime (piecewise not applicable: {exc})"
        if engine_.k != self.k:
            raise RigError(f"{self.path or '<rig>'}: the model has {engine_.k} outputs but the "
                           f"rig has {self.k} control points")
        return engine_, "piecewise"

    @property
    def engine(self):
        """The engine large queries use now: "piecewise" or "onnxruntime"."""
        return "piecewise" if self._piecewise is not None else "onnxruntime"

    def _self_check(self):
        """Compare the piecewise engine with onnxruntime once, on probe points; disable on mismatch.

        The probes are the control points plus points spread over (and a little beyond)
        the normalised box, cut into small boxes so the sparse path is exercised.
        """
        self._checked = True
        pw = self._piecewise
        rng = np.random.default_rng(0)
        probe = rng.uniform(-1.2, 1.2, (SELF_CHECK_POINTS, 3)) / float(pw.inv_scale) + pw.center
        probe = np.concatenate([self.control_points, probe])
        ref = self._run(probe, 1.0)
        got = pw.logits(probe, threads=1, leaf=128)
        err = float(np.abs(got - ref).max())
        limit = SELF_CHECK_TOLERANCE * max(1.0, float(np.abs(ref).max()))
        if not err <= limit:
            self._piecewise = None
            self.engine_note = (f"onnxruntime (piecewise self-check failed: max |logit "
                                f"difference| {err:.3g} > {limit:.3g})")
            if self.requested_engine == "piecewise":
                raise RigError(f"{self.path or '<rig>'}: {self.engine_note}")

    def _make_session(self, model_bytes, threads):
        where = self.path or "<rig>"
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.intra_op_num_threads = int(threads)
        opts.log_severity_level = ORT_SILENT
        try:
            session = ort.InferenceSession(model_bytes, sess_options=opts,
                                           providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise RigError(f"{where}: the model is not a valid ONNX graph ({first[:200]})") from None
        inputs = {i.name: i for i in session.get_inputs()}
        outputs = {o.name: o for o in session.get_outputs()}
        if set(inputs) != set(INPUTS) or "weights" not in outputs:
            raise RigError(f"{where}: model signature is ({', '.join(inputs)}) -> "
                           f"({', '.join(outputs)}); expected (points, temperature) -> weights")
        shape = inputs["points"].shape
        if len(shape) != 2 or shape[1] != 3 or inputs["points"].type != "tensor(float)":
            raise RigError(f"{where}: model input 'points' is {inputs['points'].type} {shape}, "
                           "expected float32 [N, 3]")
        for name in ("weights", "logits"):
            if name in outputs:
                oshape = outputs[name].shape
                if len(oshape) != 2 or oshape[1] != self.k:
                    raise RigError(f"{where}: model output '{name}' has shape {oshape} but the "
                                   f"rig has {self.k} control points")
        self._output = "logits" if "logits" in outputs else "weights"
        return session

    @property
    def k(self):
        return len(self.names)

    # ------------------------------------------------------------------ weights
    def _run(self, points, temperature):
        """Network output for (n, 3) points, in chunks -> (n, k) float32."""
        n = len(points)
        out = np.empty((n, self.k), dtype=np.float32)
        t = np.array(temperature, dtype=np.float32)
        for lo in range(0, n, self.chunk_size):
            chunk = np.ascontiguousarray(points[lo:lo + self.chunk_size], dtype=np.float32)
            try:
                res = self._session.run([self._output], {"points": chunk, "temperature": t})[0]
            except Exception as exc:  # onnxruntime raises its own exception types
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                raise RigError(f"{self.path or '<rig>'}: the model failed to evaluate "
                               f"({first[:200]})") from None
            out[lo:lo + len(chunk)] = self._checked_output(res, len(chunk))
        return out

    def _checked_output(self, res, n):
        """The network's (n, k) output, or RigError naming what is wrong with it."""
        where = self.path or "<rig>"
        if not isinstance(res, np.ndarray) or res.shape != (n, self.k):
            shape = getattr(res, "shape", type(res).__name__)
            raise RigError(f"{where}: the model returned shape {shape} for {n} points, "
                           f"expected ({n}, {self.k})")
        bad = ~np.isfinite(res).all(axis=1)
        if bad.any():
            raise RigError(f"{where}: the model returned NaN or infinite {self._output} for "
                           f"{int(bad.sum())} of {n} points (first at index {int(np.argmax(bad))})")
        return res

    def logits(self, points, progress=None):
        """Network logits (n, k) float32 for asset-space points (cached).

        Raises RigError for a model without a ``logits`` output.
        """
        return self._logits(check_points(points))[1]

    def _logits(self, pts):
        """(cache key or None, logits) for checked points."""
        if self._output != "logits":
            raise RigError(f"{self.path or '<rig>'}: model has no 'logits' output")
        key = binding = None
        if self.cache is not None and len(pts) >= CACHE_MIN_POINTS:
            key, binding = entry_binding(self.sha256, pts, self.k)
            hit = self.cache.get(key, binding, check=lambda cached: self._spot_check(pts, cached))
            if hit is not None:
                return key, hit
        result = None
        if self._piecewise is not None and (len(pts) >= PIECEWISE_MIN_POINTS
                                            or self.requested_engine == "piecewise"):
            if not self._checked:
                self._self_check()
            if self._piecewise is not None:
                result = self._checked_output(
                    self._piecewise.logits(pts, threads=self.threads or None), len(pts))
        if result is None:
            result = self._run(pts, 1.0)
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
        ref = self._run(pts[rows], 1.0)
        err = float(np.abs(cached[rows] - ref).max())
        quantised = "DynamicQuantizeLinear" in self.graph.ops
        limit = (SPOT_CHECK_QUANTISED if quantised else SPOT_CHECK_TOLERANCE) * max(
            1.0, float(np.abs(ref).max()))
        if not err <= limit:
            return (f"{len(rows)} recomputed rows differ from it by up to {err:.3g} "
                    f"(> {limit:.3g})")
        return None

    def _weights(self, pts, t):
        """Weights for checked points and temperature; may be a read-only shared array.

        The last (points, temperature) result is kept while its logits stay in the cache,
        so re-deforming an asset with new targets skips the softmax too.
        """
        if self._output != "logits":
            return self._run(pts, t)
        key, logits = self._logits(pts)
        memo = self._memo
        if key is not None and memo is not None and memo[0] == key and memo[1] == t \
                and memo[2] is logits:
            return memo[3]
        w = softmax(logits, t)
        if key is not None:
            w.setflags(write=False)
            self._memo = (key, t, logits, w)
        return w

    def weights(self, points, temperature=None):
        """Weights softmax(logits / T) (n, k) float32, rows sum to 1 (a new array).

        points : (n, 3) asset-space positions
        temperature : > 0; None = the rig's default. Low T -> nearly one-hot
            (interpolating), high T -> smooth (approximating).
        """
        t = check_temperature(self.default_temperature if temperature is None else temperature)
        w = self._weights(check_points(points), t)
        return w if w.flags.writeable else w.copy()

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

    def fingerprint_warnings(self, points, label="asset"):
        """Warnings (list of str) when ``points`` do not look like the rig's source asset."""
        src = self.manifest.get("asset") or {}
        if not src.get("points_sha256"):
            return []
        fp = points_fingerprint(points)
        if fp["points_sha256"] == src["points_sha256"]:
            return []
        if fp["vertex_count"] != src.get("vertex_count"):
            why = f"{fp['vertex_count']} points, the rig was trained on {src.get('vertex_count')}"
        else:
            why = "same point count but different positions"
        return [f"{label} does not match the rig's source asset ({why}); deforming anyway"]

    def __repr__(self):
        return (f"Rig({self.path!r}, k={self.k}, T={self.default_temperature:g}, "
                f"mode={self.default_mode!r})")
