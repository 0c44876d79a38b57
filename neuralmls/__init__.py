"""NeuralMLS: learned control-point weights driving Moving Least Squares deformation.

The installed package is namespaced:

- ``neuralmls.training``  – torch-only per-shape trainer (``train`` extra)
- ``neuralmls.exporters`` – torch model -> ONNX weighting graph + rig package
- ``neuralmls.runtime``   – numpy + onnxruntime deformation (no torch)

Shared, dependency-light pieces live at this level: the rig package format
(:mod:`neuralmls.rig_format`), the control-point JSON (:mod:`neuralmls.control_points`),
errors (:mod:`neuralmls.errors`) and atomic file writes (:mod:`neuralmls.atomic_io`).
"""

__version__ = "0.1.0"
