"""The geometry measures of ``neuralmls evaluate`` (:mod:`neuralmls.evaluation`) and the
baselines' weights and solvers, as functions over arrays:

- mean |ΔH|: mean absolute difference of the discrete mean curvature
  H = |L x| / (2 A) (cotangent Laplacian L, Voronoi area A) between source and result;
- mean |Δ|Lx||: mean absolute difference of the uniform (graph) Laplacian magnitude;
- control-point error: mean distance between each control point's nearest source vertex,
  as deformed, and the control point's target;
- needle, bleed, folded triangles and edge stretch;
- plain MLS's inverse-distance weights, ARAP and bounded biharmonic weights (libigl).

Requires the ``evaluate`` extra (libigl, scipy).
"""

import numpy as np

from neuralmls.runtime.errors import require

DEFAULT_ALPHA = 1.0
DEFAULT_EPSILON = 1e-8


def require_igl():
    return require("evaluate needs the 'evaluate' extra: pip install 'neuralmls[evaluate]' "
                   "(libigl, scipy)", "igl", "scipy.sparse")[0]


def curvature_and_laplacian(v, f):
    """Per-vertex mean curvature magnitude and uniform-Laplacian magnitude.

    v : (n, 3) float; f : (t, 3) int triangles
    returns : (H (n,), |L_u x| (n,)) with NaN where undefined
    """
    igl = require_igl()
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
    igl = require_igl()
    f = np.ascontiguousarray(f, dtype=np.int64)
    edge_ok = igl.is_edge_manifold(f)[0]
    vertex = igl.is_vertex_manifold(f)
    vertex_ok = bool(np.all(vertex[0] if isinstance(vertex, tuple) else vertex))
    return bool(edge_ok) and vertex_ok


def arap(v, f, handles, handle_targets, iterations=10):
    """libigl ARAP with handle vertices moved to their targets."""
    igl = require_igl()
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
    igl = require_igl()
    k = len(control_handle)
    bc = np.zeros((len(handles), k))
    bc[control_handle, np.arange(k)] = 1.0
    bc /= bc.sum(axis=1, keepdims=True)
    w = igl.bbw(np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64),
                np.ascontiguousarray(handles, dtype=np.int64), bc, partition_unity=True)
    w = np.clip(w, 0.0, None)
    return w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
