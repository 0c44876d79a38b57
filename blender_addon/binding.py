"""A rig bound to points: rest points, logits computed once, the per-update MLS.

No bpy here: this module is the add-on's numeric core, usable (and tested) from any
Python that has the runtime.

Spaces: a rig trained on one asset has space "asset": its space is the mesh's own
(object-local) coordinates, and the object's transform maps it to the world. A rig trained
on a USD stage has space "world": its points are the stage's world-space points of several
meshes; each bound object maps its local coordinates into the rig's space by one 4×4
matrix (its world matrix, then the inverse of the axis/unit conversion Blender's USD import
applied, see :func:`stage_conversion`).
"""

import itertools
import time

import numpy as np

BOUNDS_TOLERANCE = 1e-3  # of the bounding-box diagonal: bounds that agree up to float rounding


class Binding:
    """Runtime state of one bound rig: weights computed once, MLS per update.

    rig : a loaded :class:`neuralmls.runtime.Rig` (engine "auto": chosen by measurement on
        this process's numpy for large meshes, see :mod:`neuralmls.runtime.engines`)
    rest : (n, 3) float64 rest points in the rig's space
    """

    def __init__(self, rig, rest):
        self.rig = rig
        self.rest = np.ascontiguousarray(rest, dtype=np.float64)
        t0 = time.perf_counter()
        self.logits = rig.logits(self.rest)  # (n, k) float32, kept for the binding's life
        self.logits_seconds = time.perf_counter() - t0
        self.engine_timings = dict(rig.engines.measured or {})  # points/s by engine
        self.engine_note = (rig.engine_note if self.engine_timings else
                            f"{rig.engines.last} (for {len(self.rest)} points; large queries: "
                            f"{rig.engine_note})")
        self._weights = None  # (temperature, (n, k) float32 weights)
        self._prepared = None  # ((temperature, mode), PreparedMLS)
        self._out = np.empty((len(self.rest), 3))
        self.last_key = None

    @classmethod
    def bind(cls, rig_path, rest):
        """Load the rig and compute the logits of ``rest`` once."""
        from neuralmls.runtime import Rig

        return cls(Rig.load(rig_path, cache=False), rest)

    def weights(self, temperature):
        """(n, k) float32 rig weights (softmax(logits / T) with the rig's lock); a
        temperature change costs a softmax only."""
        from neuralmls.runtime.rig import check_temperature

        t = check_temperature(temperature)
        if self._weights is None or self._weights[0] != t:
            weights = self.rig.weights_from_logits(self.rest, self.logits, t)
            self._weights = (t, weights)  # one temperature: (n, k) floats
        return self._weights[1]

    def prepared(self, temperature, mode):
        """The MLS solver with its rest-space work done, for this temperature and mode."""
        from neuralmls.runtime import mls

        key = (float(temperature), mode)
        if self._prepared is None or self._prepared[0] != key:
            self._prepared = None  # free the old one first: ~(k + 25)·n floats
            solver = mls.PreparedMLS(self.rest, self.weights(temperature),
                                     self.rig.control_points, mode)
            self._prepared = (key, solver)
        return self._prepared[1]

    def deform(self, targets, temperature, mode):
        """Deformed points (n, 3) float64 for targets (k, 3) in control-point order.

        Returns a buffer that the next call overwrites (copy it to keep it).
        """
        q = self.rig.targets(targets)
        return self.prepared(temperature, mode).deform(q, out=self._out)

    def update_key(self, targets, temperature, mode):
        """A key that changes whenever the deformation would."""
        return (np.asarray(targets, dtype=np.float64).tobytes(), float(temperature), mode)


# ---------------------------------------------------------------------- spaces
def apply_matrix(matrix, points):
    """(n, 3) points through a 4×4 affine matrix -> (n, 3) float64."""
    m = np.asarray(matrix, dtype=np.float64)
    return points @ m[:3, :3].T + m[:3, 3]


Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # (x, -z, y)


def _axis_rotations():
    """The 24 proper rotations that map axes to axes (3×3), the importer's own first: the
    identity (Z-up stages) and the Y-up to Z-up turn, so a symmetric shape whose bounds
    several rotations fit gets the one Blender applies."""
    out = [np.eye(3), Y_UP_TO_Z_UP]
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            r = np.zeros((3, 3))
            r[range(3), perm] = signs
            if np.linalg.det(r) > 0 and not any(np.array_equal(r, o) for o in out):
                out.append(r)
    return out


def stage_conversion(world_points, bounds):
    """The conversion C (4×4) Blender's importer applied to a stage: Blender world = C · stage.

    Blender's USD import turns a Y-up stage Z-up and may scale it to metres, by a rotation
    on the root objects. Among the axis-to-axis rotations times a uniform scale, the one
    that maps the rig's recorded source bounds onto the bounds of ``world_points`` (n, 3)
    is taken. returns : (C, error) with error the bounds mismatch relative to the diagonal;
    (identity, error of the identity) when no candidate fits within BOUNDS_TOLERANCE.
    """
    lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    w_lo, w_hi = world_points.min(axis=0), world_points.max(axis=0)
    diag = float(np.linalg.norm(w_hi - w_lo)) or 1.0
    src_diag = float(np.linalg.norm(hi - lo)) or 1.0
    best = None
    for r in _axis_rotations():
        for scale in (1.0, diag / src_diag):
            corners = np.stack([lo, hi]) @ (scale * r).T
            err = (np.abs(corners.min(axis=0) - w_lo).max() + np.abs(corners.max(axis=0) - w_hi).max())
            if best is None or err < best[0] - 1e-12 * diag:
                best = (err, scale * r)
    c = np.eye(4)
    err = best[0] / diag
    if err <= BOUNDS_TOLERANCE:
        c[:3, :3] = best[1]
        return c, err
    identity_err = (np.abs(lo - w_lo).max() + np.abs(hi - w_hi).max()) / diag
    return c, identity_err


def stage_warnings(rig, rest, label):
    """Warnings (list of str) when stage points in the rig's space do not look like the
    rig's source stage (the point count, and the bounds up to BOUNDS_TOLERANCE)."""
    src = rig.manifest.get("asset") or {}
    out = []
    if src.get("vertex_count") is not None and src["vertex_count"] != len(rest):
        out.append(f"{label} do not match the rig's source stage ({len(rest)} points, the rig "
                   f"was trained on {src['vertex_count']}); deforming anyway")
    elif src.get("bounds") and len(rest):
        lo, hi = (np.asarray(b) for b in src["bounds"])
        diag = float(np.linalg.norm(hi - lo)) or 1.0
        err = max(np.abs(rest.min(axis=0) - lo).max(), np.abs(rest.max(axis=0) - hi).max()) / diag
        if err > BOUNDS_TOLERANCE:
            out.append(f"{label} do not match the rig's source stage (bounds differ by "
                       f"{100 * err:.2g}% of its diagonal); deforming anyway")
    return out


# ---------------------------------------------------------------------- training input
def write_obj(path, points, face_sizes, face_vertices):
    """Write a mesh as OBJ (positions and faces only); float32 positions read back exactly.

    points : (n, 3); face_sizes : (f,) corners per face; face_vertices : (sum sizes,) 0-based
    """
    from neuralmls.runtime.formats.obj import write_mesh
    # the float32 values exactly (17 digits), faces grouped by size
    write_mesh(path, np.asarray(points, dtype=np.float32), face_vertices, face_sizes, digits=17)
