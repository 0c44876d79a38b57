"""NeuralMLS runtime: numpy + onnxruntime only (never torch).

    from neuralmls.runtime import Rig, mls
    rig = Rig.load("chair.rig")
    w = rig.weights(points, temperature=1.0)        # (n, k) float32, rows sum to 1
    out = rig.deform(points, targets, temperature=1.0, mode="rigid")
    out = mls.rigid(points, weights, sources, targets)
"""

from . import mls
from .assets import load_asset
from .cpu import tune_allocator
from .deform import DeformReport, deform_file, deform_obj, deform_points
from .rig import Rig, softmax
from .weight_cache import DEFAULT_CACHE, WeightCache

__all__ = ["DEFAULT_CACHE", "DeformReport", "Rig", "WeightCache", "deform_file", "deform_obj",
           "deform_points", "load_asset", "mls", "softmax",
           "tune_allocator"]
