"""PLY (ASCII and binary): the format (:mod:`.format`), the document (:mod:`.document`),
the header (:mod:`.header`), the ASCII body (:mod:`.ascii`) and its compiled row scanner
(:mod:`.kernel`)."""

from .format import FORMAT

__all__ = ["FORMAT"]
