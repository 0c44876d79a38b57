"""Shots: a USD stage deformed at every frame of animated control prims.

    controls (USD prims, keyed in any DCC) -> [(time code, targets)] per frame
    -> the one deform loop (:func:`neuralmls.runtime.deform.deform_asset`, as ``--animate``)
    -> time-sampled points, normals, extents in one layer, or value clips (``clips=N``)

The stage is opened once; each piece's weights are computed once and kept
(:class:`PieceWeights`), so a frame costs its MLS, normals and write. With clips, each
chunk of N frames goes to its own clip layer as soon as it is done and leaves memory
(peak memory does not grow with the shot's length); chunks can be deformed by separate
processes (batch ``shot:`` jobs) and assembled when all are written
(:func:`assemble_clips`).
"""

import time
from pathlib import Path

import numpy as np

from .atomic_io import check_outputs
from .deform import deform_asset
from .errors import UsageError
from .formats import AssetOptions, format_for
from .formats.usd.clips import (ROOT_METADATA, ClipFiles, chunks, clear_time_samples, clip_roots,
                                take_clip, write_manifest, write_root)
from .formats.usd.controls import StageSpace, control_frames


class PieceWeights:
    """The deform loop's weights for a shot: each piece's (m, k) weights computed once at
    its rest points and reused while those points stay the same (they do for a shot of
    a static rest pose; a piece whose rest points change gets new weights)."""

    def __init__(self, rig):
        self.rig = rig
        self._kept = {}  # piece -> (temperature, rest points, weights)
        self.computed = 0

    def __call__(self, sample, temperature):
        kept = self._kept.get(sample.piece)
        if kept is not None and kept[0] == temperature and kept[1].shape == sample.points.shape \
                and np.array_equal(kept[1], sample.points):
            return kept[2]
        w = self.rig.weights(sample.points, temperature, shared=True)
        self._kept[sample.piece] = (temperature, np.array(sample.points, copy=True), w)
        self.computed += 1
        return w


def open_shot(asset_path, options=None):
    """The shot's stage as an asset; UsageError for a file that is not USD."""
    fmt = format_for(asset_path)
    if fmt.name != "usd" or not fmt.animates:
        raise UsageError(f"{asset_path}: shots (--controls) need a USD stage, not a "
                         f"{fmt.name} file")
    return fmt.open(asset_path, options or AssetOptions())


def shot_frames(rig, asset, controls=None, frames=None):
    """[(time code, (k, 3) targets)] of the shot: the rig's control prims in ``controls``
    (a USD file) or, None, on the shot's own composed stage, at every frame of
    ``frames`` (A, B) or of the controls' range; in the shot stage's space."""
    source = asset.source if controls is None else controls
    return control_frames(source, rig.names, rig.sha256, StageSpace.of(asset.source),
                          frames=frames, where=None if controls is not None else asset.path)


def clip_outputs(output, frame_list, clips):
    """(ClipFiles, chunks of frame times) of a clipped output."""
    if clips < 1:
        raise UsageError(f"--clips must be >= 1, got {clips}")
    files = ClipFiles(Path(output))
    return files, chunks([tc for tc, _ in frame_list], clips)


def deform_shot(rig, asset, output, frame_list, clips=None, temperature=None, mode=None,
                force=False, read_seconds=0.0, require_source_asset=False):
    """Deform every frame of a shot and write ``output``: one layer of time samples, or,
    with ``clips`` = N, value clips of N frames each (see
    :mod:`neuralmls.runtime.formats.usd.clips`). Returns the DeformReport (of the whole
    shot; with clips its ``details`` name the files)."""
    weights = PieceWeights(rig)
    if clips is None:
        report = deform_asset(rig, asset, output, frames=frame_list, temperature=temperature,
                              mode=mode, force=force, read_seconds=read_seconds,
                              weights=weights, require_source_asset=require_source_asset)
        report.details["weights_computed"] = weights.computed
        return report
    if require_source_asset and rig.source_mismatch(asset.points) is not None:
        from .errors import AssetError
        raise AssetError(f"{asset.path}: not the rig's source asset "
                         f"({rig.source_mismatch(asset.points)}); refused by --require-source-asset")
    files, frame_chunks = clip_outputs(output, frame_list, clips)
    check_outputs([files.root, files.topology, files.manifest], asset.inputs(),
                  replaceable=[asset.path] if force else [])
    start = time.perf_counter()
    by_time = dict(frame_list)
    reports = []
    for i, chunk in enumerate(frame_chunks):
        reports.append(deform_chunk(rig, asset, files, [(t, by_time[t]) for t in chunk],
                                    weights, temperature, mode, topology=i == 0))
    report = assemble_clips(rig, asset, files, frame_chunks, reports[0])
    report.frames = len(frame_list)
    report.max_displacement = max(r.max_displacement for r in reports)
    report.control_point_error = max(r.control_point_error for r in reports)
    report.target_displacement = max(r.target_displacement for r in reports)
    for key in report.stages:
        report.stages[key] = round(sum(r.stages[key] for r in reports), 4)
    report.seconds = time.perf_counter() - start + read_seconds
    report.details["weights_computed"] = weights.computed
    return report


def deform_chunk(rig, asset, files, frame_list, weights=None, temperature=None, mode=None,
                 topology=False):
    """Deform one chunk of frames into its clip layer (written atomically); with
    ``topology``, also write the topology layer (the first chunk does). Returns the
    chunk's DeformReport."""
    weights = weights or PieceWeights(rig)
    first, last = frame_list[0][0], frame_list[-1][0]
    clip = files.clip(first, last)
    report = deform_asset(rig, asset, clip, frames=frame_list, temperature=temperature,
                          mode=mode, weights=weights, write=False)
    take_clip(asset.layer, clip)
    if topology:
        report.notes = _write_topology_layer(rig, asset, files, report)
    report.output = str(clip)
    return report


def _write_topology_layer(rig, asset, files, report):
    info = {"rig_sha256": rig.sha256, "rig": Path(rig.path or "").name,
            "temperature": report.temperature, "mode": report.mode, "frames": report.frames,
            "times": []}
    return asset.write(files.topology, info)


def write_topology(rig, asset, files, frame_list, temperature=None, mode=None):
    """The topology layer alone (a batch shot's, once its chunks are written elsewhere):
    the override layer of the first frame without its time samples."""
    report = deform_asset(rig, asset, files.topology, frames=frame_list[:1],
                          temperature=temperature, mode=mode, write=False)
    clear_time_samples(asset.layer)
    return _write_topology_layer(rig, asset, files, report)


def assemble_clips(rig, asset, files, frame_chunks, report=None):
    """The clip manifest and the root layer, once every chunk's clip layer is written."""
    clip_paths = [files.clip(c[0], c[-1]) for c in frame_chunks]
    missing = [str(p) for p in clip_paths if not p.is_file()]
    if missing:
        raise UsageError(f"{files.root}: {len(missing)} clip layer(s) missing, e.g. {missing[0]}")
    roots = clip_roots(asset.pieces)
    write_manifest(files, clip_paths, roots)
    root_layer = asset.source.GetRootLayer().pseudoRoot
    metadata = {k: root_layer.GetInfo(k) for k in ROOT_METADATA if root_layer.HasInfo(k)}
    info = {"rig_sha256": rig.sha256, "rig": Path(rig.path or "").name,
            "frames": sum(len(c) for c in frame_chunks)}
    write_root(files, frame_chunks, roots, metadata, info)
    if report is not None:
        report.output = str(files.root)
        report.description = f"value clips: {len(frame_chunks)} clip layer(s)"
        report.details.update({"clips": len(frame_chunks), "clip_folder": str(files.folder),
                               "topology": str(files.topology), "manifest": str(files.manifest)})
        report.notes = list(report.notes) + [
            f"value clips: {len(frame_chunks)} clip layer(s) in {files.folder}, manifest "
            f"{files.manifest.name}, topology {files.topology.name}"]
    return report
