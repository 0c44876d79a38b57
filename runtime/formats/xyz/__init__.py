"""`.xyz` point clouds: the format (:mod:`.format`), the document (:mod:`.document`) and its
compiled scanner and writer (:mod:`.kernel`)."""

from .format import FORMAT

__all__ = ["FORMAT"]
