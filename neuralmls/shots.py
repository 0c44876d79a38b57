"""Shots: the services of ``neuralmls controls`` and ``deform --controls`` (also used by
batch ``shot:`` jobs), as functions over paths.

    summary = shots.write_controls("teapot.rig", "controls.usda")
    report = shots.deform_shot(rig, "shot.usda", "out.usda", controls="anim.usda",
                               frames=(1, 48), clips=12)

The frames go through the one deform loop (:mod:`neuralmls.runtime.shot`).
"""

import time
from pathlib import Path

from neuralmls.runtime.errors import UsageError

# A rig trained on a mesh file (OBJ, PLY, ...) has no unit of its own: its controls say 1 m.
MESH_FILE_METERS_PER_UNIT = 1.0


def rig_stage_space(rig, stage=None):
    """The StageSpace the rig's controls are written in: ``stage``'s (a USD path), else
    Y up, in metres for a rig trained on a mesh file, else USD's fallback unit."""
    from neuralmls.runtime.formats.usd_controls import StageSpace
    from neuralmls.runtime.formats.usd_stage import open_stage
    if stage is not None:
        return StageSpace.of(open_stage(stage))
    if rig.space == "world":
        return StageSpace()
    return StageSpace("Y", MESH_FILE_METERS_PER_UNIT)


def write_controls(rig_path, output, stage=None, expect_sha256=None):
    """Write the controls layer of a rig; returns a summary dict."""
    from neuralmls.runtime import Rig
    from neuralmls.runtime.formats.usd_controls import write_controls as write
    rig = Rig.load(rig_path, cache=False, expect_sha256=expect_sha256)
    space = rig_stage_space(rig, stage)
    scope = write(output, rig.names, rig.control_points, rig.sha256, Path(rig_path).name,
                  space=space, rig_space=rig.space)
    return {"controls": rig.k, "scope": scope, "output": str(output), "rig_sha256": rig.sha256,
            "up_axis": space.up_axis, "meters_per_unit": space.meters_per_unit}


def deform_shot(rig, asset, output, controls=None, frames=None, clips=None, temperature=None,
                mode=None, options=None, force=False):
    """Deform the shot ``asset`` (a USD stage) at every frame of the rig's animated control
    prims (``controls``: a USD file; None: the shot's own composed stage) and write
    ``output`` (time samples, or value clips of ``clips`` frames; a ``.usdz`` output: a
    flattened package). frames : (A, B) inclusive or None. Returns the DeformReport."""
    from neuralmls.runtime.atomic_io import check_outputs
    from neuralmls.runtime.shot import deform_shot as run, open_shot, shot_frames
    if clips is not None and options is not None and options.flatten:
        raise UsageError("--clips and --flatten do not go together: clips keep each frame "
                         "range in its own layer")
    if clips is not None and str(output).lower().endswith(".usdz"):
        raise UsageError(f"{output}: a .usdz package holds one flattened layer; drop --clips")
    check_outputs([output], [asset] + ([controls] if controls else []) +
                  ([rig.path] if rig.path else []), replaceable=[asset] if force else [])
    t0 = time.perf_counter()
    shot = open_shot(asset, options)
    frame_list = shot_frames(rig, shot, controls, frames)
    return run(rig, shot, output, frame_list, clips=clips, temperature=temperature, mode=mode,
               force=force, read_seconds=time.perf_counter() - t0)
