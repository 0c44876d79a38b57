"""Every file format behind one asset interface (:mod:`.base`).

    from neuralmls.runtime.formats import open_asset, format_for
    asset = open_asset("chair.obj")                 # .obj .ply .xyz .usd .usda .usdc .usdz .gltf .glb
    fmt = format_for("stage.usda")                  # Format: name, suffixes, declares, space
    declared_options("deform")                      # [FormatOption]: what the CLI offers
    check_options(fmt, AssetOptions(flatten=True))  # UsageError unless fmt takes them

A format is a subpackage here (one room: ``obj/``, ``ply/``, ``xyz/``, ``usd/``, ``gltf/``,
``mesh/``) whose ``__init__`` exports ``FORMAT`` (a :class:`.base.Format`); registering one
is adding its name to ``FORMAT_MODULES``. Rooms import their heavy libraries (pxr, ...)
only when a file is opened.
"""

import importlib
from functools import lru_cache
from pathlib import Path

from ..errors import UsageError
from .base import (ALL_MAPS, INSTANCING, MAPS_AT_POINTS, NOTHING, PURPOSES, Asset,
                   AssetOptions, Format, FormatOption, Needs, Sample, check_asset_points)

FORMAT_MODULES = ("obj", "ply", "xyz", "usd", "gltf", "mesh")


@lru_cache(maxsize=1)
def formats():
    """The registered formats, in FORMAT_MODULES order (a room exports ``FORMAT``, or
    ``FORMATS`` when it reads several: mesh/ reads STL and OFF)."""
    rooms = [importlib.import_module(f"{__name__}.{m}") for m in FORMAT_MODULES]
    return tuple(f for room in rooms for f in getattr(room, "FORMATS", None) or (room.FORMAT,))


def suffixes():
    """Every suffix an asset may have, in registration order."""
    return [s for f in formats() for s in f.suffixes]


def format_for(path):
    """The Format of ``path`` by its suffix, or UsageError naming the supported ones."""
    suffix = Path(path).suffix.lower()
    for fmt in formats():
        if suffix in fmt.suffixes:
            return fmt
    raise UsageError(f"{path}: unsupported asset type '{suffix or '(none)'}' "
                     f"(supported: {', '.join(suffixes())})")


def declared_options(verb=None):
    """[FormatOption] of every registered format (those ``verb`` takes, if given), one per
    key, in registration order."""
    seen = {}
    for fmt in formats():
        for option in fmt.declares:
            if option.key not in seen and (verb is None or verb in option.verbs):
                seen[option.key] = option
    return list(seen.values())


def formats_taking(key):
    """Names of the registered formats declaring the option ``key``."""
    return [fmt.name for fmt in formats() if any(o.key == key for o in fmt.declares)]


def check_options(fmt, options, path=None, animate=False):
    """UsageError unless ``fmt`` takes every option given in ``options`` (AssetOptions) with
    an allowed value, and, with ``animate``, holds frames: the one check the CLI, the deform
    loop and the batch manifest use. ``path`` prefixes the message when given."""
    where = f"{path}: " if path is not None else ""
    given = set(options.given()) if options is not None else set()
    by_field = {o.field: o for o in declared_options()}
    unknown = [by_field[f].key if f in by_field else f for f in AssetOptions.FIELDS
               if f in given and f not in fmt.options]
    if unknown:
        takers = [f.name for f in formats() if any(o.key in unknown for o in f.declares)]
        only = f" (only {', '.join(takers)})" if takers else ""
        raise UsageError(f"{where}{', '.join(unknown)} cannot be used with {fmt.name} "
                         f"files{only}")
    for option in fmt.declares if options is not None else ():
        option.check(getattr(options, option.field))
    if animate and not fmt.animates:
        raise UsageError(f"{where}{fmt.name} files hold one pose: animate needs a format "
                         "with time samples")


def open_asset(path, options=None):
    """Open any registered format: an :class:`.base.Asset`."""
    return format_for(path).open(path, options)


__all__ = ["ALL_MAPS", "Asset", "AssetOptions", "FORMAT_MODULES", "Format", "FormatOption",
           "INSTANCING", "MAPS_AT_POINTS", "NOTHING", "Needs", "PURPOSES", "Sample",
           "check_asset_points", "check_options", "declared_options", "format_for", "formats",
           "formats_taking", "open_asset", "suffixes"]
