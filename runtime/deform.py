"""The one deform loop every format goes through.

    open asset -> each sample's rest points -> weights (cached) -> MLS -> the asset takes
    the results back -> the asset writes its file

The report says what happened (points, pieces, frames, mode, temperature, how far things
moved, how closely the deformed control points reach their targets, warnings, what was
done beyond positions, and the format's own facts).
"""

import os
import time
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np

from . import mls
from .atomic_io import check_outputs
from .errors import AssetError, ControlPointError, UsageError
from .formats import AssetOptions, check_options, format_for
from .normals import difference_step, jacobian_maps
from .rig import check_temperature


@dataclass
class DeformReport:
    input: str
    output: str
    format: str
    points: int  # rest points of every piece
    pieces: int  # deformable pieces (1 for OBJ/PLY/XYZ; prims of a stage, glTF primitives)
    frames: int
    mode: str
    temperature: float
    max_displacement: float  # largest |deformed - rest| over every sample
    control_point_error: float  # max |MLS(p_i) - q_i| over control points (and frames)
    target_displacement: float  # max |q_i - p_i|, for scale
    seconds: float
    warnings: list = field(default_factory=list)
    notes: list = field(default_factory=list)  # normals, extra files written, ...
    deformed: list = field(default_factory=list)  # names of the pieces deformed
    skipped: list = field(default_factory=list)  # [name, reason]
    details: dict = field(default_factory=dict)  # the format's own facts (USD: flatten, ...)
    description: str = ""  # the format's few words for the summary
    stages: dict = field(default_factory=dict)  # seconds: read, weights, mls, write

    def as_dict(self):
        """Flat JSON-able dict: the fields, with ``details`` merged in."""
        d = asdict(self)
        d.pop("description")
        d.update(d.pop("details"))
        return d

    def summary(self):
        parts = f"{self.points} points"
        if self.deformed != [""]:
            parts += f" in {self.pieces} piece{'s' if self.pieces != 1 else ''}"
        if self.frames > 1:
            parts += f", {self.frames} frames"
        extra = "".join(f"; {x}" for x in (self.description,
                                           f"{len(self.skipped)} skipped" if self.skipped
                                           else "") if x)
        return (f"{self.input} -> {self.output}: {parts}, {self.mode} MLS at "
                f"T={self.temperature:g}; max displacement {self.max_displacement:.4g}, "
                f"control points within {self.control_point_error:.3g} of their targets "
                f"(largest target offset {self.target_displacement:.3g}){extra}, "
                f"{self.seconds:.2f} s")


def control_point_error(rig, targets, temperature, mode):
    """Max distance between MLS applied at the rig's control points and their targets."""
    q = rig.targets(targets)
    w = rig.weights(rig.control_points, temperature)
    moved = mls.deform(rig.control_points, w, rig.control_points, q, mode=mode)
    return float(np.linalg.norm(moved - q, axis=1).max())


def deform_points(rig, points, targets, temperature=None, mode=None):
    """Deform an (n, 3) array; returns (deformed (n, 3), linear maps (n, 3, 3))."""
    return rig.deform(points, targets, temperature=temperature, mode=mode, return_transforms=True)


def _max_distance(a, b, block=1 << 16):
    """max |a - b| over rows of two (n, 3) arrays (n > 0), in blocks (bounded memory)."""
    return max(float(np.linalg.norm(a[lo:lo + block] - b[lo:lo + block], axis=1).max())
               for lo in range(0, len(a), block))


def _frame_list(rig, targets, frames, path):
    if (targets is None) == (frames is None):
        raise UsageError("give either targets or frames")
    if frames is None:
        return [(None, rig.targets(targets))]
    frame_list = [(float(tc), rig.targets(tg)) for tc, tg in frames]
    if not frame_list:
        raise ControlPointError(f"{path}: the animation has no frames")
    return frame_list


def _solve(rig, sample, w, q, t, mode):
    """(moved, maps) of one sample, the maps as its ``needs`` says (:class:`.formats.Needs`)."""
    needs, threads = sample.needs.what, rig.threads or None
    if needs == "points":  # solved in accept, for the points it asks for (the weights stay)
        moved = mls.deform(sample.points, w, rig.control_points, q, mode=mode, threads=threads)
        return moved, mls.PointMaps(sample.points, w, rig.control_points, q, mode=mode,
                                    threads=threads)
    if needs == "nothing":
        return mls.deform(sample.points, w, rig.control_points, q, mode=mode,
                          threads=threads), None
    moved, maps = mls.deform(sample.points, w, rig.control_points, q, mode=mode,
                             return_transforms=True, threads=threads)
    if needs == "jacobian":  # no faces to refit from: follow the Jacobian
        maps = jacobian_maps(sample.points, sample.needs.normals,
                             lambda x: rig.deform(x, q, temperature=t, mode=mode),
                             maps, difference_step(sample.points))
    return moved, maps


def deform_asset(rig, asset, output, targets=None, frames=None, temperature=None, mode=None,
                 force=False, read_seconds=0.0, require_source_asset=False, weights=None,
                 write=True):
    """Deform an opened asset (:func:`neuralmls.runtime.formats.open_asset`) and write
    ``output`` in the same format.

    targets : (k, 3) or {name: xyz} - one static deformation; or
    frames : [(time code, targets)] - one time sample per frame (formats that animate)
    force : allow ``output`` to replace the asset's own file (never the rig or a layer
        it references)
    read_seconds : time already spent opening the asset (reported as part of "read")
    require_source_asset : an asset that is not the rig's source asset (its fingerprint:
        point count and positions) is an AssetError, nothing written; otherwise a warning
        (a rig trained on a proxy deforms its high-resolution twin)
    weights : callable(sample, temperature) -> (m, k) weights (a shot's per-piece cache,
        :class:`neuralmls.runtime.shot.PieceWeights`); None: ``rig.weights``
    write : False leaves the results in the asset, unwritten (a shot's chunk of frames)
    returns : DeformReport (``stages``: seconds spent reading, in the weights, in MLS and
        writing)
    """
    start = time.perf_counter()
    fmt = asset.format
    fmt.check_output(output)
    check_options(fmt, None, path=asset.path, animate=frames is not None)
    t = check_temperature(rig.default_temperature if temperature is None else temperature)
    mode = rig.default_mode if mode is None else mode
    if mode not in mls.MODES:
        raise UsageError(f"unknown mode {mode!r} (one of {', '.join(mls.MODES)})")
    frame_list = _frame_list(rig, targets, frames, asset.path)
    check_outputs([output], asset.inputs() + ([rig.path] if rig.path else []),
                  replaceable=[asset.path] if force else [])
    read_warnings = list(asset.warnings)
    if require_source_asset:
        why = rig.source_mismatch(asset.points)
        if why is not None:
            raise AssetError(f"{asset.path}: not the rig's source asset ({why}); refused by "
                             "--require-source-asset")
    fingerprint = (rig.fingerprint_warnings(asset.points, label=str(asset.path))
                   if len(asset.points) else [])
    stages = dict.fromkeys(("read", "weights", "mls", "write"), 0.0)
    stages["read"] = read_seconds
    max_disp = _deform_frames(rig, asset, frame_list, t, mode, weights, stages)
    clock = time.perf_counter
    info = {"rig_sha256": rig.sha256, "rig": os.path.basename(rig.path or ""),
            "temperature": t, "mode": mode, "frames": len(frame_list),
            "times": [tc for tc, _ in frame_list if tc is not None]}
    t0 = clock()
    notes = asset.write(output, info) if write else []
    stages["write"] += clock() - t0
    return DeformReport(
        input=str(asset.path), output=str(output), format=fmt.name, points=len(asset.points),
        pieces=len(asset.pieces), frames=len(frame_list), mode=mode, temperature=t,
        max_displacement=max_disp,
        control_point_error=max(control_point_error(rig, q, t, mode) for _, q in frame_list),
        target_displacement=max(float(np.linalg.norm(q - rig.control_points, axis=1).max())
                                for _, q in frame_list),
        seconds=time.perf_counter() - start + read_seconds,
        warnings=read_warnings + fingerprint + asset.warnings[len(read_warnings):],
        notes=notes, deformed=list(asset.pieces), skipped=[list(s) for s in asset.skipped],
        details=asset.details(), description=asset.describe(),
        stages={k: round(v, 4) for k, v in stages.items()})


def _deform_frames(rig, asset, frame_list, t, mode, weights, stages):
    """Every sample of every frame: weights, MLS, handed back to the asset; adds the
    seconds spent to ``stages`` and returns the largest displacement of a point."""
    clock = time.perf_counter
    max_disp = 0.0
    for tc, q in frame_list:
        samples = asset.samples(tc)
        while True:
            t0 = clock()
            sample = next(samples, None)
            t1 = clock()
            stages["read"] += t1 - t0
            if sample is None:
                break
            w = (rig.weights(sample.points, t, shared=True) if weights is None  # read only
                 else weights(sample, t))
            t2 = clock()
            moved, maps = _solve(rig, sample, w, q, t, mode)
            del w
            t3 = clock()
            sample.accept(moved, maps)
            if len(moved):
                max_disp = max(max_disp, _max_distance(moved, sample.points))
            del moved, maps  # (the lazy maps hold the weights) before the next sample's
            stages["weights"] += t2 - t1
            stages["mls"] += t3 - t2
            stages["write"] += clock() - t3
    return max_disp


def deform(rig, asset_path, targets=None, output=None, temperature=None, mode=None,
           force=False, frames=None, options=None, require_source_asset=False):
    """Open ``asset_path`` (any registered format) and :func:`deform_asset` it: the one way
    to deform a file.

    targets : (k, 3) or {name: xyz} - one static deformation; or
    frames : [(time code, targets)] - one time sample per frame (formats that animate)
    options : AssetOptions (the scene options the asset's format declares: prims,
        purposes, instancing, flatten)
    require_source_asset : refuse an asset that is not the rig's source asset
    returns : DeformReport
    """
    if output is None:
        raise UsageError("deform: an output path is needed")
    fmt = format_for(asset_path)
    fmt.check_output(output)
    # before anything is read: the output may be neither the asset nor the rig
    check_outputs([output], [asset_path] + ([rig.path] if rig.path else []),
                  replaceable=[asset_path] if force else [])
    t0 = time.perf_counter()
    asset = fmt.open(asset_path, options or AssetOptions())
    return deform_asset(rig, asset, output, targets=targets, frames=frames,
                        temperature=temperature, mode=mode, force=force,
                        read_seconds=time.perf_counter() - t0,
                        require_source_asset=require_source_asset)


deform_file = deform  # the name services and scripts have used


def deform_obj(rig, path, targets, output, temperature=None, mode=None, force=False):
    """Deprecated alias of :func:`deform` (which takes every format)."""
    warnings.warn("deform_obj is deprecated; use deform (every format)", DeprecationWarning,
                  stacklevel=2)
    return deform(rig, path, targets, output, temperature=temperature, mode=mode, force=force)


def deform_usd(rig, path, targets=None, output=None, temperature=None, mode=None,
               frames=None, flatten=False, prims=None, purposes=None, instancing="transform",
               force=False):
    """Deprecated alias of :func:`deform` with the stage's options given one by one
    (``options=AssetOptions(prims=..., purposes=..., instancing=..., flatten=...)``)."""
    warnings.warn("deform_usd is deprecated; use deform(..., options=AssetOptions(...))",
                  DeprecationWarning, stacklevel=2)
    options = AssetOptions(prims=tuple(prims) if prims else None,
                           purposes=tuple(purposes) if purposes else None,
                           instancing=instancing, flatten=bool(flatten))
    return deform(rig, path, targets, output, temperature=temperature, mode=mode,
                  force=force, frames=frames, options=options)
