"""The straightforward implementations ``neuralmls bench`` (:mod:`neuralmls.bench`)
measures against: numpy rigid MLS with batched SVD, and the research code's torch MLS and
weight network (torch is passed in: this module imports it nowhere)."""

import numpy as np


def numpy_mls_svd(x, w, p, q):
    """Straightforward vectorised numpy rigid MLS with batched SVD (the baseline)."""
    wn = w / w.sum(axis=1, keepdims=True)
    ps, qs = wn @ p, wn @ q
    pq = (p[:, :, None] * q[:, None, :]).reshape(len(p), 9)
    s = (wn @ pq).reshape(-1, 3, 3) - ps[:, :, None] * qs[:, None, :]
    u, _, vt = np.linalg.svd(s)
    v = np.swapaxes(vt, 1, 2)
    ut = np.swapaxes(u, 1, 2)
    d = np.sign(np.linalg.det(v @ ut))
    v[:, :, 2] *= d[:, None]
    r = v @ ut
    return np.einsum("nij,nj->ni", r, x - ps) + qs


def torch_reference_mls(torch, x, w, p, q):
    """The research code's dense MLS: (N, k, 3) broadcasts, torch.linalg.svd, R = V Uᵀ."""
    # (float32 copies: some inputs are read-only arrays, which torch does not wrap)
    x, w, p, q = (torch.as_tensor(np.array(a, dtype=np.float32)) for a in (x, w, p, q))
    wsum = w.sum(dim=1, keepdim=True)
    p_star = (w[:, :, None] * p[None]).sum(dim=1) / wsum
    q_star = (w[:, :, None] * q[None]).sum(dim=1) / wsum
    p_hat = p[None] - p_star[:, None]
    q_hat = q[None] - q_star[:, None]
    m = torch.einsum("nk,nki,nkj->nij", w, p_hat, q_hat)
    u, _, vh = torch.linalg.svd(m)
    r = vh.transpose(1, 2) @ u.transpose(1, 2)  # no det correction, as published
    return (torch.einsum("nij,nj->ni", r, x - p_star) + q_star).numpy()


def torch_reference_weights(torch, manifest, model_bytes, x, temperature, chunk=100_000,
                            rig=None):
    """The same MLP in torch (weights read from the rig), forward in large batches.

    rig : the loaded rig, whose lock (if any) is applied to torch's logits as the runtime
        applies it; None: the plain softmax
    """
    import onnx
    from onnx import numpy_helper
    graph = onnx.load_from_string(model_bytes).graph
    t = {i.name: torch.as_tensor(numpy_helper.to_array(i).copy()) for i in graph.initializer}
    out = []
    with torch.no_grad():
        for lo in range(0, len(x), chunk):
            h = (torch.as_tensor(x[lo:lo + chunk], dtype=torch.float32) - t["center"]) * t["inv_scale"]
            h = torch.relu(h @ t["W0"].T + t["b0"])
            h = torch.relu(h @ t["W1"].T + t["b1"])
            z = h @ t["W2"].T + t["b2"]
            if rig is not None and rig.weight_lock is not None:
                out.append(rig.weights_from_logits(x[lo:lo + chunk], z.numpy(), temperature))
            else:
                out.append(torch.softmax(z / temperature, dim=1).numpy())
    return np.vstack(out)
