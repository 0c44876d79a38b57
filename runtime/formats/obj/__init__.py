"""OBJ (+ MTL): the format (:mod:`.format`), the document (:mod:`.document`), its compiled
scanner (:mod:`.kernel`) and material libraries (:mod:`.mtl`)."""

from .format import FORMAT
from .writer import write_mesh

__all__ = ["FORMAT", "write_mesh"]
