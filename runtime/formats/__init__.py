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
from .base import (INSTANCING, PURPOSES, Asset, AssetOptions, Format, Sample,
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


__all__ = ["Asset", "AssetOptions", "FORMAT_MODULES", "Format", "INSTANCING", "PURPOSES",
           "Sample", "check_asset_points", "format_for", "formats", "open_asset", "suffixes"]
