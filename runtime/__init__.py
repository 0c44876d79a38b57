"""NeuralMLS runtime: numpy + onnxruntime only (never torch).

    from neuralmls.runtime import Rig, mls, open_asset, deform_file
    rig = Rig.load("chair.rig")
    w = rig.weights(points, temperature=1.0)        # (n, k) float32, rows sum to 1
    out = rig.deform(points, targets, temperature=1.0, mode="rigid")
    out = mls.rigid(points, weights, sources, targets)
    asset = open_asset("stage.usda")                # any format: .points, .triangles()
    report = deform_file(rig, "stage.usda", targets, "out.usda")
"""

from . import mls
from .cpu import tune_allocator
from .deform import DeformReport, deform_asset, deform_file, deform_obj, deform_points, deform_usd
from .formats import AssetOptions, format_for, open_asset
from .rig import Rig, softmax
from .weight_cache import DEFAULT_CACHE, WeightCache

__all__ = ["DEFAULT_CACHE", "AssetOptions", "DeformReport", "Rig", "WeightCache",
           "deform_asset", "deform_file", "deform_obj", "deform_points", "deform_usd",
           "format_for", "mls", "open_asset", "softmax", "tune_allocator"]
