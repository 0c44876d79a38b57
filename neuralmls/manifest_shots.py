"""Batch ``shot:`` jobs (see :mod:`neuralmls.manifest`): a USD shot deformed at every frame
of animated control prims, as value clips, split into chunk jobs Dask spreads over its
workers::

    - shot: {rig: rigs/teapot.rig, asset: shots/teapot.usda, controls: shots/anim.usda,
             frames: "1:200", clips: 10, output: out/teapot_shot.usda}

- ``controls``: the USD file of the animated control prims (``neuralmls controls``);
  left out, they are read from the shot's own composed stage.
- ``frames``: ``"A:B"`` (quoted: YAML reads 1:20 as a base-60 number) or ``[A, B]``,
  inclusive; left out, the controls' time-code range.
- ``clips``: frames per clip layer (default 10). Each clip layer is one chunk job (one
  report row, its own completion record, written atomically); the shot job itself
  writes the topology layer, the clip manifest and the root layer once every chunk is
  done, and reruns when any chunk's layer changed.
"""

from pathlib import Path

from neuralmls.runtime.errors import NeuralMLSError, UsageError

from .manifest_checks import ManifestError

CHUNK = "shot-chunk"
SHOT_FIELDS = {"rig", "asset", "controls", "frames", "clips", "output", "temperature", "mode",
               "prim", "purpose", "instancing", "rig_sha256"}
DEFAULT_CLIP_FRAMES = 10
SHOT_SUFFIXES = (".usd", ".usda", ".usdc")


def _frames(value, where):
    from neuralmls.runtime.formats.usd.controls import parse_frames
    if isinstance(value, list) and len(value) == 2 and all(
            isinstance(v, int) and not isinstance(v, bool) for v in value):
        value = f"{value[0]}:{value[1]}"
    if not isinstance(value, str):
        raise ManifestError(f"{where}.frames: write \"A:B\" in quotes or [A, B], got {value!r}")
    try:
        return list(parse_frames(value))
    except UsageError as exc:
        raise ManifestError(f"{where}.frames: {exc}") from None


def _range_of(path, where):
    """[A, B]: the authored time-code range of the stage at ``path`` (whole frames)."""
    import math

    from neuralmls.runtime.formats.usd.stage import open_stage
    try:
        stage = open_stage(path)
    except NeuralMLSError as exc:
        raise ManifestError(f"{where}.controls: {exc}") from None
    if not stage.HasAuthoredTimeCodeRange():
        raise ManifestError(f"{where}.frames: {path} authors no time-code range; give "
                            "frames: \"A:B\"")
    return [math.ceil(stage.GetStartTimeCode()), math.floor(stage.GetEndTimeCode())]


def resolve_shot(spec, where, base, roots):
    """Check and complete a shot job's spec in place: ``controls`` absolute, ``frames``
    [A, B], ``clips`` N, ``clip_files`` (one per chunk). roots : folders the controls
    must be inside (None: anywhere)."""
    from neuralmls.runtime.formats import format_for
    from neuralmls.runtime.formats.usd.clips import ClipFiles, chunks
    if format_for(spec["asset"]).name != "usd":
        raise ManifestError(f"{where}.asset: shots need a USD stage, got {spec['asset']}")
    if Path(spec["output"]).suffix.lower() not in SHOT_SUFFIXES:
        raise ManifestError(f"{where}.output: a shot's root layer is .usd, .usda or .usdc")
    if "controls" in spec:
        if not isinstance(spec["controls"], str) or not spec["controls"]:
            raise ManifestError(f"{where}.controls must be a path string")
        p = Path(spec["controls"])
        spec["controls"] = str(p if p.is_absolute() else Path(base) / p)
        if roots is not None and not any(
                Path(spec["controls"]).resolve().is_relative_to(Path(r)) for r in roots):
            raise ManifestError(f"{where}.controls: {spec['controls']} is outside the manifest's "
                                "folder (set allow_outside_paths: true to permit)")
        if not Path(spec["controls"]).is_file():
            raise ManifestError(f"{where}.controls: {spec['controls']} not found")
    clips = spec.get("clips", DEFAULT_CLIP_FRAMES)
    if isinstance(clips, bool) or not isinstance(clips, int) or clips < 1:
        raise ManifestError(f"{where}.clips: frames per clip layer, a whole number >= 1, got "
                            f"{clips!r}")
    spec["clips"] = clips
    spec["frames"] = (_frames(spec["frames"], where) if "frames" in spec
                      else _range_of(spec.get("controls", spec["asset"]), where))
    files = ClipFiles(Path(spec["output"]))
    a, b = spec["frames"]
    spec["clip_files"] = [str(files.clip(c[0], c[-1])) for c in chunks(list(range(a, b + 1)),
                                                                        clips)]


def shot_parts(spec):
    """The chunk jobs' specs of a resolved shot spec: one per clip layer."""
    from neuralmls.runtime.formats.usd.clips import chunks
    a, b = spec["frames"]
    common = {k: v for k, v in spec.items() if k not in ("clip_files", "frames")}
    return [dict(common, frames=[c[0], c[-1]], clip=clip)
            for c, clip in zip(chunks(list(range(a, b + 1)), spec["clips"]), spec["clip_files"],
                               strict=True)]


def shot_inputs(kind, spec):
    """The input files of a shot or chunk job beyond its rig and asset."""
    if kind not in ("shot", CHUNK):
        return []
    return ([spec["controls"]] if spec.get("controls") else []) + shot_dependencies(kind, spec)


def shot_dependencies(kind, spec):
    """The files a shot job reads that its chunk jobs write: the clip layers."""
    return list(spec["clip_files"]) if kind == "shot" else []
