"""Exact evaluation of a rig's ReLU network that skips the work which is provably linear.

The weighting MLP's first layer is ``h0 = relu(W0 u + b0)`` on the 3-D normalised point
u, so each of its H units switches on or off across one plane in space. Inside a box
that a unit's plane does not cross, the unit is either off at every point (it adds
nothing) or on at every point (it is an affine function of u). For all the points of
such a box the next layer's pre-activation is therefore

    z = W1 h0 + b1 = M u + c + W1[:, J] relu(W0[J] u + b0[J])

with ``[M | c] = W1[:, S] [W0[S] | b0[S]]`` (+ b1) summing the units S that are on
throughout the box, and J the units whose plane crosses it. Sorted along a Z-order curve,
the points are cut into compact boxes of <= 512 points (LEAF; the rig's engines may pick
another size by measuring); on a surface |J| is then a few dozen of the 1024 units, so
the H×H product - 99 % of the network's work - shrinks to a few per cent. Neighbouring
boxes' on-sets S differ in few units, so each box's [M | c] is a group's shared sum plus
its own differences. The same reasoning
bounds the second layer: over a box, each z unit lies in an interval (the affine part's
range over the box plus each crossing unit's range, relu(·) in [0, max]); a unit whose
interval is below zero is off throughout and is dropped, and for the last hidden layer a
unit above zero throughout is linear in [u, 1, relu(J)] and is folded into the output
layer (a (4+|J|)×k matrix per box), so only the units whose sign changes inside the box
are evaluated. Nothing is approximated: every unit is either summed exactly or
evaluated, and the result equals the dense network's up to float32 rounding (tests and
the rig's load-time self-check compare it with onnxruntime). Boxes that too many planes
cross are evaluated densely.

It applies to the graphs this project exports (optionally with more hidden layers);
Fourier-feature and quantised models are evaluated by onnxruntime instead.
"""

import numpy as np

from .onnx_reader import OnnxReadError, read_graph
from .cpu import default_threads, run_blocks

LEAF = 512  # points per box (measured, 124k-vertex teapot: 256-1024 within 15 %; 1.27M: 2048 best)
BLOCK = 1024         # rows per product inside a box (keeps the H-wide activations in cache)
DENSE_FRACTION = 0.6  # a box crossed by more planes than this share of H is evaluated densely
SPAN = 1 << 21       # points sorted into boxes at a time (bounded memory for any input size)
GROUP = 32           # boxes whose plane tests and affine parts are computed together


class NotPiecewise(Exception):
    """The model is not a plain ReLU MLP on the normalised point (reason in the message)."""


def _gemm_layer(node, inits):
    a = node.attributes
    if a.get("transB") != 1 or a.get("transA", 0) != 0 or a.get("alpha", 1.0) != 1.0 \
            or a.get("beta", 1.0) != 1.0 or len(node.inputs) != 3:
        raise NotPiecewise("a Gemm node has attributes this engine does not read")
    try:
        w, b = inits[node.inputs[1]], inits[node.inputs[2]]
    except KeyError:
        raise NotPiecewise("a Gemm node's weights are not float32 initializers") from None
    if w.ndim != 2 or b.shape != (w.shape[0],):
        raise NotPiecewise("a Gemm node's weight and bias shapes do not match")
    return w, b


def parse_mlp(model_bytes, output="logits"):
    """(center (3,), inv_scale, [(W, b), ...]) of a model ``output = MLP((points - c) * s)``.

    Walks back from ``output``: Gemm (-> Relu -> Gemm)* -> Mul(inv_scale) -> Sub(center)
    -> the ``points`` input. Raises NotPiecewise for anything else.
    """
    try:
        nodes, inits = read_graph(model_bytes)
    except OnnxReadError as exc:
        raise NotPiecewise(f"model not readable ({exc})") from None
    producer = {}
    for node in nodes:
        if node.domain not in ("", "ai.onnx"):
            raise NotPiecewise(f"custom operator domain {node.domain!r}")
        for name in node.outputs:
            producer[name] = node

    def node_of(name, op):
        node = producer.get(name)
        if node is None or node.op_type != op:
            raise NotPiecewise(f"expected {op} producing {name!r}, found "
                               f"{node.op_type if node else 'a graph input'}")
        return node

    layers = []
    node = node_of(output, "Gemm")
    while True:
        layers.append(_gemm_layer(node, inits))
        src = producer.get(node.inputs[0])
        if src is not None and src.op_type == "Relu":
            node = node_of(src.inputs[0], "Gemm")
            continue
        break
    mul = node_of(node.inputs[0], "Mul")
    sub = node_of(mul.inputs[0], "Sub")
    if sub.inputs[0] != "points" or sub.inputs[1] not in inits or mul.inputs[1] not in inits:
        raise NotPiecewise("the input normalisation is not (points - center) * inv_scale")
    center, inv_scale = inits[sub.inputs[1]], inits[mul.inputs[1]]
    if center.size != 3 or inv_scale.size != 1:
        raise NotPiecewise("unexpected normalisation shapes")
    layers.reverse()
    if len(layers) < 3 or layers[0][0].shape[1] != 3:
        raise NotPiecewise("not a ReLU MLP with a 3-D input and at least two hidden layers")
    for (w_prev, _), (w, _) in zip(layers[:-1], layers[1:], strict=True):
        if w.shape[1] != w_prev.shape[0]:
            raise NotPiecewise("layer shapes do not chain")
    return center.reshape(3), inv_scale.reshape(()), layers


MORTON_BITS = 10  # grid cells per axis: 2**10 (a 30-bit Z-order code)


def _spread_bits(q):
    """(n,) ints < 2**MORTON_BITS -> uint64 with bit b of q moved to bit 3b."""
    x = q.astype(np.uint64)
    for shift, mask in ((16, 0x30000FF), (8, 0x300F00F), (4, 0x30C30C3), (2, 0x9249249)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def z_order_boxes(u, leaf):
    """Order points into compact boxes of <= ``leaf`` points, along a Z-order curve.

    The points are sorted by their Morton code on a 2**MORTON_BITS grid over their bounding
    cube; the octree cells of the coarsest level with at least n / leaf occupied cells
    (and those of every coarser level) are never straddled by a box, and each cell's run
    is cut into equal boxes of <= ``leaf`` points. One sort instead of a tree's passes;
    any partition gives the same logits (the boxes only decide which work is skipped).

    u : (n, 3) float32
    returns : (order (n,) int64, rows (n, 3) float32 = u[order], box starts (m,))
    """
    n = len(u)
    cells = (1 << MORTON_BITS) - 1
    lo = u.min(axis=0)
    extent = float((u.max(axis=0) - lo).max())
    q = np.clip((u - lo) * np.float32(cells / extent if extent > 0 else 0.0), 0, cells)
    q = q.astype(np.int64)
    code = _spread_bits(q[:, 0]) | _spread_bits(q[:, 1]) << np.uint64(1) \
        | _spread_bits(q[:, 2]) << np.uint64(2)
    order = np.argsort(code)
    code = code[order]
    bounds = [np.zeros(1, dtype=np.int64)]
    for level in range(1, MORTON_BITS + 1):
        shifted = code >> np.uint64(3 * (MORTON_BITS - level))
        cut = np.flatnonzero(shifted[1:] != shifted[:-1]) + 1
        if len(cut) + 1 >= n / leaf:
            break
        bounds.append(cut)
    edges = np.unique(np.concatenate(bounds + [np.array([n], dtype=np.int64)]))
    sizes = np.diff(edges)
    parts = -(-sizes // leaf)                      # boxes per cell
    first = np.repeat(edges[:-1], parts)
    size = np.repeat(sizes, parts)
    count = np.repeat(parts, parts)
    j = np.arange(len(first)) - np.repeat(np.cumsum(parts) - parts, parts)
    starts = first + (size * j) // count
    return order, np.ascontiguousarray(u[order]), starts.astype(np.int64)


class PiecewiseMLP:
    """The rig network, evaluated box by box (see the module docstring).

    logits(points) -> (n, k) float32, the same values as the ONNX graph's ``logits``.
    """

    def __init__(self, center, inv_scale, layers, leaf=LEAF, block=BLOCK,
                 dense_fraction=DENSE_FRACTION):
        self.center = np.asarray(center, dtype=np.float32)
        self.inv_scale = np.float32(inv_scale)
        (w0, b0), (w1, b1) = layers[0], layers[1]
        self.hidden = w1.shape[0]
        self.k = layers[-1][0].shape[0]
        self.w0 = np.ascontiguousarray(w0, dtype=np.float32)           # (H0, 3)
        self.b0 = np.ascontiguousarray(b0, dtype=np.float32)
        self.w0_64, self.b0_64 = self.w0.astype(np.float64), self.b0.astype(np.float64)
        self.w1_t = np.ascontiguousarray(w1.T, dtype=np.float32)       # (H0, H1)
        # for the boxes' affine parts (float64): W1ᵀ and [W0 | b0] (H0, 4)
        self.w1_t_64 = self.w1_t.astype(np.float64)
        self.w0b_64 = np.concatenate([self.w0_64, self.b0_64[:, None]], axis=1)
        self.b1 = np.ascontiguousarray(b1, dtype=np.float32)
        self.rest = [(np.ascontiguousarray(w.T, dtype=np.float32), np.asarray(b, np.float32))
                     for w, b in layers[2:]]
        self.fold = len(self.rest) == 1  # the last hidden layer feeds the output directly
        self.leaf, self.block = int(leaf), int(block)
        self.dense_limit = float(dense_fraction) * w0.shape[0]
        self.stats = {"points": 0, "boxes": 0, "dense_boxes": 0, "crossing_units": 0,
                      "second_layer_units": 0}

    @classmethod
    def from_model(cls, model_bytes, **kwargs):
        """Build from ONNX bytes; raises NotPiecewise when the graph does not qualify."""
        center, inv_scale, layers = parse_mlp(model_bytes)
        return cls(center, inv_scale, layers, **kwargs)

    # -------------------------------------------------------------- evaluation
    def normalise(self, points):
        """Network input u = (points - center) * inv_scale, rounded as the graph rounds it."""
        return (np.asarray(points, dtype=np.float32) - self.center) * self.inv_scale

    def logits(self, points, threads=None, leaf=None):
        """(n, 3) asset-space points -> (n, k) float32 logits.

        threads : None = one per core; leaf : points per box (None = self.leaf)
        """
        u = self.normalise(points)
        out = np.empty((len(u), self.k), dtype=np.float32)
        threads = default_threads() if threads is None else max(1, int(threads))
        for lo in range(0, len(u), SPAN):
            self._span(u[lo:lo + SPAN], out[lo:lo + SPAN], threads, leaf or self.leaf)
        return out

    def _span(self, u, out, threads, leaf):
        if len(u) == 0:
            return
        order, rows, starts = z_order_boxes(u, leaf)
        ends = np.append(starts[1:], len(u))
        box_lo = np.minimum.reduceat(rows, starts, axis=0).astype(np.float64)  # (m, 3)
        box_hi = np.maximum.reduceat(rows, starts, axis=0).astype(np.float64)
        result = np.empty_like(out)
        m = len(starts)
        group = GROUP  # fixed, so the result does not depend on the thread count

        def run(first):
            last = min(first + group, m)
            return self._boxes(rows, result, starts[first:last], ends[first:last],
                               box_lo[first:last], box_hi[first:last])

        counts = np.sum(run_blocks(run, range(0, m, group), threads), axis=0)
        out[order] = result
        self.stats["points"] += len(u)
        self.stats["boxes"] += m
        self.stats["dense_boxes"] += int(counts[0])
        self.stats["crossing_units"] += int(counts[1])
        self.stats["second_layer_units"] += int(counts[2])

    def _boxes(self, rows, result, starts, ends, box_lo, box_hi):
        """Evaluate a group of boxes: plane tests, the boxes' affine parts, then each box.

        returns : (boxes evaluated densely, crossing units summed over the boxes, second-layer
            units evaluated, summed over the sparse boxes)
        """
        w0 = self.w0_64
        lo_part = box_lo[:, None, :] * w0[None]      # (g, H0, 3)
        hi_part = box_hi[:, None, :] * w0[None]
        a_min = self.b0_64 + np.minimum(lo_part, hi_part).sum(axis=2)
        a_max = self.b0_64 + np.maximum(lo_part, hi_part).sum(axis=2)
        on = a_min >= 0
        crossing = (a_min < 0) & (a_max > 0)
        affine = self._affine_parts(on)
        # the affine part's range over each box (u space): centre ± radius, float64 (g, H1)
        a64 = affine.astype(np.float64)
        mid, half = 0.5 * (box_lo + box_hi), 0.5 * (box_hi - box_lo)
        centre = np.einsum("gi,gih->gh", mid, a64[:, :3]) + a64[:, 3]
        radius = np.einsum("gi,gih->gh", half, np.abs(a64[:, :3]))
        dense = second = 0
        for i in range(len(on)):
            units = np.flatnonzero(crossing[i])
            if 4 + len(units) > self.dense_limit:
                dense += 1
                self._dense(rows, result, starts[i], ends[i])
            else:
                w1_units = self.w1_t[units]                                   # (|J|, H1)
                live, always = self._second_layer(centre[i], radius[i], w1_units, a_max[i, units])
                second += len(live)
                self._sparse(rows, result, starts[i], ends[i], units, w1_units, affine[i],
                             live, always)
        return dense, int(crossing.sum()), second

    def _affine_parts(self, on):
        """[M | c] of each box of a group: W1 @ (on * [W0 | b0]) + [0 | b1], shape (g, 4, H1).

        Neighbouring boxes agree on most units, so the group's majority on-set R is summed
        once (float64) and each box adds or removes only the units where it differs from R:
        work |R| + sum of the differences instead of g x H0 rows of W1.
        """
        ref = 2 * on.sum(axis=0) >= len(on)                                  # (H0,)
        base = self.w0b_64[ref].T @ self.w1_t_64[ref]                        # (4, H1)
        base[3] += self.b1
        affine = np.empty((len(on), 4, self.hidden), dtype=np.float32)
        differs = on != ref
        for i in range(len(on)):
            units = np.flatnonzero(differs[i])
            if len(units):
                sign = np.where(on[i, units], 1.0, -1.0)
                affine[i] = base + (self.w0b_64[units] * sign[:, None]).T @ self.w1_t_64[units]
            else:
                affine[i] = base
        return affine

    def _second_layer(self, centre, radius, w1_units, a_max):
        """Second-layer units to evaluate in a box, and those on throughout it.

        z = [u, 1] [M | c] + Σ_J relu(a_j(u)) W1[:, j] with 0 <= relu(a_j) <= a_max_j over
        the box: interval bounds on every unit of z (float64).
        centre, radius : (H1,) the range of [u, 1] [M | c] over the box
        w1_units : (|J|, H1) the rows of W1ᵀ of the crossing units J; a_max : (|J|,)
        returns : (live: indices of the units not provably off, on: (H1,) bool mask of the
            units provably on); with ``fold`` the on units are taken out of ``live``
        """
        a_max = np.maximum(a_max, 0.0)
        z_hi = centre + radius + a_max @ np.maximum(w1_units, 0.0)
        if not self.fold:
            return np.flatnonzero(z_hi > 0), np.zeros(len(centre), dtype=bool)
        z_lo = centre - radius + a_max @ np.minimum(w1_units, 0.0)
        on = z_lo >= 0
        return np.flatnonzero((z_hi > 0) & ~on), on

    def _sparse(self, rows, result, start, end, units, w1_units, affine, live, on):
        n_units = len(units)
        rhs = np.empty((4 + n_units, len(live)), dtype=np.float32)  # [M | c ; W1[:, J]ᵀ] at live
        rhs[:4] = affine[:, live]
        rhs[4:] = w1_units[:, live]
        w0_units = np.ascontiguousarray(self.w0[units].T)       # (3, |J|)
        b0_units = self.b0[units]
        if self.fold:  # logits = relu(lhs R_live) W2[live] + lhs (R_on W2[on]) + b2
            w2_t, b2 = self.rest[0]
            w2_on = w2_t * on[:, None]                           # (H1, k), zero where not on
            folded = np.empty((4 + n_units, self.k), dtype=np.float32)   # (4 + |J|, k)
            np.matmul(affine, w2_on, out=folded[:4])
            np.matmul(w1_units, w2_on, out=folded[4:])
            folded[3] += b2                                      # lhs[:, 3] is 1
            w2_live = w2_t[live]
        for lo in range(start, end, self.block):
            u = rows[lo:min(lo + self.block, end)]
            lhs = np.empty((len(u), 4 + n_units), dtype=np.float32)
            lhs[:, :3] = u
            lhs[:, 3] = 1.0
            act = lhs[:, 4:]
            np.matmul(u, w0_units, out=act)
            act += b0_units
            np.maximum(act, 0.0, out=act)
            z = lhs @ rhs
            if self.fold:
                np.maximum(z, 0.0, out=z)
                out = z @ w2_live
                out += lhs @ folded
                result[lo:lo + len(u)] = out
            else:
                result[lo:lo + len(u)] = self._tail(z, live)

    def _dense(self, rows, result, start, end):
        for lo in range(start, end, self.block):
            u = rows[lo:min(lo + self.block, end)]
            h = u @ self.w0.T
            h += self.b0
            np.maximum(h, 0.0, out=h)
            z = h @ self.w1_t
            z += self.b1
            result[lo:lo + len(u)] = self._tail(z)

    def _tail(self, z, live=None):
        """ReLU, then the remaining dense layers (ReLU between them) -> logits.

        live : the second-layer units ``z`` holds (its columns), None = all of them
        """
        for i, (w_t, b) in enumerate(self.rest):
            np.maximum(z, 0.0, out=z)
            z = z @ (w_t if i or live is None else w_t[live])
            z += b
        return z
