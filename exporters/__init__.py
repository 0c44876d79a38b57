"""Export a trained WeightNet to an ONNX weighting graph inside a rig package, and a rig
to portable ONNX graphs (:mod:`.portable`). Imported lazily: the portable export needs
onnx but not torch."""

__all__ = ["OPSET", "ExportReport", "build_weight_graph", "export_portable", "export_rig"]


def __getattr__(name):
    if name in ("OPSET", "build_weight_graph"):
        from . import onnx_graph
        return getattr(onnx_graph, name)
    if name in ("ExportReport", "export_rig"):
        from . import rig_export
        return getattr(rig_export, name)
    if name == "export_portable":
        from .portable import export_portable
        return export_portable
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
