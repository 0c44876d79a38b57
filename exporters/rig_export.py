"""Write a trained WeightNet as a rig package, after checking ONNX/torch parity."""

from dataclasses import dataclass

import numpy as np
import onnxruntime as ort
import torch

from neuralmls import __version__
from neuralmls.errors import TrainingError
from neuralmls.rig_format import MLS_MODES, points_fingerprint, write_rig

from .onnx_graph import (
    INPUT_POINTS,
    INPUT_TEMPERATURE,
    OPSET,
    OUTPUT_LOGITS,
    OUTPUT_WEIGHTS,
    build_weight_graph,
)

PARITY_TOLERANCE = 1e-5
PARITY_MAX_POINTS = 50_000


@dataclass
class ExportReport:
    path: str
    manifest: dict
    parity_max_abs: float  # max |weights_onnx - weights_torch| over the checked points
    parity_points: int


def parity_points(rest_points, control_points, seed=0, n_random=4096):
    """Points the parity check uses: the asset's points (subsampled if huge), the control
    points, and uniform random points in the bounding box grown by 25 %."""
    rng = np.random.default_rng(seed)
    rest = np.asarray(rest_points, dtype=np.float32).reshape(-1, 3)
    if len(rest) > PARITY_MAX_POINTS:
        rest = rest[rng.choice(len(rest), PARITY_MAX_POINTS, replace=False)]
    cps = np.asarray(control_points, dtype=np.float32).reshape(-1, 3)
    both = np.vstack([rest, cps])
    lo, hi = both.min(axis=0), both.max(axis=0)
    pad = 0.25 * (hi - lo) + 1e-6
    rand = rng.uniform(lo - pad, hi + pad, size=(n_random, 3)).astype(np.float32)
    return np.vstack([rest, cps, rand])


def check_parity(model, model_bytes, points, temperatures):
    """Max |Δ| between onnxruntime and torch weights and logits at ``temperatures``."""
    session = ort.InferenceSession(model_bytes, providers=["CPUExecutionProvider"])
    worst = 0.0
    x = torch.as_tensor(points)
    with torch.no_grad():
        logits_t = model(x).numpy()
    for t in temperatures:
        w_o, l_o = session.run([OUTPUT_WEIGHTS, OUTPUT_LOGITS],
                               {INPUT_POINTS: points, INPUT_TEMPERATURE: np.array(t, dtype=np.float32)})
        with torch.no_grad():
            w_t = model.weights(x, temperature=float(t)).numpy()
        worst = max(worst, float(np.abs(w_o - w_t).max()))
        scale = max(1.0, float(np.abs(logits_t).max()))
        worst = max(worst, float(np.abs(l_o - logits_t).max()) / scale)
    return worst


def export_rig(result, path, names, control_points, rest_points, asset_path=None,
               temperature=1.0, mode="rigid", space="asset", extra=None):
    """Export ``result`` (training.TrainResult) to the rig package at ``path``.

    names : list of k str; control_points : (k, 3); rest_points : (n, 3) asset points
    temperature, mode : defaults stored in the rig
    space : the coordinate space of the control points ("asset", or "world" for USD)
    Raises TrainingError if the ONNX graph disagrees with torch by more than 1e-5.
    """
    if mode not in MLS_MODES:
        raise ValueError(f"unknown MLS mode {mode!r}")
    model = result.model.eval()
    proto = build_weight_graph(model, producer_version=__version__)
    model_bytes = proto.SerializeToString()
    pts = parity_points(rest_points, control_points, seed=result.config.seed)
    worst = check_parity(model, model_bytes, pts, sorted({1.0, float(temperature)}))
    if not worst <= PARITY_TOLERANCE:
        raise TrainingError(f"{path}: ONNX export disagrees with torch by {worst:.3g} "
                            f"(> {PARITY_TOLERANCE:g}); rig not written")
    cfg = result.config
    manifest = {
        "created_by": f"neuralmls {__version__}",
        "space": space,
        "control_points": {"names": list(names),
                           "positions": np.asarray(control_points, float).tolist()},
        "normalization": {"center": model.center.numpy().astype(float).tolist(),
                          "scale": float(1.0 / model.inv_scale.item())},
        "defaults": {"temperature": float(temperature), "mode": mode},
        "model": {
            "architecture": f"MLP {'3' if not cfg.fourier_frequencies else 2 * cfg.fourier_frequencies}"
                            f"-{cfg.hidden}-{cfg.hidden}-{model.k} ReLU",
            "encoding": ({"type": "fourier", "sigma": cfg.fourier_sigma,
                          "frequencies": cfg.fourier_frequencies}
                         if cfg.fourier_frequencies else {"type": "none"}),
            "opset": OPSET,
            "inputs": {INPUT_POINTS: ["N", 3], INPUT_TEMPERATURE: []},
            "outputs": {OUTPUT_WEIGHTS: ["N", model.k], OUTPUT_LOGITS: ["N", model.k]},
            "parity_max_abs": worst,
            "parity_points": len(pts),
        },
        "training": result.record(),
        "asset": {"path": asset_path, **points_fingerprint(rest_points)},
    }
    if extra:
        manifest.update(extra)
    written = write_rig(path, manifest, model_bytes)
    return ExportReport(path=str(path), manifest=written, parity_max_abs=worst,
                        parity_points=len(pts))
