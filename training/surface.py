"""The asset's surface as the surface objective sees it: samples, a k-NN graph, and
geodesic-like distances from each control point over that graph.

- :func:`sample_surface` - area-weighted points on the triangles of a mesh or soup, or
  the points themselves for a point cloud (subsampled when there are more than asked);
- :func:`knn_graph` - each sample's nearest neighbours among the samples;
- :func:`graph_distances` - shortest-path length from each control point to every sample
  over the symmetric k-NN graph (Bellman-Ford sweeps, vectorised over all sources);
- :func:`target_weights` - target weights from those graph distances: inverse-distance,
  w_i(x) ∝ 1 / (d_i(x)² + h²) (the default), or exponential, w_i ∝ exp(-d_i / h);
- :func:`surface_distances` - how far each control point lies from the surface (its
  nearest point among the asset's points and dense surface samples).

Everything is deterministic for a seed and bounded in memory by the sample count, not
by the asset's size (an asset of millions of points costs one pass over its triangles).
"""

import numpy as np
import torch


def sample_surface(points, triangles=None, count=2048, seed=0):
    """``count`` points on the surface, area-weighted.

    points : (n, 3) float; triangles : (t, 3) int indices into points, or None/empty
    returns : (m, 3) float64 with m = count for meshes and m = min(count, n) for points
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    tris = None if triangles is None else np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if tris is not None and len(tris):
        tris = tris[(tris >= 0).all(axis=1) & (tris < len(pts)).all(axis=1)]
        a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        total = float(area.sum())
        if np.isfinite(total) and total > 0:
            pick = rng.choice(len(tris), size=count, p=area / total)
            r1, r2 = rng.random(count), rng.random(count)
            s = np.sqrt(r1)
            u, v = 1.0 - s, s * (1.0 - r2)
            w = 1.0 - u - v
            return u[:, None] * a[pick] + v[:, None] * b[pick] + w[:, None] * c[pick]
    if len(pts) <= count:
        return pts.copy()
    return pts[np.sort(rng.choice(len(pts), size=count, replace=False))]


def knn_graph(samples, neighbours=8, chunk=4096):
    """Nearest neighbours of each sample among the others.

    samples : (m, 3) float tensor
    returns : (index (m, K) long, length (m, K) float) with K = min(neighbours, m - 1)
    """
    m = len(samples)
    kk = min(int(neighbours), m - 1)
    if kk <= 0:
        return (torch.zeros((m, 0), dtype=torch.long), torch.zeros((m, 0), dtype=samples.dtype))
    idx, dist = [], []
    for lo in range(0, m, chunk):
        d = torch.cdist(samples[lo:lo + chunk], samples)
        d[torch.arange(len(d)), torch.arange(lo, lo + len(d))] = float("inf")
        val, ind = torch.topk(d, kk, dim=1, largest=False)
        idx.append(ind)
        dist.append(val)
    return torch.cat(idx), torch.cat(dist)


def graph_distances(samples, index, length, sources, seeds=4):
    """Shortest-path distance from each source to every sample over the k-NN graph.

    samples : (m, 3) tensor; index, length : (m, K) from :func:`knn_graph`
    sources : (k, 3) tensor, each joined to its ``seeds`` nearest samples by a straight edge
    returns : (m, k) tensor. Samples no path reaches (islands of the graph) get their
    straight-line distance plus the largest reached distance, so they count as far.
    """
    m, k = len(samples), len(sources)
    euclid = torch.cdist(samples, sources)  # (m, k)
    d = torch.full((m, k), float("inf"), dtype=samples.dtype)
    near = torch.topk(euclid, min(seeds, m), dim=0, largest=False).indices  # (s, k)
    cols = torch.arange(k).expand_as(near)
    d[near, cols] = euclid[near, cols]
    if index.shape[1]:
        src = index.reshape(-1)                       # edge x -> index[x, j], both directions
        dst = torch.arange(m).repeat_interleave(index.shape[1])
        w = length.reshape(-1, 1)
        for _ in range(m):
            pulled = (d[src] + w)                     # reach x through its neighbour
            new = d.clone()
            new.scatter_reduce_(0, dst[:, None].expand(-1, k), pulled, reduce="amin")
            new.scatter_reduce_(0, src[:, None].expand(-1, k), d[dst] + w, reduce="amin")
            if torch.equal(new, d):
                break
            d = new
    reached = torch.isfinite(d)
    far = torch.where(reached, d, torch.zeros_like(d)).amax(dim=0, keepdim=True)
    return torch.where(reached, d, euclid + far)


def surface_distances(queries, points, triangles=None, count=16384, seed=0, cells=1 << 22):
    """Distance from each query to the nearest of the asset's ``points`` and ``count``
    area-weighted samples of its triangles (:func:`sample_surface`): the distance to the
    surface, overestimated by at most the samples' spacing. Numpy only, in blocks of
    ``cells`` // q surface points (memory: about ``cells`` float64).

    queries : (q, 3) float (control points); points : (n, 3) float
    triangles : (t, 3) int indices into points, or None/empty (a point cloud)
    returns : (q,) float64
    """
    qs = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tris = None if triangles is None else np.asarray(triangles).reshape(-1, 3)
    extra = sample_surface(pts, tris, count, seed) if tris is not None and len(tris) else pts[:0]
    best = np.full(len(qs), np.inf)
    if not len(qs) or not len(pts):
        return best
    center = 0.5 * (pts.min(axis=0) + pts.max(axis=0))  # |a|² + |b|² - 2ab near the origin
    pts, extra, qs = pts - center, extra - center, qs - center
    qq = (qs ** 2).sum(axis=1)
    block = max(256, cells // len(qs))
    for cloud in (pts, extra):
        for lo in range(0, len(cloud), block):
            part = cloud[lo:lo + block]
            d2 = (part ** 2).sum(axis=1)[:, None] + qq[None, :] - 2.0 * (part @ qs.T)
            best = np.minimum(best, d2.min(axis=0))
    return np.sqrt(np.maximum(best, 0.0))


TARGET_KERNELS = ("exponential", "inverse")


def target_weights(distances, width, kernel="inverse"):
    """Target weights from distances (m, k), rows summing to 1.

    kernel "inverse": w_i ∝ 1 / (d_i² + width²); "exponential": w_i ∝ exp(-d_i / width),
    a softmax of -d / width, so the logits the network fits are linear in the graph
    distance (their sharpness is left to the temperature).
    """
    if kernel == "exponential":
        return torch.softmax(-distances / width, dim=1)
    if kernel != "inverse":
        raise ValueError(f"unknown target kernel {kernel!r}")
    w = 1.0 / (distances ** 2 + width ** 2)
    return w / w.sum(dim=1, keepdim=True)
