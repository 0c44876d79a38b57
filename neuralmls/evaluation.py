"""The paper's distortion measures and baselines (``neuralmls evaluate``).

For each deformation of a shape this compares

- **NeuralMLS**: the learned weights (a given rig, or one trained on the fly with the
  default surface objective), rigid MLS;
- **NeuralMLS (paper)**: a rig trained on the fly with ``objective="paper"`` (the paper's
  control-point-only cross-entropy), rigid MLS; only when no rig is given;
- **MLS**: the same rigid solver with Euclidean inverse-distance weights
  w_i = 1 / (|x - p_i|^(2α) + ε) (Schaefer et al. 2006; α and ε configurable);
- **ARAP** (libigl): the vertex nearest to each control point is a handle dragged to the
  control point's target; only where the mesh is edge- and vertex-manifold (the
  supplement notes that ARAP fails on polygon soups), otherwise "skipped: not manifold";
- **BBW**: bounded biharmonic weights (libigl ``bbw``, the same handle vertices, rows
  normalised), the same rigid MLS solver: a smooth-weights anchor, manifold meshes only.

and reports per method the measures of :mod:`neuralmls.measures` (mean |ΔH|, mean
|Δ|Lx||, control-point error, needle, bleed, folds and stretch).

Vertices where a measure is undefined (zero-area or degenerate elements give NaN/inf)
are left out of the means and counted. Requires the ``evaluate`` extra (libigl, scipy).
"""

import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from neuralmls.runtime.errors import AssetError, UsageError

from .measures import (DEFAULT_ALPHA, DEFAULT_EPSILON, arap, bleed,
                       bounded_biharmonic_weights, control_point_error, curvature_and_laplacian,
                       distortion, euclidean_weights, folds, is_manifold, nearest_vertices,
                       needle_probes, needle_spike, require_igl, surface_owners)

METHODS = ("NeuralMLS", "NeuralMLS (paper)", "MLS", "MLS (1/d)", "ARAP", "BBW")
MANIFOLD_ONLY = ("ARAP", "BBW")
POINTWISE = ("NeuralMLS", "NeuralMLS (paper)", "MLS", "MLS (1/d)")  # deform any point


@dataclass
class MethodResult:
    method: str
    mean_abs_delta_mean_curvature: float = None
    mean_abs_delta_laplacian: float = None
    control_point_error: float = None
    needle: float = None  # needle_spike, max over the moved control points
    bleed: float = None  # mean movement where the nearest control point (on the surface) stays
    bleed_p95: float = None
    folded: float = None  # share of triangles whose normal turns by > 90 degrees
    max_stretch: float = None  # largest edge length ratio
    temperature: float = None  # NeuralMLS rows: the temperature used
    undefined_vertices: int = 0
    seconds: float = 0.0
    note: str = ""


@dataclass
class DeformationResult:
    shape: str
    deformation: str
    vertices: int
    faces: int
    methods: list = field(default_factory=list)


# --------------------------------------------------------------------------- evaluation
def check_triangles(tris, n_points, path):
    """(t, 3) int64 triangles, each index naming one of the ``n_points`` vertices, or an
    error: libigl does not check indices (out-of-range ones crash the process)."""
    tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    if not len(tris):
        raise UsageError(f"{path}: evaluation needs a mesh with faces")
    if tris.min() < 0 or tris.max() >= n_points:
        bad = int(tris.min()) if tris.min() < 0 else int(tris.max())
        raise AssetError(f"{path}: a face refers to vertex {bad} but the mesh has {n_points} "
                         "vertices")
    return np.ascontiguousarray(tris)


def evaluate_shape(asset_path, cp_path, deformations=None, rig=None, temperature=None,
                   alpha=DEFAULT_ALPHA, epsilon=DEFAULT_EPSILON, train_config=None, name=None,
                   paper_rig=None, temperatures=None, paper=True):
    """Evaluate every (or the named) deformation of one shape -> list of DeformationResult.

    rig : the NeuralMLS rig (None: train one with ``train_config``, and a paper-objective
    rig for "NeuralMLS (paper)" unless ``paper_rig`` is given)
    temperatures : NeuralMLS at each of these temperatures too ("NeuralMLS T=...")
    paper : False: no paper-objective rig is trained (its rows say "skipped")
    """
    from neuralmls.runtime.control_points import load_control_points
    from neuralmls.runtime import Rig
    from .service import load_surface, train_rig
    igl = require_igl()  # noqa: F841  (fail early with a clear message)
    asset = load_surface(asset_path)
    tris = check_triangles(asset.triangles(), len(asset.points), asset_path)
    cpf = load_control_points(cp_path)
    wanted = cpf.deformations if not deformations else [cpf.deformation(d) for d in deformations]
    if rig is None:
        with tempfile.TemporaryDirectory() as tmp:
            rig, trained = _train_pair(train_rig, Rig, asset_path, cp_path, tmp, train_config,
                                       paper and paper_rig is None)
            paper_rig = trained if paper_rig is None else paper_rig
    scene = _Scene(asset.points, tris, rig, alpha, epsilon)
    methods = [(m, None) for m in METHODS] + [("NeuralMLS", t) for t in temperatures or ()]
    results = []
    for deformation in wanted:
        targets = deformation.resolve(rig.names, rig.control_points, source=str(cp_path))
        row = DeformationResult(shape=name or Path(asset_path).parent.name,
                                deformation=deformation.name, vertices=int(len(scene.used)),
                                faces=int(len(tris)))
        for method, t in methods:
            row.methods.append(scene.measure(method, targets, t if t is not None else temperature,
                                             paper_rig, fixed=t is not None))
        results.append(row)
    return results


def _train_pair(train_rig, rig_class, asset_path, cp_path, tmp, config, with_paper=True):
    """(rig, paper-objective rig or None) trained with ``config`` (the paper rig with the
    paper objective's own defaults unless ``config`` is itself the paper objective)."""
    from dataclasses import replace

    from neuralmls.training import TrainConfig
    config = config or TrainConfig()
    own = config.objective == "paper"
    paper = replace(config, objective="paper", max_steps=config.max_steps if own else None,
                    target_confidence=config.target_confidence if own else None,
                    lock=config.lock if own else None)
    rig = rig_class.load(train_rig(asset_path, cp_path, Path(tmp) / "r.rig", config).path)
    if not with_paper:
        return rig, None
    return rig, rig_class.load(train_rig(asset_path, cp_path, Path(tmp) / "p.rig", paper).path)


class _Scene:
    """One shape's rest state and its per-method deformations and measures."""

    def __init__(self, v0, tris, rig, alpha, epsilon):
        self.v0, self.tris, self.rig = v0, tris, rig
        self.used = np.unique(tris)
        self.measures0 = curvature_and_laplacian(v0, tris)
        self.manifold = is_manifold(tris)
        # ARAP handles: the vertex nearest each control point (shared ones count once)
        self.handles, self.first, inverse = np.unique(
            nearest_vertices(v0, rig.control_points), return_index=True, return_inverse=True)
        self.w = {"MLS": euclidean_weights(v0, rig.control_points, alpha, epsilon),
                  "MLS (1/d)": euclidean_weights(v0, rig.control_points, alpha / 2, epsilon)}
        self.w_bbw, self.bbw_failed = None, None
        if self.manifold:
            try:
                self.w_bbw = bounded_biharmonic_weights(v0, tris, self.handles, inverse)
            except RuntimeError as exc:  # e.g. a component with no handle
                self.bbw_failed = f"skipped: libigl failed ({str(exc)[:80]})"
        self.probes, self.groups = needle_probes(v0, tris, rig.control_points)
        self.probe_w = {m: euclidean_weights(self.probes, rig.control_points, alpha * e, epsilon)
                        for m, e in (("MLS", 1.0), ("MLS (1/d)", 0.5))}
        try:
            self.owners = surface_owners(v0, tris, rig.control_points)
        except ImportError:  # torch absent: no surface graph, no bleed
            self.owners = None

    def deform(self, method, points, targets, temperature, paper_rig, probes=False):
        from neuralmls.runtime import mls
        rig, cps = self.rig, self.rig.control_points
        if method == "NeuralMLS":
            return rig.deform(points, targets, temperature=temperature)
        if method == "NeuralMLS (paper)":
            return paper_rig.deform(points, targets, temperature=temperature)
        if method in self.w:
            return mls.rigid(points, (self.probe_w if probes else self.w)[method], cps, targets)
        if method == "BBW":
            return mls.rigid(points, self.w_bbw, cps, targets)
        return arap(points, self.tris, self.handles, targets[self.first])

    def measure(self, method, targets, temperature, paper_rig, fixed=False):
        start = time.perf_counter()
        res = MethodResult(method if not fixed else f"{method} T={temperature:g}")
        if method in MANIFOLD_ONLY and not self.manifold:
            res.note = "skipped: not manifold"
            return res
        if method == "NeuralMLS (paper)" and paper_rig is None:
            res.note = "skipped: not trained (a rig was given)"
            return res
        if method == "BBW" and self.bbw_failed:
            res.note = self.bbw_failed
            return res
        v0, cps = self.v0, self.rig.control_points
        try:
            v1 = self.deform(method, v0, targets, temperature, paper_rig)
        except RuntimeError as exc:  # libigl's solvers (a part with no handle)
            if method not in MANIFOLD_ONLY:
                raise
            res.note = f"skipped: libigl failed ({str(exc)[:80]})"
            return res
        if not np.isfinite(v1).all():
            res.note = "skipped: the method gave non-finite positions (a part with no handle?)"
            return res
        res.mean_abs_delta_mean_curvature, res.mean_abs_delta_laplacian, \
            res.undefined_vertices = distortion(v0, v1, self.tris, self.measures0)
        res.control_point_error = control_point_error(v0, v1, cps, targets)
        res.folded, res.max_stretch = folds(v0, v1, self.tris)
        if self.owners is not None:
            res.bleed, res.bleed_p95 = bleed(v0, v1, self.owners, cps, targets)
        if method in POINTWISE:
            moved = self.deform(method, self.probes, targets, temperature, paper_rig, probes=True)
            res.needle = float(np.nanmax(needle_spike(self.probes, moved, self.groups, cps,
                                                      targets), initial=0.0))
        if method.startswith("NeuralMLS"):
            rig = self.rig if method == "NeuralMLS" else paper_rig
            res.temperature = rig.default_temperature if temperature is None else temperature
        res.seconds = time.perf_counter() - start
        if method == "ARAP":
            res.note = "handles: nearest vertices, moved exactly to the targets"
        return res


def _cell(value, fmt=".4g"):
    return "–" if value is None else format(value, fmt)


def results_markdown(results, title=None):
    lines = []
    if title:
        lines += [f"## {title}", ""]
    lines += ["| shape | deformation | method | mean abs dH | mean abs d abs(Lx) | control-point error "
              "| needle | bleed | folded | max stretch | undefined vertices | note |",
              "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for row in results:
        for m in row.methods:
            if m.mean_abs_delta_mean_curvature is None:
                lines.append(f"| {row.shape} | {row.deformation} | {m.method} | – | – | – | – | – "
                             f"| – | – | – | {m.note} |")
                continue
            lines.append(f"| {row.shape} | {row.deformation} | {m.method} | "
                         f"{m.mean_abs_delta_mean_curvature:.4g} | {m.mean_abs_delta_laplacian:.4g} | "
                         f"{m.control_point_error:.4g} | {_cell(m.needle, '.3f')} | "
                         f"{_cell(m.bleed, '.3f')} | {_cell(m.folded, '.2%')} | "
                         f"{_cell(m.max_stretch, '.3g')} | {m.undefined_vertices} | {m.note} |")
    return "\n".join(lines)


def summary_ratios(results):
    """Per method: geometric mean over deformations of its ΔH / MLS's ΔH (and Δ|Lx|), and
    of its bleed / MLS's bleed where both are defined."""
    names = list(dict.fromkeys(m.method for row in results for m in row.methods))
    ratios = {}
    for method in (m for m in names if m != "MLS"):
        rh, rl, rb = [], [], []
        for row in results:
            by = {m.method: m for m in row.methods}
            base, mine = by["MLS"], by.get(method)
            if mine is None:
                continue
            if mine.mean_abs_delta_mean_curvature is None or not base.mean_abs_delta_mean_curvature:
                continue
            rh.append(mine.mean_abs_delta_mean_curvature / base.mean_abs_delta_mean_curvature)
            rl.append(mine.mean_abs_delta_laplacian / base.mean_abs_delta_laplacian)
            if mine.bleed is not None and base.bleed:
                rb.append(max(mine.bleed, 1e-12) / base.bleed)
        if rh:
            ratios[method] = {"dH_ratio_to_MLS": float(np.exp(np.mean(np.log(rh)))),
                              "dL_ratio_to_MLS": float(np.exp(np.mean(np.log(rl)))),
                              "deformations": len(rh)}
            if rb:
                ratios[method]["bleed_ratio_to_MLS"] = float(np.exp(np.mean(np.log(rb))))
    return ratios


def results_json(results):
    return {"results": [asdict(r) for r in results], "ratios": summary_ratios(results)}


def shape_folders(root):
    """Sub-folders of ``root`` holding model.obj + control_points.json."""
    root = Path(root)
    return sorted(p for p in root.iterdir()
                  if (p / "model.obj").exists() and (p / "control_points.json").exists())


__all__ = ["DEFAULT_ALPHA", "DEFAULT_EPSILON", "DeformationResult", "METHODS", "MethodResult",
           "arap", "bleed", "bounded_biharmonic_weights", "check_triangles", "control_point_error",
           "curvature_and_laplacian", "distortion", "euclidean_weights", "evaluate_shape", "folds",
           "is_manifold", "nearest_vertices", "needle_probes", "needle_spike", "results_json",
           "results_markdown", "shape_folders", "summary_ratios", "surface_owners"]
