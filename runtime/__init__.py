"""NeuralMLS runtime: numpy + onnxruntime only (never torch).

    from neuralmls.runtime import Rig, mls, open_asset, deform_file
    rig = Rig.load("chair.rig")
    w = rig.weights(points, temperature=1.0)        # (n, k) float32, rows sum to 1
    out = rig.deform(points, targets, temperature=1.0, mode="rigid")
    out = mls.rigid(points, weights, sources, targets)
    asset = open_asset("stage.usda")                # any format: .points, .triangles()
    report = deform_file(rig, "stage.usda", targets, "out.usda")

The names below are imported on first access, so ``import neuralmls.runtime`` (and a
DCC plug-in that needs only ``Rig`` and ``mls``) does not pay for the file formats, the
weight cache's folders or onnxruntime before it uses them.
"""

import importlib

_WHERE = {  # public name -> the submodule that defines it
    "DEFAULT_CACHE": "weight_cache", "WeightCache": "weight_cache",
    "DeformReport": "deform", "deform_asset": "deform", "deform_file": "deform",
    "deform_obj": "deform", "deform_points": "deform", "deform_usd": "deform",
    "AssetOptions": "formats", "format_for": "formats", "open_asset": "formats",
    "Rig": "rig", "softmax": "rig",
    "tune_allocator": "cpu",
}
__all__ = sorted([*_WHERE, "mls"])


def __getattr__(name):
    if name == "mls":
        return importlib.import_module(".mls", __name__)
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
