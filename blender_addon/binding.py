"""A rig bound to one mesh: rest points, cached logits, the per-update MLS.

No bpy here: this module is the add-on's numeric core, usable (and tested) from any
Python that has the runtime.

Spaces: the rig's space is the mesh's own (object-local) coordinates; the object's
transform maps it to the world, so the rig moves with the object.
"""

import time

import numpy as np

PROBE_POINTS = 4096  # the timing probe at bind: this many rest points per engine
PROBE_MIN_POINTS = 8192  # below this, onnxruntime is used without probing (probing costs more)


def _probe_points(rest):
    """A dense patch (m, 3) of the rest points for the engine timing probe.

    The PROBE_POINTS points nearest to a middle vertex: the piecewise engine's cost
    depends on how densely points fill its boxes, so the probe keeps the mesh's own
    density (a strided subset would be sparser and mislead the choice).
    """
    centre = rest[len(rest) // 2]
    d = np.einsum("ij,ij->i", rest - centre, rest - centre)
    near = np.argpartition(d, PROBE_POINTS - 1)[:PROBE_POINTS]
    return np.ascontiguousarray(rest[np.sort(near)])


def choose_engine(rig_path, rest):
    """Load the rig with the engine that is faster on *this* numpy, measured.

    Under Blender's numpy 1.26 the piecewise engine's many small float32 products are
    slow, so which engine wins is measured here rather than assumed: both evaluate the
    same probe of rest points and the faster one is kept.

    rest : (n, 3) float64 rest points in the rig's space
    returns : (Rig, note, timings) -- note says which engine runs and why; timings maps
        engine name -> probe seconds (empty when nothing was probed)
    """
    from neuralmls.runtime.errors import RigError
    from neuralmls.runtime import Rig

    ort_rig = Rig.load(rig_path, engine="onnxruntime", cache=False)
    if len(rest) < PROBE_MIN_POINTS:
        return ort_rig, f"onnxruntime ({len(rest)} points: too few to probe)", {}
    try:
        pw_rig = Rig.load(rig_path, engine="piecewise", cache=False)
        probe = _probe_points(rest)
        pw_rig.logits(probe[:256])  # runs the one-time self-check against onnxruntime
    except RigError as exc:
        return ort_rig, f"onnxruntime (piecewise not usable: {exc})", {}
    timings = {}
    for name, rig in (("onnxruntime", ort_rig), ("piecewise", pw_rig)):
        t0 = time.perf_counter()
        rig.logits(probe)
        timings[name] = time.perf_counter() - t0
    best = min(timings, key=timings.get)
    note = (f"{best} (probe of {len(probe)} points: onnxruntime "
            f"{timings['onnxruntime'] * 1e3:.0f} ms, piecewise {timings['piecewise'] * 1e3:.0f} ms)")
    return (pw_rig if best == "piecewise" else ort_rig), note, timings


class Binding:
    """Runtime state of one bound mesh: weights computed once, MLS per update.

    rig : a loaded :class:`neuralmls.runtime.Rig`
    rest : (n, 3) float64 rest points in the rig's space
    """

    def __init__(self, rig, rest, engine_note="", engine_timings=None):
        from neuralmls.runtime import softmax  # noqa: F401  (fail early if the runtime is absent)

        self.rig = rig
        self.rest = np.ascontiguousarray(rest, dtype=np.float64)
        self.engine_note = engine_note
        self.engine_timings = dict(engine_timings or {})  # engine -> probe seconds
        t0 = time.perf_counter()
        self.logits = rig.logits(self.rest)  # (n, k) float32, kept for the binding's life
        self.logits_seconds = time.perf_counter() - t0
        self._weights = {}  # temperature -> (n, k) float32
        self.last_key = None

    @classmethod
    def bind(cls, rig_path, rest):
        """Load the rig (engine chosen by measurement) and compute the logits once."""
        rig, note, timings = choose_engine(rig_path, rest)
        return cls(rig, rest, note, timings)

    def weights(self, temperature):
        """(n, k) float32 softmax(logits / T); a temperature change costs a softmax only."""
        from neuralmls.runtime import softmax
        from neuralmls.runtime.rig import check_temperature

        t = check_temperature(temperature)
        w = self._weights.get(t)
        if w is None:
            self._weights.clear()  # keep one temperature: (n, k) floats each
            w = self._weights[t] = softmax(self.logits, t)
        return w

    def deform(self, targets, temperature, mode):
        """Deformed points (n, 3) float64 for targets (k, 3) in control-point order."""
        from neuralmls.runtime import mls

        q = self.rig.targets(targets)
        return mls.deform(self.rest, self.weights(temperature), self.rig.control_points, q,
                          mode=mode)

    def update_key(self, targets, temperature, mode):
        """A key that changes whenever the deformation would."""
        return (np.asarray(targets, dtype=np.float64).tobytes(), float(temperature), mode)
