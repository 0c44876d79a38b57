"""Meshes read through trimesh (STL ASCII and binary, OFF): the formats and their
document (:mod:`.format`), written back in the same format."""

from .format import FORMATS

__all__ = ["FORMATS"]
