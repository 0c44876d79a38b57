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

and reports per method:

- mean |ΔH|: mean absolute difference of the discrete mean curvature
  H = |L x| / (2 A) (cotangent Laplacian L, Voronoi area A) between source and result;
- mean |Δ|Lx||: mean absolute difference of the uniform (graph) Laplacian magnitude;
- control-point error: mean distance between each control point's nearest source vertex,
  as deformed, and the control point's target.

Vertices where a measure is undefined (zero-area or degenerate elements give NaN/inf)
are left out of the means and counted. Requires the ``evaluate`` extra (libigl, scipy).
"""

import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from neuralmls.runtime.errors import AssetError, DependencyError, UsageError

DEFAULT_ALPHA = 1.0
DEFAULT_EPSILON = 1e-8
METHODS = ("NeuralMLS", "NeuralMLS (paper)", "MLS", "MLS (1/d)", "ARAP", "BBW")
MANIFOLD_ONLY = ("ARAP", "BBW")
POINTWISE = ("NeuralMLS", "NeuralMLS (paper)", "MLS", "MLS (1/d)")  # deform any point


def _igl():
    try:
        import igl
        import scipy.sparse  # noqa: F401
    except ImportError:
        raise DependencyError("evaluate needs the 'evaluate' extra: pip install "
                              "'neuralmls[evaluate]' (libigl, scipy)") from None
    return igl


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


# --------------------------------------------------------------------------- measures
def curvature_and_laplacian(v, f):
    """Per-vertex mean curvature magnitude and uniform-Laplacian magnitude.

    v : (n, 3) float; f : (t, 3) int triangles
    returns : (H (n,), |L_u x| (n,)) with NaN where undefined
    """
    igl = _igl()
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        lap = igl.cotmatrix(v, f)
        mass = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI)
        area = np.asarray(mass.diagonal()).ravel()
        hn = lap @ v
        h = np.linalg.norm(hn, axis=1) / (2.0 * area)
        adj = igl.adjacency_matrix(f).astype(np.float64)
        deg = np.asarray(adj.sum(axis=1)).ravel()
        lu = v - (adj @ v) / deg[:, None]
        lmag = np.linalg.norm(lu, axis=1)
    h[~np.isfinite(h)] = np.nan
    lmag[~np.isfinite(lmag)] = np.nan
    return h, lmag


def distortion(v0, v1, f, measures0=None):
    """(mean |ΔH|, mean |Δ|Lx||, undefined vertex count) between two embeddings."""
    h0, l0 = measures0 if measures0 is not None else curvature_and_laplacian(v0, f)
    h1, l1 = curvature_and_laplacian(v1, f)
    dh, dl = np.abs(h1 - h0), np.abs(l1 - l0)
    undefined = ~np.isfinite(dh) | ~np.isfinite(dl)
    ok = ~undefined
    return (float(dh[ok].mean()) if ok.any() else float("nan"),
            float(dl[ok].mean()) if ok.any() else float("nan"), int(undefined.sum()))


def nearest_vertices(v, points):
    """Index of the vertex of v (n, 3) nearest to each of points (k, 3)."""
    from scipy.spatial import cKDTree
    return cKDTree(v).query(points)[1]


def control_point_error(v0, v1, control_points, targets):
    idx = nearest_vertices(v0, control_points)
    return float(np.linalg.norm(v1[idx] - targets, axis=1).mean())


NEEDLE_RADIUS = 0.02  # the needle measure's neighbourhood, a fraction of the bbox diagonal
NEEDLE_SAMPLES = 40_000


def needle_probes(v, f, control_points, radius=NEEDLE_RADIUS, samples=NEEDLE_SAMPLES, seed=0):
    """Where the needle measure looks: for each control point, the vertex nearest it and
    the surface around that vertex.

    v : (n, 3) vertices; f : (t, 3) triangles; control_points : (k, 3)
    radius : the neighbourhood, a fraction of the bounding-box diagonal
    returns : (probes (m, 3) float64, groups: list of k index arrays into probes, the
        first index of each being the centre vertex and the rest the area-weighted surface
        samples within the radius of it (at least the 8 nearest samples))
    The neighbourhood is a distance on the surface's own scale, not the mesh's one-ring,
    so the measure does not depend on how finely the asset is tessellated: a coarse
    chair leg's one-ring reaches the seat, and there every method "spikes".
    """
    from scipy.spatial import cKDTree

    from neuralmls.training.surface import sample_surface
    v = np.asarray(v, dtype=np.float64)
    pts = sample_surface(v, f, count=samples, seed=seed)
    tree = cKDTree(pts)
    reach = radius * float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    centres = v[nearest_vertices(v, control_points)]
    probes, groups = [], []
    for c in centres:
        near = tree.query_ball_point(c, reach)
        if len(near) < 8:
            near = tree.query(c, 8)[1]
        groups.append(np.arange(len(near) + 1) + sum(len(p) for p in probes))
        probes.append(np.vstack([c[None], pts[np.asarray(near)]]))
    return np.vstack(probes), groups


def needle_spike(rest, moved, groups, control_points, targets, relative_to="largest"):
    """The needle measure: for each moved control point, how much further along its
    offset the surface point nearest it moves than the surface around it does.

    rest, moved : (m, 3) the probes of :func:`needle_probes`, at rest and deformed
    groups : their groups; control_points, targets : (k, 3)
    relative_to : "largest" (default): in units of the deformation's largest offset;
        "own": of the control point's own offset (the share of its offset). They agree
        when one control point moves, or all move as far; "own" magnifies, by the ratio
        of the offsets, the small rotations rigid MLS gives near a control point that
        barely moves while its neighbours move far.
    returns : (k,) float, NaN where a control point does not move. A smooth field gives
    ~0; a vertex pulled all the way while its surroundings stay gives up to 1.
    """
    offsets = np.asarray(targets, np.float64) - np.asarray(control_points, np.float64)
    disp = np.asarray(moved, np.float64) - np.asarray(rest, np.float64)
    lengths = np.linalg.norm(offsets, axis=1)
    out = np.full(len(offsets), np.nan)
    for i, (o, g) in enumerate(zip(offsets, groups, strict=True)):
        if lengths[i] > 0.0:
            unit = lengths[i] if relative_to == "own" else lengths.max()
            along = disp[g] @ o / (lengths[i] * unit)
            out[i] = along[0] - along[1:].mean()
    return out


def surface_owners(v, f, control_points, samples=2048, neighbours=8, seed=0):
    """Each vertex's nearest control point *along the surface*: the graph the surface
    objective trains on (area-weighted samples, their k-NN graph, shortest paths from each
    control point, :mod:`neuralmls.training.surface`), each vertex taking the owner of its
    nearest sample.

    v : (n, 3); f : (t, 3) triangles; control_points : (k, 3)
    returns : (n,) int, an index into control_points
    """
    import torch
    from scipy.spatial import cKDTree

    from neuralmls.training.surface import graph_distances, knn_graph, sample_surface
    pts = sample_surface(v, f, count=samples, seed=seed)
    x = torch.as_tensor(pts, dtype=torch.float64)
    index, length = knn_graph(x, neighbours)
    d = graph_distances(x, index, length, torch.tensor(np.asarray(control_points,
                                                                  dtype=np.float64)))
    owner = d.argmin(dim=1).numpy()
    return owner[cKDTree(pts).query(np.asarray(v, dtype=np.float64))[1]]


def bleed(v0, v1, owners, control_points, targets):
    """How far the points move whose nearest control point along the surface stays put,
    relative to the largest target offset: (mean, 95th percentile), or (None, None) when
    every control point moves. Vertices are welded by position (a soup's copies count once).

    v0, v1 : (n, 3) rest and deformed; owners : (n,) from :func:`surface_owners`
    """
    offsets = np.linalg.norm(np.asarray(targets, np.float64)
                             - np.asarray(control_points, np.float64), axis=1)
    still = offsets[owners] == 0
    if not still.any() or offsets.max() == 0:
        return None, None
    _, first = np.unique(np.asarray(v0, np.float64)[still], axis=0, return_index=True)
    moved = np.linalg.norm((np.asarray(v1) - np.asarray(v0))[still][first], axis=1)
    return float(moved.mean() / offsets.max()), float(np.percentile(moved, 95) / offsets.max())


def folds(v0, v1, f):
    """(share of triangles whose normal turns by more than 90 degrees, largest edge stretch
    |e1| / |e0|) between two embeddings; degenerate rest triangles and edges (below 1e-9 of
    the diagonal) are left out.

    v0, v1 : (n, 3); f : (t, 3) int
    """
    f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
    v0, v1 = np.asarray(v0, np.float64), np.asarray(v1, np.float64)
    tiny = 1e-9 * float(np.linalg.norm(v0.max(axis=0) - v0.min(axis=0)))
    n0 = np.cross(v0[f[:, 1]] - v0[f[:, 0]], v0[f[:, 2]] - v0[f[:, 0]])
    n1 = np.cross(v1[f[:, 1]] - v1[f[:, 0]], v1[f[:, 2]] - v1[f[:, 0]])
    ok = np.linalg.norm(n0, axis=1) > tiny * tiny
    flipped = float((np.einsum("ij,ij->i", n0[ok], n1[ok]) < 0).mean()) if ok.any() else 0.0
    edges = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    e0 = np.linalg.norm(v0[edges[:, 0]] - v0[edges[:, 1]], axis=1)
    e1 = np.linalg.norm(v1[edges[:, 0]] - v1[edges[:, 1]], axis=1)
    long = e0 > tiny
    return flipped, float((e1[long] / e0[long]).max()) if long.any() else 1.0


def euclidean_weights(points, control_points, alpha=DEFAULT_ALPHA, epsilon=DEFAULT_EPSILON):
    """Classic MLS weights 1 / (|x - p_i|^(2α) + ε), (n, k)."""
    d2 = ((points[:, None, :] - control_points[None]) ** 2).sum(axis=2)
    return 1.0 / (d2 ** alpha + epsilon)


def is_manifold(f):
    igl = _igl()
    f = np.ascontiguousarray(f, dtype=np.int64)
    edge_ok = igl.is_edge_manifold(f)[0]
    vertex = igl.is_vertex_manifold(f)
    vertex_ok = bool(np.all(vertex[0] if isinstance(vertex, tuple) else vertex))
    return bool(edge_ok) and vertex_ok


def arap(v, f, handles, handle_targets, iterations=10):
    """libigl ARAP with handle vertices moved to their targets."""
    igl = _igl()
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int64)
    b = np.ascontiguousarray(handles, dtype=np.int32)
    data = igl.ARAPData()
    data.max_iter = iterations
    igl.arap_precomputation(v, f, 3, b, data)
    return igl.arap_solve(np.ascontiguousarray(handle_targets, dtype=np.float64), data, v.copy())


def bounded_biharmonic_weights(v, f, handles, control_handle):
    """libigl bounded biharmonic weights, rows normalised.

    v : (n, 3); f : (t, 3); handles : (h,) unique vertex indices
    control_handle : (k,) index into handles of each control point's handle
    returns : (n, k) float64 (control points sharing a handle share its weight)
    """
    igl = _igl()
    k = len(control_handle)
    bc = np.zeros((len(handles), k))
    bc[control_handle, np.arange(k)] = 1.0
    bc /= bc.sum(axis=1, keepdims=True)
    w = igl.bbw(np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64),
                np.ascontiguousarray(handles, dtype=np.int64), bc, partition_unity=True)
    w = np.clip(w, 0.0, None)
    return w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)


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
    igl = _igl()  # noqa: F841  (fail early with a clear message)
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


def cmd_evaluate(args, console):
    from neuralmls.runtime.atomic_io import atomic_write_text
    from neuralmls.runtime import Rig
    target = Path(args.asset)
    rig = Rig.load(args.rig) if args.rig else None
    if target.is_dir():
        if args.control_points or args.rig:
            raise UsageError("a folder of shapes takes neither --control-points nor --rig")
        jobs = [(d / "model.obj", d / "control_points.json", d.name) for d in shape_folders(target)]
        if not jobs:
            raise UsageError(f"{target}: no shape folders (model.obj + control_points.json)")
    else:
        if not args.control_points:
            raise UsageError("evaluate needs --control-points JSON for a single asset")
        jobs = [(target, Path(args.control_points), target.parent.name or target.stem)]
    results = []
    for asset, cp, name in jobs:
        console.info(f"evaluating {name} ...")
        results += evaluate_shape(asset, cp, deformations=args.deformation, rig=rig,
                                  temperature=args.temperature, alpha=args.alpha,
                                  epsilon=args.epsilon, name=name,
                                  temperatures=args.temperatures)
    table = results_markdown(results)
    ratios = summary_ratios(results)
    ratio_text = "\n".join(
        f"- {m}: mean-curvature distortion {r['dH_ratio_to_MLS']:.3f}× plain MLS, Laplacian "
        f"{r['dL_ratio_to_MLS']:.3f}×"
        + (f", bleed {r['bleed_ratio_to_MLS']:.3f}×" if "bleed_ratio_to_MLS" in r else "")
        + f" (geometric mean over {r['deformations']} deformations)"
        for m, r in ratios.items())
    if args.output:
        atomic_write_text(args.output, table + "\n\n" + ratio_text + "\n")
    console.result(results_json(results), table + "\n\n" + ratio_text)
    return 0
