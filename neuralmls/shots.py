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
    from neuralmls.runtime.formats.usd.controls import StageSpace
    from neuralmls.runtime.formats.usd.stage import open_stage
    if stage is not None:
        return StageSpace.of(open_stage(stage))
    if rig.space == "world":
        return StageSpace()
    return StageSpace("Y", MESH_FILE_METERS_PER_UNIT)


def write_controls(rig_path, output, stage=None, expect_sha256=None):
    """Write the controls layer of a rig; returns a summary dict."""
    from neuralmls.runtime import Rig
    from neuralmls.runtime.formats.usd.controls import write_controls as write
    rig = Rig.load(rig_path, cache=False, expect_sha256=expect_sha256)
    space = rig_stage_space(rig, stage)
    scope = write(output, rig.names, rig.control_points, rig.sha256, Path(rig_path).name,
                  space=space, rig_space=rig.space)
    return {"controls": rig.k, "scope": scope, "output": str(output), "rig_sha256": rig.sha256,
            "up_axis": space.up_axis, "meters_per_unit": space.meters_per_unit}


def deform_shot(rig, asset, output, controls=None, frames=None, clips=None, temperature=None,
                mode=None, options=None, force=False, require_source_asset=False):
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
               force=force, read_seconds=time.perf_counter() - t0,
               require_source_asset=require_source_asset)


def _shot_options(spec):
    from .service import asset_options
    return asset_options(spec.get("prim"), spec.get("purpose"), spec.get("instancing", "transform"))


def deform_shot_chunk(rig, spec):
    """A batch chunk job: the frames ``spec["frames"]`` [A, B] of the shot into their clip
    layer ``spec["clip"]`` (atomic). Returns the chunk's DeformReport."""
    from neuralmls.runtime.formats.usd.clips import ClipFiles
    from neuralmls.runtime.shot import deform_chunk, open_shot, shot_frames
    asset = open_shot(spec["asset"], _shot_options(spec))
    frame_list = shot_frames(rig, asset, spec.get("controls"), tuple(spec["frames"]))
    files = ClipFiles(Path(spec["output"]))
    if str(files.clip(frame_list[0][0], frame_list[-1][0])) != str(spec["clip"]):
        raise UsageError(f"{spec['clip']}: the controls' frames are not the job's")
    return deform_chunk(rig, asset, files, frame_list, temperature=spec.get("temperature"),
                        mode=spec.get("mode"))


def assemble_shot(rig, spec):
    """A batch shot job, once its chunks are done: the topology layer (from the first
    frame), the clip manifest and the root layer."""
    from neuralmls.runtime.formats.usd.clips import ClipFiles, chunks
    from neuralmls.runtime.shot import assemble_clips, open_shot, shot_frames, write_topology
    asset = open_shot(spec["asset"], _shot_options(spec))
    a, b = spec["frames"]
    files = ClipFiles(Path(spec["output"]))
    first = shot_frames(rig, asset, spec.get("controls"), (a, a))
    write_topology(rig, asset, files, first, temperature=spec.get("temperature"),
                   mode=spec.get("mode"))
    frame_chunks = chunks([float(t) for t in range(a, b + 1)], spec["clips"])
    return assemble_clips(rig, asset, files, frame_chunks)
