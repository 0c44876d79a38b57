"""Control points as USD prims: written for a DCC to animate, read back frame by frame.

Layout (``write_controls``)::

    /NeuralMLS                      Scope
      /<rig>                        Scope, ``neuralmls:rigSha256`` = the rig's digest
        /<safe name>                Xform, translate = rest position (rig space),
                                    ``neuralmls:name`` = the control point's own name

Each prim's name is ``Tf.MakeValidIdentifier`` of the control point's name; two names
that become the same identifier are refused. The layer's ``customLayerData["neuralmls"]``
holds the rig's digest, file name and space; ``upAxis`` and ``metersPerUnit`` say the
space's axes and unit.

Reading (``control_frames``) survives what DCCs do on the way through their USD import
and export: root prims renamed or wrapped (``/root/NeuralMLS/...``), custom attributes
and layer data dropped, another up axis, another unit. Controls are found by their
USD-safe names (the scope whose children match the most names); each one's world
position at a frame is its local-to-world transform's origin at that frame's time code,
resolved by USD (its own interpolation and held values), then converted from the
controls stage's upAxis/metersPerUnit to the target space's.

All refusals are ControlPointError with one line: a control prim missing or extra, a
name clash, a rig mismatch (a digest recorded in the file that is not the rig's).
"""

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import ControlPointError, UsageError
from .layer import export_layer
from .stage import _pxr, open_stage

SCOPE = "NeuralMLS"
NAME_ATTR = "neuralmls:name"
DIGEST_ATTR = "neuralmls:rigSha256"
LAYER_KEY = "neuralmls"
MAX_FRAMES = 1_000_000  # frames one shot may hold (a range is checked before it is made)


@dataclass(frozen=True)
class StageSpace:
    """The axes and unit of a stage's world space."""

    up_axis: str = "Y"  # "Y" or "Z"
    meters_per_unit: float = 0.01  # USD's fallback when a layer authors none

    @classmethod
    def of(cls, stage):
        _, _, _, _, UsdGeom, _ = _pxr()
        return cls(str(UsdGeom.GetStageUpAxis(stage)), float(UsdGeom.GetStageMetersPerUnit(stage)))


def safe_names(names):
    """The USD-safe prim name of each control-point name (list of str); ControlPointError
    when two names become the same identifier."""
    _, _, Tf, _, _, _ = _pxr()
    out, seen = [], {}
    for name in names:
        safe = Tf.MakeValidIdentifier(str(name))
        if safe in seen:
            raise ControlPointError(f"control points '{seen[safe]}' and '{name}' both become the "
                                    f"USD prim name '{safe}' (name clash); rename one")
        seen[safe] = name
        out.append(safe)
    return out


def scope_path(rig_name):
    """The controls' scope path for a rig file name: ``/NeuralMLS/<safe stem>``."""
    _, _, Tf, _, _, _ = _pxr()
    stem = Path(str(rig_name or "rig")).stem or "rig"
    return f"/{SCOPE}/{Tf.MakeValidIdentifier(stem)}"


def write_controls(path, names, positions, digest, rig_name, space=StageSpace(), rig_space=""):
    """Write a controls layer (see the module docstring) atomically.

    names : k str; positions : (k, 3) rest positions in the rig's space
    digest : the rig's digest; rig_name : its file name; space : StageSpace of the rig's
        space (written as the layer's upAxis and metersPerUnit)
    returns : the scope's prim path
    """
    Gf, Sdf, Tf, Usd, UsdGeom, _ = _pxr()
    safe = safe_names(names)
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    stage = Usd.Stage.CreateInMemory(Path(path).name)
    UsdGeom.SetStageUpAxis(stage, space.up_axis)
    UsdGeom.SetStageMetersPerUnit(stage, space.meters_per_unit)
    root = UsdGeom.Scope.Define(stage, f"/{SCOPE}")
    stage.SetDefaultPrim(root.GetPrim())
    scope = scope_path(rig_name)
    UsdGeom.Scope.Define(stage, scope).GetPrim().CreateAttribute(
        DIGEST_ATTR, Sdf.ValueTypeNames.String, custom=True).Set(digest)
    for name, prim_name, xyz in zip(names, safe, pos, strict=True):
        xf = UsdGeom.Xform.Define(stage, f"{scope}/{prim_name}")
        xf.AddTranslateOp().Set(Gf.Vec3d(*map(float, xyz)))
        xf.GetPrim().CreateAttribute(NAME_ATTR, Sdf.ValueTypeNames.String, custom=True).Set(name)
    layer = stage.GetRootLayer()
    layer.customLayerData = {LAYER_KEY: {"rig_sha256": digest, "rig": str(rig_name),
                                         "space": rig_space, "controls": len(safe),
                                         "up_axis": space.up_axis,
                                         "meters_per_unit": space.meters_per_unit}}
    layer.documentation = (f"NeuralMLS control points of {rig_name}: key these prims "
                           "(locators/empties), then 'neuralmls deform RIG SHOT --controls FILE'")
    export_layer(layer, path, "controls layer")
    return scope


# ----------------------------------------------------------------------------- reading
def _children_by_name(stage, wanted):
    """{parent path: {child name: prim}} of every prim whose name is in ``wanted``."""
    by_parent = {}
    for prim in stage.TraverseAll():
        if prim.GetName() in wanted:
            by_parent.setdefault(str(prim.GetParent().GetPath()), {})[prim.GetName()] = prim
    return by_parent


def find_controls(stage, names, digest, where):
    """The control prims of a rig on a composed stage, in control-point order.

    names : the rig's k control-point names; digest : the rig's digest
    Returns (scope path, [Usd.Prim] k). ControlPointError: none found, a control prim
    missing or extra, a name clash, a digest recorded for another rig.
    """
    _, _, _, _, UsdGeom, _ = _pxr()
    safe = safe_names(names)
    wanted = set(safe)
    by_parent = _children_by_name(stage, wanted)
    if not by_parent:
        raise ControlPointError(f"{where}: no control prims of this rig (prims named "
                                f"{', '.join(safe[:6])}{', ...' if len(safe) > 6 else ''}; "
                                "write them with 'neuralmls controls')")
    scope = max(sorted(by_parent), key=lambda p: len(by_parent[p]))
    found = by_parent[scope]
    missing = [s for s in safe if s not in found]
    if missing:
        raise ControlPointError(f"{where}: control prim(s) missing under {scope}: "
                                f"{', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''}")
    parent = stage.GetPrimAtPath(scope)
    extra = [c.GetName() for c in parent.GetAllChildren()
             if c.GetName() not in wanted and c.IsA(UsdGeom.Xformable)]
    if extra:
        raise ControlPointError(f"{where}: extra control prim(s) under {scope} that the rig "
                                f"does not have: {', '.join(extra[:10])}")
    for prim_name, name in zip(safe, names, strict=True):
        attr = found[prim_name].GetAttribute(NAME_ATTR)
        recorded = attr.Get() if attr and attr.HasValue() else None
        if recorded is not None and recorded != name:
            raise ControlPointError(f"{where}: {scope}/{prim_name} is control point "
                                    f"'{recorded}', not the rig's '{name}' (name clash)")
    recorded = _recorded_digest(stage, parent)
    if recorded is not None and recorded != digest:
        raise ControlPointError(f"{where}: controls of rig {recorded[:16]}..., not of this rig "
                                f"{digest[:16]}... (rig mismatch)")
    return scope, [found[s] for s in safe]


def _recorded_digest(stage, scope_prim):
    attr = scope_prim.GetAttribute(DIGEST_ATTR)
    if attr and attr.HasValue():
        return str(attr.Get())
    for layer in stage.GetLayerStack(includeSessionLayers=False):
        info = dict(layer.customLayerData).get(LAYER_KEY)
        if isinstance(info, dict) and "controls" in info and isinstance(info.get("rig_sha256"),
                                                                        str):  # a controls layer
            return info["rig_sha256"]
    return None


def _written_space(stage):
    """The StageSpace recorded by :func:`write_controls` when the stage's root layer still
    holds it and its upAxis and metersPerUnit are still the ones written (the file was not
    converted on the way: its positions are in the rig's space as written); else None."""
    info = dict(stage.GetRootLayer().customLayerData).get(LAYER_KEY)
    if not isinstance(info, dict) or "up_axis" not in info or "meters_per_unit" not in info:
        return None
    recorded = StageSpace(str(info["up_axis"]), float(info["meters_per_unit"]))
    return recorded if recorded == StageSpace.of(stage) else None


def parse_frames(text):
    """``A:B`` (inclusive integer frames) or ``A`` -> (A, B); UsageError otherwise."""
    parts = str(text).split(":")
    try:
        if len(parts) == 1:
            a = b = int(parts[0])
        elif len(parts) == 2:
            a, b = int(parts[0]), int(parts[1])
        else:
            raise ValueError
    except ValueError:
        raise UsageError(f"frames must be A:B (whole frame numbers), got {text!r}") from None
    if b < a:
        raise UsageError(f"frames {text!r}: the last frame comes before the first")
    if b - a + 1 > MAX_FRAMES:
        raise UsageError(f"frames {text!r}: at most {MAX_FRAMES:,} frames")
    return a, b


def frame_times(stage, prims, frames=None, where="<controls>"):
    """The shot's frames: ``frames`` (A, B); else the stage's authored time-code range;
    else the span of the controls' own time samples (whole frames). [float]."""
    _, _, _, _, UsdGeom, _ = _pxr()
    if frames is None and stage.HasAuthoredTimeCodeRange():
        frames = (math.ceil(stage.GetStartTimeCode()), math.floor(stage.GetEndTimeCode()))
    if frames is None:
        samples = set()
        for prim in prims:
            p = prim
            while p and not p.IsPseudoRoot():
                samples.update(UsdGeom.Xformable(p).GetTimeSamples() if p.IsA(UsdGeom.Xformable)
                               else [])
                p = p.GetParent()
        if not samples:
            raise ControlPointError(f"{where}: the controls hold no animation (no time samples, "
                                    "no time-code range); give --frames A:B")
        frames = (math.ceil(min(samples)), math.floor(max(samples)))
    a, b = frames
    if b < a or b - a + 1 > MAX_FRAMES:
        raise ControlPointError(f"{where}: bad frame range {a}:{b}")
    return [float(t) for t in range(int(a), int(b) + 1)]


def space_conversion(source, target):
    """(3, 3) matrix M with rows, x_target = x_source @ M: the up-axis turn and the unit
    scale from StageSpace ``source`` to ``target`` (Y-up <-> Z-up as DCCs convert:
    a Y-up point (x, y, z) is (x, -z, y) Z-up)."""
    m = np.eye(3)
    if source.up_axis != target.up_axis:
        y_to_z = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # rows: x, y, z images
        m = y_to_z if (source.up_axis, target.up_axis) == ("Y", "Z") else y_to_z.T
    return m * (source.meters_per_unit / target.meters_per_unit)


def control_frames(source, names, digest, target_space, frames=None, where=None):
    """Each control's position at every frame, in the target space.

    source : a USD path or an open Usd.Stage (e.g. the shot's own composed stage)
    names, digest : the rig's; target_space : StageSpace of the rig's space (the shot's)
    frames : (A, B) inclusive, or None (see :func:`frame_times`)
    returns : [(time code, (k, 3) float64 targets)]
    """
    _, _, _, Usd, UsdGeom, _ = _pxr()
    stage = open_stage(source) if isinstance(source, (str, Path)) else source
    where = where or (str(source) if isinstance(source, (str, Path))
                      else stage.GetRootLayer().identifier)
    _, prims = find_controls(stage, names, digest, where)
    times = frame_times(stage, prims, frames, where)
    written = _written_space(stage)
    conv = np.eye(3) if written is not None else space_conversion(StageSpace.of(stage),
                                                                  target_space)
    out = []
    for tc in times:
        cache = UsdGeom.XformCache(Usd.TimeCode(tc))
        world = np.array([list(cache.GetLocalToWorldTransform(p).ExtractTranslation())
                          for p in prims], dtype=np.float64)
        q = world @ conv
        if not np.isfinite(q).all():
            raise ControlPointError(f"{where}: a control's position at time {tc:g} is not finite")
        out.append((tc, q))
    return out
