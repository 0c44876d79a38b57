"""OBJ (+ MTL): the format (:mod:`.format`), the document (:mod:`.document`), its compiled
scanner (:mod:`.kernel`) and material libraries (:mod:`.mtl`)."""

from .document import write_mesh
from .format import FORMAT

__all__ = ["FORMAT", "write_mesh"]
