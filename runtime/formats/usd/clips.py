"""A deformed shot as USD value clips (``deform --clips N``).

Files, for an output ``shot_out.usda``::

    shot_out.usda                  root layer: sublayers the topology layer, and on each
                                   root prim holding deformed prims, the clip set
                                   (UsdClipsAPI: assetPaths, primPath, active, times,
                                   manifestAssetPath) -- a few hundred bytes
    shot_out.topology.usda         the override layer without its time samples: what does
                                   not change per frame (sublayers the input)
    shot_out.manifest.usda         the clip manifest (UsdClipsAPI.GenerateClipManifestFromLayers)
    shot_out.clips/frames_A_B.usdc one crate layer per N frames: only the time samples
                                   (points, normals, extents, ...) of frames A..B

Clip times map stage time to clip time one to one, so each frame's values are the ones
an unclipped output authors at the same time code: flattened, both stages hold the same
bits at every frame. A player loads only the clips of the frames it shows. Every file is
written atomically; the root layer last.
"""

import os
from dataclasses import dataclass
from pathlib import Path

from ...errors import OutputError
from .layer import export_layer
from .stage import _pxr

CLIP_SET = "default"
CLIP_SUFFIX = ".usdc"
ROOT_METADATA = ("upAxis", "metersPerUnit", "timeCodesPerSecond", "framesPerSecond",
                 "defaultPrim", "kilogramsPerUnit")


@dataclass(frozen=True)
class ClipFiles:
    """The paths of a clipped output (see the module docstring)."""

    root: Path

    @property
    def topology(self):
        return self.root.with_name(f"{self.root.stem}.topology{_layer_suffix(self.root)}")

    @property
    def manifest(self):
        return self.root.with_name(f"{self.root.stem}.manifest{_layer_suffix(self.root)}")

    @property
    def folder(self):
        return self.root.with_name(f"{self.root.stem}.clips")

    def clip(self, first, last):
        return self.folder / f"frames_{_frame(first)}_{_frame(last)}{CLIP_SUFFIX}"


def _layer_suffix(path):
    return path.suffix if path.suffix.lower() in (".usda", ".usdc", ".usd") else ".usda"


def _frame(t):
    return f"{int(t)}" if float(t).is_integer() else f"{float(t):g}".replace(".", "p")


def chunks(times, n):
    """Consecutive runs of ``n`` frame times: [[t, ...], ...]."""
    return [list(times[i:i + n]) for i in range(0, len(times), n)]


def _time_sampled(layer):
    """Paths of the attribute specs of ``layer`` that hold time samples."""
    _, Sdf, _, _, _, _ = _pxr()
    out = []

    def visit(path):
        if path.IsPropertyPath() and layer.GetNumTimeSamplesForPath(path):
            out.append(path)
    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return out


def take_clip(layer, path):
    """Move the time samples of ``layer`` (the override layer of a chunk of frames) into
    a new clip layer written atomically at ``path``; ``layer`` keeps every other opinion,
    so the next chunk starts from the same topology. Returns the number of attributes."""
    _, Sdf, _, _, _, _ = _pxr()
    clip = Sdf.Layer.CreateAnonymous(Path(path).name)
    paths = _time_sampled(layer)
    with Sdf.ChangeBlock():
        for attr_path in paths:
            src = layer.GetAttributeAtPath(attr_path)
            prim = Sdf.CreatePrimInLayer(clip, attr_path.GetPrimPath())
            dst = Sdf.AttributeSpec(prim, attr_path.name, src.typeName, src.variability)
            for t in layer.ListTimeSamplesForPath(attr_path):
                clip.SetTimeSample(attr_path, t, layer.QueryTimeSample(attr_path, t))
            del dst
    export_layer(clip, path, "clip layer", make_folder=True)
    clear_time_samples(layer, paths)
    return len(paths)


def clear_time_samples(layer, paths=None):
    """Erase the time samples of ``layer`` (all attributes, or ``paths``)."""
    _, Sdf, _, _, _, _ = _pxr()
    with Sdf.ChangeBlock():
        for attr_path in _time_sampled(layer) if paths is None else paths:
            layer.GetAttributeAtPath(attr_path).ClearInfo("timeSamples")


def clip_roots(prim_paths):
    """The root prims (``/A`` of ``/A/B/C``) holding the deformed prims, sorted."""
    return sorted({"/" + p.strip("/").split("/")[0] for p in prim_paths if p.strip("/")})


def write_manifest(files, clip_paths, roots):
    """The clip manifest of the clip layers, for every clip root, written atomically.

    The manifest is generated (UsdClipsAPI.GenerateClipManifestFromLayers) from the first
    clip layer and from any other that holds an attribute the first does not, each clip
    layer opened alone in turn: a long shot's clips are never all open at once."""
    _, Sdf, _, Usd, _, _ = _pxr()
    sources, seen = [], None
    for p in clip_paths:
        layer = Sdf.Layer.FindOrOpen(str(p))
        if layer is None:
            raise OutputError(f"{p}: clip layer missing or unreadable")
        attrs = set(_time_sampled(layer))
        if seen is None or not attrs <= seen:
            sources.append(str(p))
            seen = attrs if seen is None else seen | attrs
        del layer
    layers = [Sdf.Layer.FindOrOpen(p) for p in sources]
    manifest = Sdf.Layer.CreateAnonymous(files.manifest.name)
    for root in roots:
        part = Usd.ClipsAPI.GenerateClipManifestFromLayers(layers, Sdf.Path(root))
        for spec in part.rootPrims:
            Sdf.CopySpec(part, spec.path, manifest, spec.path)
    export_layer(manifest, files.manifest, "clip manifest", make_folder=True)


def write_root(files, frame_chunks, roots, metadata, info):
    """The small root layer: sublayers the topology layer and authors, through
    UsdClipsAPI, one clip set on each root prim. ``frame_chunks``: the frames of each
    clip, in order; ``metadata``: layer metadata to copy (ROOT_METADATA keys).

    The clip sets are authored on a scratch stage with absolute paths (files that exist:
    nothing resolves against the working folder), then written relative to the root's
    folder on a detached copy."""
    _, Sdf, _, Usd, _, _ = _pxr()
    from pxr import UsdUtils
    folder = files.root.resolve().parent
    scratch = Sdf.Layer.CreateAnonymous("neuralmls_clips.usda")
    stage = Usd.Stage.Open(scratch, Usd.Stage.LoadNone)
    absolute = lambda p: Path(p).resolve().as_posix()  # noqa: E731
    assets = [Sdf.AssetPath(absolute(files.clip(c[0], c[-1]))) for c in frame_chunks]
    active = [(float(c[0]), float(i)) for i, c in enumerate(frame_chunks)]
    first, last = float(frame_chunks[0][0]), float(frame_chunks[-1][-1])
    times = [(first, first), (last, last)] if last > first else [(first, first)]
    for root in roots:
        clips = Usd.ClipsAPI(stage.OverridePrim(root))
        clips.SetClipAssetPaths(assets, CLIP_SET)
        clips.SetClipPrimPath(root, CLIP_SET)
        clips.SetClipActive(active, CLIP_SET)
        clips.SetClipTimes(times, CLIP_SET)
        clips.SetClipManifestAssetPath(Sdf.AssetPath(absolute(files.manifest)), CLIP_SET)
    layer = Sdf.Layer.CreateAnonymous(files.root.name)
    layer.TransferContent(scratch)
    del stage
    mine = {absolute(files.manifest)} | {a.path for a in assets}
    UsdUtils.ModifyAssetPaths(layer, lambda p: Path(os.path.relpath(p, folder)).as_posix()
                              if p in mine else p)
    layer.subLayerPaths.append(Path(os.path.relpath(files.topology.resolve(), folder)).as_posix())
    for key in ROOT_METADATA:
        if key in metadata:
            layer.pseudoRoot.SetInfo(key, metadata[key])
    layer.startTimeCode, layer.endTimeCode = first, last
    layer.customLayerData = {"neuralmls": dict(info, clips=len(frame_chunks))}
    export_layer(layer, files.root, "root layer", make_folder=True)
    return layer
