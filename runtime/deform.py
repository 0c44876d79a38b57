"""Deform asset files: the one pipeline every format adapter goes through.

    load asset -> rest points -> weights (cached) -> MLS -> adapter writes the result

The report says what happened (points, mode, temperature, how far things moved, how
closely the deformed control points reach their targets, warnings).
"""

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .atomic_io import check_outputs
from .errors import UsageError

from . import mls
from .assets import asset_kind, load_asset
from .normals import difference_step, jacobian_maps
from .rig import check_temperature


@dataclass
class DeformReport:
    input: str
    output: str
    points: int
    mode: str
    temperature: float
    max_displacement: float  # largest |deformed - rest| over the asset's points
    control_point_error: float  # max |MLS(p_i) - q_i| over control points
    target_displacement: float  # max |q_i - p_i|, for scale
    seconds: float
    warnings: list = field(default_factory=list)
    notes: list = field(default_factory=list)  # what happened to normals, extra files written

    def as_dict(self):
        return asdict(self)

    def summary(self):
        return (f"{self.input} -> {self.output}: {self.points} points, {self.mode} MLS at "
                f"T={self.temperature:g}; max displacement {self.max_displacement:.4g}, "
                f"control points within {self.control_point_error:.3g} of their targets "
                f"(largest target offset {self.target_displacement:.3g}), {self.seconds:.2f} s")


def control_point_error(rig, targets, temperature, mode):
    """Max distance between MLS applied at the rig's control points and their targets."""
    q = rig.targets(targets)
    w = rig.weights(rig.control_points, temperature)
    moved = mls.deform(rig.control_points, w, rig.control_points, q, mode=mode)
    return float(np.linalg.norm(moved - q, axis=1).max())


def deform_points(rig, points, targets, temperature=None, mode=None):
    """Deform an (n, 3) array; returns (deformed (n, 3), linear maps (n, 3, 3))."""
    return rig.deform(points, targets, temperature=temperature, mode=mode, return_transforms=True)


def deform_file(rig, asset_path, targets, output, temperature=None, mode=None, force=False):
    """Deform an OBJ/XYZ/PLY file with ``rig`` and write ``output`` (same format).

    targets : (k, 3) or {name: xyz}
    force : allow ``output`` to be the asset file itself (never the rig)
    returns : DeformReport
    """
    start = time.perf_counter()
    kind = asset_kind(asset_path)
    out_kind = asset_kind(output)
    if out_kind != kind:
        raise UsageError(f"{output}: output must be the same format as the input "
                         f"({kind}), got {out_kind}")
    check_outputs([output], [asset_path, rig.path], replaceable=[asset_path] if force else [])
    t = check_temperature(rig.default_temperature if temperature is None else temperature)
    mode = rig.default_mode if mode is None else mode
    q = rig.targets(targets)
    asset = load_asset(asset_path)
    warnings = rig.fingerprint_warnings(asset.points, label=str(asset_path))
    deformed, maps = deform_points(rig, asset.points, q, temperature=t, mode=mode)
    if asset.point_normals is not None:  # a point cloud with normals: no faces to refit from
        maps = jacobian_maps(asset.points, asset.point_normals,
                             lambda x: rig.deform(x, q, temperature=t, mode=mode), maps,
                             difference_step(asset.points))
    notes = asset.write(output, deformed, maps)
    return DeformReport(
        input=str(asset_path), output=str(output), points=len(asset.points), mode=mode,
        temperature=t,
        max_displacement=float(np.linalg.norm(deformed - asset.points, axis=1).max()),
        control_point_error=control_point_error(rig, q, t, mode),
        target_displacement=float(np.linalg.norm(q - rig.control_points, axis=1).max()),
        seconds=time.perf_counter() - start, warnings=warnings, notes=notes)


def deform_obj(rig, path, targets, output, temperature=None, mode=None, force=False):
    """Deform an OBJ file (see :func:`deform_file`); the output keeps every line but
    ``v``/``vn`` byte for byte."""
    if Path(path).suffix.lower() != ".obj":
        raise UsageError(f"{path}: deform_obj expects an .obj file")
    return deform_file(rig, path, targets, output, temperature=temperature, mode=mode,
                       force=force)
