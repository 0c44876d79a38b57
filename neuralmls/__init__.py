"""NeuralMLS: learned control-point weights driving Moving Least Squares deformation.

The installed package is namespaced:

- ``neuralmls.training``  – torch per-shape trainer (``train`` extra); its temperature rule
  (``.temperature_rule``) imports without torch
- ``neuralmls.exporters`` – torch model -> ONNX weighting graph + rig package
- ``neuralmls.runtime``   – numpy + onnxruntime deformation (no torch)

The rig package format, control-point files, errors and atomic writes belong to the
runtime (``neuralmls.runtime.rig_format``, ``.control_points``, ``.errors``, ``.atomic_io``);
this package is the application on top: CLI, services, batch, bench, evaluation, preview.
"""

__version__ = "0.1.0"
