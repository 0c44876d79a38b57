"""USD stages (pxr): the format (:mod:`.format`), the stage walk (:mod:`.stage`), normals
(:mod:`.normals`) and UsdSkel (:mod:`.skel`). pxr is imported only when a stage is opened."""

from .format import FORMAT, load_stage_points

__all__ = ["FORMAT", "load_stage_points"]
