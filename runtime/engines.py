"""Weight engines: what evaluates a rig's network, behind one small interface.

Each engine answers ``logits(points) -> (n, k) float32``, the graph's ``logits`` output
(:mod:`neuralmls.runtime.signature`), with the same values up to float32 rounding:

- ``onnxruntime`` (:class:`OnnxRuntimeEngine`) runs the ONNX graph in chunks; it runs
  every graph the exporters write and is the reference the others are checked against;
- ``piecewise`` (:class:`PiecewiseEngine`, :mod:`neuralmls.runtime.piecewise`) reads the
  same graph's parameters and skips the work that is provably linear.

Like onnxruntime's execution providers, a rig holds them as an ordered list with fallback
(:class:`WeightEngines`): the first engine that takes a query answers it. Piecewise takes
queries of at least PIECEWISE_MIN_POINTS points (any query when it was requested), after
a one-time self-check against onnxruntime on probe points; a failed check drops it from
the list. With ``auto``, the first query of at least MEASURE_MIN_POINTS points is
measured once: both engines on a dense patch of that query's own points, piecewise with
each box size of LEAF_CANDIDATES; the faster engine goes first and piecewise keeps the
best box size. Which engine wins depends on the numpy/BLAS build in the process (under
Blender's numpy 1.26 small float32 products are several times slower than under numpy
2), so it is measured, not assumed. onnxruntime is imported when its first session is made.
"""

import time

import numpy as np

from .compiled import wait_for_background
from .errors import RigError, UsageError
from .piecewise import NotPiecewise, PiecewiseMLP
from .signature import (INPUT_NAMES, INPUT_POINTS, INPUT_TEMPERATURE, OUTPUT_LOGITS,
                        OUTPUT_WEIGHTS)

ENGINES = ("auto", "onnxruntime", "piecewise")
DEFAULT_CHUNK = 512  # measured: onnxruntime was fastest on blocks of 512 points in every bench run
PIECEWISE_MIN_POINTS = 4096  # below this onnxruntime is as fast (measured)
MEASURE_MIN_POINTS = 32768  # auto measures both engines on queries this big (the probe is < ~10 %)
PROBE_POINTS = 2048  # points of the dense patch the engines are timed on
LEAF_CANDIDATES = (256, 512, 1024, 2048)  # piecewise box sizes tried (dense inputs like big)
MEASURE_ROUNDS = 2  # each candidate timed this many times (interleaved), the best kept
SELF_CHECK_POINTS = 512  # plus the control points; a misread parameter shows on every point
SELF_CHECK_TOLERANCE = 1e-4  # max |logit difference| relative to max(1, max |logit|)
ORT_SILENT = 4  # onnxruntime's own log lines (coloured, multi-line) never reach stderr

_ort = None


def onnxruntime():
    """The onnxruntime module, imported (and silenced) on first use."""
    global _ort
    if _ort is None:
        import onnxruntime as ort
        ort.set_default_logger_severity(ORT_SILENT)
        _ort = ort
    return _ort


def checked_output(res, n, k, what, where):
    """An engine's (n, k) result, or RigError naming what is wrong with it."""
    if not isinstance(res, np.ndarray) or res.shape != (n, k):
        shape = getattr(res, "shape", type(res).__name__)
        raise RigError(f"{where}: the model returned shape {shape} for {n} points, "
                       f"expected ({n}, {k})")
    bad = ~np.isfinite(res).all(axis=1)
    if bad.any():
        raise RigError(f"{where}: the model returned NaN or infinite {what} for "
                       f"{int(bad.sum())} of {n} points (first at index {int(np.argmax(bad))})")
    return res


def dense_patch(points, m=PROBE_POINTS):
    """The m points (m, 3) nearest to a middle point of ``points`` (n, 3), in input order.

    The piecewise engine's cost depends on how densely points fill its boxes: a patch
    keeps the query's own density where a strided subset would be sparser.
    """
    pts = np.asarray(points)
    if len(pts) <= m:
        return pts
    d = pts - pts[len(pts) // 2]
    near = np.argpartition(np.einsum("ij,ij->i", d, d), m - 1)[:m]
    return np.ascontiguousarray(pts[np.sort(near)])


def _seconds(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


class OnnxRuntimeEngine:
    """The ONNX graph in an onnxruntime session, run in chunks of ``chunk_size`` points.

    output : the graph output it reads, "logits" (when the graph has it) or "weights"
    """

    name = "onnxruntime"

    def __init__(self, model_bytes, k, where="<rig>", threads=0, chunk_size=DEFAULT_CHUNK):
        ort = onnxruntime()
        self.k, self.where, self.chunk_size = int(k), where, int(chunk_size)
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.intra_op_num_threads = int(threads)
        opts.log_severity_level = ORT_SILENT
        try:
            self.session = ort.InferenceSession(model_bytes, sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise RigError(f"{where}: the model is not a valid ONNX graph ({first[:200]})") from None
        self.output = self._check_signature()

    def _check_signature(self):
        where = self.where
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if set(inputs) != set(INPUT_NAMES) or OUTPUT_WEIGHTS not in outputs:
            raise RigError(f"{where}: model signature is ({', '.join(inputs)}) -> "
                           f"({', '.join(outputs)}); expected ({', '.join(INPUT_NAMES)}) -> "
                           f"{OUTPUT_WEIGHTS}")
        points = inputs[INPUT_POINTS]
        if len(points.shape) != 2 or points.shape[1] != 3 or points.type != "tensor(float)":
            raise RigError(f"{where}: model input '{INPUT_POINTS}' is {points.type} "
                           f"{points.shape}, expected float32 [N, 3]")
        for name in (OUTPUT_WEIGHTS, OUTPUT_LOGITS):
            if name in outputs:
                oshape = outputs[name].shape
                if len(oshape) != 2 or oshape[1] != self.k:
                    raise RigError(f"{where}: model output '{name}' has shape {oshape} but the "
                                   f"rig has {self.k} control points")
        return OUTPUT_LOGITS if OUTPUT_LOGITS in outputs else OUTPUT_WEIGHTS

    def run(self, points, temperature=1.0):
        """The graph's output (``self.output``) for (n, 3) points -> (n, k) float32."""
        n = len(points)
        out = np.empty((n, self.k), dtype=np.float32)
        t = np.array(temperature, dtype=np.float32)
        for lo in range(0, n, self.chunk_size):
            chunk = np.ascontiguousarray(points[lo:lo + self.chunk_size], dtype=np.float32)
            try:
                res = self.session.run([self.output], {INPUT_POINTS: chunk,
                                                       INPUT_TEMPERATURE: t})[0]
            except Exception as exc:  # onnxruntime raises its own exception types
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                raise RigError(f"{self.where}: the model failed to evaluate "
                               f"({first[:200]})") from None
            out[lo:lo + len(chunk)] = checked_output(res, len(chunk), self.k, self.output,
                                                     self.where)
        return out

    def logits(self, points):
        """(n, 3) points -> (n, k) float32 logits; RigError for a graph without them."""
        if self.output != OUTPUT_LOGITS:
            raise RigError(f"{self.where}: model has no '{OUTPUT_LOGITS}' output")
        return self.run(points, 1.0)


class PiecewiseEngine:
    """The graph's ReLU MLP evaluated box by box (:class:`PiecewiseMLP`, ``self.mlp``)."""

    name = "piecewise"

    def __init__(self, mlp, where="<rig>", threads=0):
        self.mlp, self.k, self.where, self.threads = mlp, mlp.k, where, int(threads)

    @classmethod
    def from_model(cls, model_bytes, where="<rig>", threads=0):
        """Raises NotPiecewise when the graph is not a plain ReLU MLP on the point."""
        return cls(PiecewiseMLP.from_model(model_bytes), where, threads)

    def logits(self, points, leaf=None):
        """(n, 3) points -> (n, k) float32 logits; leaf : points per box (None: the engine's)."""
        res = self.mlp.logits(points, threads=self.threads or None, leaf=leaf)
        return checked_output(res, len(points), self.k, OUTPUT_LOGITS, self.where)


class WeightEngines:
    """A rig's engines in order of preference, with fallback (see the module docstring).

    requested : "auto", "onnxruntime" or "piecewise"
    anchors : optional (m, 3) points the self-check always includes (the control points)
    order : the engines in use, first preferred; ``reference`` (onnxruntime) is always one
    note : which engine large queries use, and why
    measured : {engine name: points/s on the probe, "leaf": box size} once measured
    last : the name of the engine that answered the last query
    """

    def __init__(self, model_bytes, k, requested="auto", where="<rig>", threads=0,
                 chunk_size=DEFAULT_CHUNK, anchors=None):
        if requested not in ENGINES:
            raise UsageError(f"unknown engine {requested!r} (one of {', '.join(ENGINES)})")
        self.requested, self.where, self.k = requested, where, int(k)
        self.anchors = None if anchors is None else np.asarray(anchors, dtype=np.float64)
        self.reference = OnnxRuntimeEngine(model_bytes, k, where, threads, chunk_size)
        self.order = [self.reference]
        self.verified = False
        self.measured = None
        self.last = None  # the name of the engine that answered the last query
        piecewise, self.note = self._piecewise(model_bytes, threads)
        if piecewise is not None:
            self.order.insert(0, piecewise)

    def _piecewise(self, model_bytes, threads):
        requested, where = self.requested, self.where
        if requested == "onnxruntime":
            return None, "onnxruntime (requested)"
        if self.reference.output != OUTPUT_LOGITS:
            if requested == "piecewise":
                raise RigError(f"{where}: the piecewise engine needs a model with a "
                               f"'{OUTPUT_LOGITS}' output")
            return None, f"onnxruntime (the model has no {OUTPUT_LOGITS} output)"
        try:
            engine = PiecewiseEngine.from_model(model_bytes, where, threads)
        except NotPiecewise as exc:
            if requested == "piecewise":
                raise RigError(f"{where}: the piecewise engine cannot evaluate this model: "
                               f"{exc}") from None
            return None, f"onnxruntime (piecewise not applicable: {exc})"
        if engine.k != self.k:
            raise RigError(f"{where}: the model has {engine.k} outputs but the rig has "
                           f"{self.k} control points")
        return engine, "piecewise"

    @property
    def names(self):
        return tuple(e.name for e in self.order)

    def named(self, name):
        """The engine called ``name`` if it is in use, else None."""
        return next((e for e in self.order if e.name == name), None)

    def choose(self, points):
        """The engine that answers a query of these (n, 3) points (checks and measures
        on first use, as the module docstring says)."""
        piecewise = self.named("piecewise")
        if piecewise is None or (self.requested != "piecewise" and len(points) < PIECEWISE_MIN_POINTS):
            return self.reference
        if not self.verified:
            self.self_check()
            if self.named("piecewise") is None:
                return self.reference
        if self.requested == "auto" and self.measured is None and len(points) >= MEASURE_MIN_POINTS:
            self.measure(points)
        return self.order[0]

    def logits(self, points):
        """(n, 3) float points -> (n, k) float32 logits from the chosen engine."""
        engine = self.choose(points)
        self.last = engine.name
        return engine.logits(points)

    def self_check(self):
        """Compare piecewise with onnxruntime once, on probe points; drop it on mismatch.

        The probes are the anchors plus points spread over (and a little beyond) the
        normalised box, cut into small boxes so the sparse path is exercised.
        """
        self.verified = True
        pw = self.named("piecewise")
        mlp = pw.mlp
        rng = np.random.default_rng(0)
        probe = rng.uniform(-1.2, 1.2, (SELF_CHECK_POINTS, 3)) / float(mlp.inv_scale) + mlp.center
        if self.anchors is not None:
            probe = np.concatenate([self.anchors, probe])
        ref = self.reference.logits(probe)
        got = checked_output(mlp.logits(probe, threads=1, leaf=128), len(probe), self.k,
                             OUTPUT_LOGITS, self.where)
        err = float(np.abs(got - ref).max())
        limit = SELF_CHECK_TOLERANCE * max(1.0, float(np.abs(ref).max()))
        if not err <= limit:
            self.order.remove(pw)
            self.note = (f"onnxruntime (piecewise self-check failed: max |logit "
                         f"difference| {err:.3g} > {limit:.3g})")
            if self.requested == "piecewise":
                raise RigError(f"{self.where}: {self.note}")

    def measure(self, points):
        """Time both engines on a dense patch of ``points``; the faster goes first.

        Piecewise is timed with each box size of LEAF_CANDIDATES and keeps the best.
        returns : self.measured
        """
        wait_for_background()  # a kernel still loading would skew the timings
        pw = self.named("piecewise")
        patch = dense_patch(points)
        m = len(patch)
        ort_points = patch[:max(1, m // 4)]  # its cost per point does not depend on the points
        ort_s = min(_seconds(lambda: self.reference.logits(ort_points)) for _ in range(MEASURE_ROUNDS))
        ort_rate = len(ort_points) / max(ort_s, 1e-9)
        pw.logits(patch[:64])  # first-call costs out of the timings
        by_leaf = dict.fromkeys(LEAF_CANDIDATES, float("inf"))
        for _ in range(MEASURE_ROUNDS):  # interleaved rounds, best of each: robust to load
            for leaf in LEAF_CANDIDATES:
                by_leaf[leaf] = min(by_leaf[leaf], _seconds(lambda leaf=leaf: pw.logits(patch, leaf=leaf)))
        leaf = min(by_leaf, key=by_leaf.get)
        pw.mlp.leaf = leaf
        pw_rate = m / max(by_leaf[leaf], 1e-9)
        self.measured = {"onnxruntime": ort_rate, "piecewise": pw_rate, "leaf": leaf,
                         "probe_points": m}
        fast = "piecewise" if pw_rate >= ort_rate else "onnxruntime"
        self.order.sort(key=lambda e: e.name != fast)
        self.note = (f"{fast} (measured on {m} points: piecewise {pw_rate:,.0f} points/s "
                     f"with boxes of {leaf}, onnxruntime {ort_rate:,.0f} points/s)")
        return self.measured
