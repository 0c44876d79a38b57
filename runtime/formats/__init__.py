"""Every file format behind one asset interface (:mod:`.base`).

    from neuralmls.runtime.formats import open_asset, format_for
    asset = open_asset("chair.obj")                 # .obj .ply .xyz .usd .usda .usdc .usdz .gltf .glb
    fmt = format_for("stage.usda")                  # Format: name, suffixes, options, space

A format is a module here defining ``FORMAT`` (a :class:`.base.Format`); registering one
is adding its module name to ``FORMAT_MODULES``. Modules import their heavy libraries (pxr,
...) only when a file is opened.
"""

import importlib
from functools import lru_cache
from pathlib import Path

from ..errors import UsageError
from .base import (INSTANCING, PURPOSES, Asset, AssetOptions, Format, FormatOption, Sample,
                   check_asset_points)

FORMAT_MODULES = ("obj", "ply", "xyz", "usd", "gltf")


@lru_cache(maxsize=1)
def formats():
    """The registered formats, in FORMAT_MODULES order."""
    return tuple(importlib.import_module(f"{__name__}.{m}").FORMAT for m in FORMAT_MODULES)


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


def open_asset(path, options=None):
    """Open any registered format: an :class:`.base.Asset`."""
    return format_for(path).open(path, options)


def declared_options(verb=None):
    """The FormatOption objects the registered formats declare (those ``verb`` takes, or
    all): one per key, the first registered format's, in registration order."""
    seen = {}
    for fmt in formats():
        for option in fmt.declares:
            if option.key not in seen and (verb is None or verb in option.verbs):
                seen[option.key] = option
    return list(seen.values())


def formats_taking(key):
    """Names of the registered formats that declare the option ``key``."""
    return [f.name for f in formats() if any(o.key == key for o in f.declares)]


def check_options(fmt, options):
    """UsageError unless the format ``fmt`` takes every option given in ``options`` (an
    AssetOptions; those that differ from their defaults) with values it allows. The one
    check of the CLI, deform and the batch manifest."""
    given = set(options.given())
    refused = [o.key for o in declared_options() if o.field in given and o not in fmt.declares]
    if refused:
        takers = [f.name for f in formats() if any(o.key in refused for o in f.declares)]
        raise UsageError(f"{', '.join(refused)} cannot be used with {fmt.name} files "
                         f"(only {', '.join(takers)})")
    for option in fmt.declares:
        value = getattr(options, option.field)
        if option.kind == "choice" and option.choices and value not in option.choices:
            raise UsageError(f"{option.key} must be one of {', '.join(option.choices)}")
        if option.kind == "multi" and option.choices and value:
            bad = sorted(set(value) - set(option.choices))
            if bad:
                raise UsageError(f"unknown {option.key}(s) {', '.join(bad)} "
                                 f"(one of {', '.join(option.choices)})")


__all__ = ["Asset", "AssetOptions", "FORMAT_MODULES", "Format", "FormatOption", "INSTANCING",
           "PURPOSES", "Sample", "check_asset_points", "check_options", "declared_options",
           "format_for", "formats", "formats_taking", "open_asset", "suffixes"]
