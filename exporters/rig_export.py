"""Write a trained WeightNet as a rig package, after checking ONNX/torch parity."""

from dataclasses import dataclass

import numpy as np
import onnxruntime as ort
import torch

from neuralmls import __version__
from neuralmls.runtime.errors import TrainingError
from neuralmls.runtime.rig_format import MLS_MODES, points_fingerprint, write_rig

from neuralmls.runtime.signature import (INPUT_POINTS, INPUT_TEMPERATURE, INPUTS, OUTPUT_LOGITS,
                                         OUTPUT_WEIGHTS, OUTPUTS, shape)

from .onnx_graph import OPSET, build_weight_graph

PARITY_TOLERANCE = 1e-5  # relative: see check_parity
PARITY_ASSET_POINTS = 8192  # asset points the check samples (all of them when fewer)
PARITY_RANDOM_POINTS = 4096  # uniform probes in the grown bounding box


@dataclass
class ExportReport:
    path: str
    manifest: dict
    parity_error: float  # the scaled error compared with PARITY_TOLERANCE (check_parity)
    parity_max_abs: float  # max |weights_onnx - weights_torch| over the checked points
    parity_points: int


@dataclass
class ParityResult:
    """What ``check_parity`` measured over ``points`` probe points."""

    error: float  # max of the two scaled errors below; passes when <= PARITY_TOLERANCE
    logits_error: float  # max |logits_onnx - logits_torch| / max(1, max |logits_torch| of the row)
    softmax_error: float  # max |weights_onnx - softmax(logits_onnx / T)| / max(1, max |z| of the row)
    max_abs: float  # max |weights_onnx - softmax(logits_torch / T)| (unscaled, for the record)
    max_logit: float  # largest |logit| seen
    points: int


def parity_points(rest_points, control_points, seed=0, n_random=PARITY_RANDOM_POINTS,
                  n_asset=PARITY_ASSET_POINTS):
    """Points the parity check uses: at most ``n_asset`` of the asset's points (a seeded
    sample), every control point, and ``n_random`` uniform random points in the bounding
    box grown by 25 %.

    rest_points : (n, 3); control_points : (k, 3)
    returns : (min(n, n_asset) + k + n_random, 3) float32
    """
    rng = np.random.default_rng(seed)
    rest = np.asarray(rest_points, dtype=np.float32).reshape(-1, 3)
    cps = np.asarray(control_points, dtype=np.float32).reshape(-1, 3)
    both = np.vstack([rest, cps])
    lo, hi = both.min(axis=0), both.max(axis=0)
    if len(rest) > n_asset:
        rest = rest[np.sort(rng.choice(len(rest), n_asset, replace=False))]
    pad = 0.25 * (hi - lo) + 1e-6
    rand = rng.uniform(lo - pad, hi + pad, size=(n_random, 3)).astype(np.float32)
    return np.vstack([rest, cps, rand])


def _row_scale(values):
    """max(1, max |values| of each row) -> (n, 1) float64."""
    return np.maximum(1.0, np.abs(values).max(axis=1, keepdims=True))


def _softmax64(z):
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def _parity_session(model_bytes):
    opts = ort.SessionOptions()
    # no busy-waiting worker threads: on a shared machine they stall each other
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3
    return ort.InferenceSession(model_bytes, sess_options=opts,
                                providers=["CPUExecutionProvider"])


def check_parity(model, model_bytes, points, temperatures):
    """Compare the ONNX graph with torch at ``points`` (n, 3) float32 -> ParityResult.

    Two scaled errors, both invariant to the scale of the logits, so float32 rounding
    passes at any scale while a wrong graph does not:

    - the MLP: |Δ logits| against torch, divided by max(1, the row's largest |logit|)
      (float32 rounding of a dot product is relative to the size of its terms);
    - the softmax head, at each temperature T: the graph's weights against a float64
      softmax of the graph's own logits / T, divided by max(1, the row's largest
      |logit / T|) (rounding z = logit / T to float32 moves each weight by up to
      w · |z| · 2⁻²⁴).

    Comparing weights with torch's instead mixes the two: with logits near 157 the
    float32 logit difference alone moves weights by ~1.5e-5 (reported as ``max_abs``).
    """
    session = _parity_session(model_bytes)
    x = torch.as_tensor(points)
    with torch.no_grad():
        logits_t = model(x).numpy().astype(np.float64)
    logits_error = softmax_error = max_abs = 0.0
    for t in temperatures:
        w_o, l_o = session.run([OUTPUT_WEIGHTS, OUTPUT_LOGITS],
                               {INPUT_POINTS: points, INPUT_TEMPERATURE: np.array(t, dtype=np.float32)})
        l_o = l_o.astype(np.float64)
        logits_error = max(logits_error, float((np.abs(l_o - logits_t) / _row_scale(logits_t)).max()))
        z = l_o / float(np.float32(t))
        softmax_error = max(softmax_error, float((np.abs(w_o - _softmax64(z)) / _row_scale(z)).max()))
        max_abs = max(max_abs, float(np.abs(w_o - _softmax64(logits_t / float(t))).max()))
    error = max(logits_error, softmax_error)
    if not np.isfinite(error):
        error = float("inf")
    return ParityResult(error=error, logits_error=logits_error, softmax_error=softmax_error,
                        max_abs=max_abs, max_logit=float(np.abs(logits_t).max()),
                        points=len(points))


def export_rig(result, path, names, control_points, rest_points, asset_path=None,
               temperature=1.0, mode="rigid", space="asset", extra=None):
    """Export ``result`` (training.TrainResult) to the rig package at ``path``.

    names : list of k str; control_points : (k, 3); rest_points : (n, 3) asset points
    temperature, mode : defaults stored in the rig
    space : the coordinate space of the control points ("asset", or "world" for USD)
    Raises TrainingError if the ONNX graph fails the parity check (check_parity).
    """
    if mode not in MLS_MODES:
        raise ValueError(f"unknown MLS mode {mode!r}")
    model = result.model.eval()
    proto = build_weight_graph(model, producer_version=__version__)
    model_bytes = proto.SerializeToString()
    pts = parity_points(rest_points, control_points, seed=result.config.seed)
    parity = check_parity(model, model_bytes, pts, sorted({1.0, float(temperature)}))
    if not parity.error <= PARITY_TOLERANCE:
        raise TrainingError(f"{path}: ONNX export disagrees with torch (scaled error "
                            f"{parity.error:.3g} > {PARITY_TOLERANCE:g}: logits "
                            f"{parity.logits_error:.3g}, softmax {parity.softmax_error:.3g}); "
                            "rig not written")
    cfg = result.config
    manifest = {
        "created_by": f"neuralmls {__version__}",
        "space": space,
        "control_points": {"names": list(names),
                           "positions": np.asarray(control_points, float).tolist()},
        "normalization": {"center": model.center.numpy().astype(float).tolist(),
                          "scale": float(1.0 / model.inv_scale.item())},
        "defaults": {"temperature": float(temperature), "mode": mode,
                     **({"lock": {"form": "blend", "radius": list(result.lock_radius)}}
                        if any(getattr(result, "lock_radius", ())) else {})},
        "model": {
            "architecture": f"MLP {'3' if not cfg.fourier_frequencies else 2 * cfg.fourier_frequencies}"
                            f"-{cfg.hidden}-{cfg.hidden}-{model.k} ReLU",
            "encoding": ({"type": "fourier", "sigma": cfg.fourier_sigma,
                          "frequencies": cfg.fourier_frequencies}
                         if cfg.fourier_frequencies else {"type": "none"}),
            "opset": OPSET,
            "inputs": {name: shape(dims, model.k) for name, dims in INPUTS},
            "outputs": {name: shape(dims, model.k) for name, dims in OUTPUTS},
            "parity_error": parity.error,
            "parity_max_abs": parity.max_abs,
            "parity_points": len(pts),
        },
        "training": result.record(),
        "asset": {"path": asset_path, **points_fingerprint(rest_points)},
    }
    if extra:
        manifest.update(extra)
    written = write_rig(path, manifest, model_bytes)
    return ExportReport(path=str(path), manifest=written, parity_error=parity.error,
                        parity_max_abs=parity.max_abs, parity_points=len(pts))
