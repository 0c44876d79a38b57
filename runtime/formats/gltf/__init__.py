"""glTF 2.0 (.gltf / .glb): the format (:mod:`.format`), the document (:mod:`.document`,
bytes <-> arrays) and the scene walk (:mod:`.scene`)."""

from .format import FORMAT

__all__ = ["FORMAT"]
