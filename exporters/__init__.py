"""Export a trained WeightNet to an ONNX weighting graph inside a rig package."""

from .onnx_graph import OPSET, build_weight_graph
from .rig_export import ExportReport, export_rig

__all__ = ["OPSET", "ExportReport", "build_weight_graph", "export_rig"]
