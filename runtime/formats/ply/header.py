"""The header of a PLY file, read strictly (the header decides how every body byte is
read, so a line this reader does not understand is an error, never skipped).

- the header ends at the first line that is exactly ``end_header``, within
  PLY_HEADER_MAX bytes; lines end with ``\\n`` (one trailing ``\\r`` is dropped); words are
  separated by spaces or tabs;
- the first line is ``ply``; then ``format ascii|binary_little_endian|binary_big_endian
  1.0`` once, before any element; ``comment`` and ``obj_info`` lines; ``element NAME
  COUNT``; ``property TYPE NAME`` and ``property list COUNT_TYPE ITEM_TYPE NAME`` after
  an element; anything else is refused;
- element names and the property names of one element are unique; counts have at most
  18 digits; the body must be able to hold what the header declares (at least one byte
  per ASCII value, the scalar sizes and one count per list in binary), so a forged count
  is refused before anything allocates for it.
"""

import re
from dataclasses import dataclass

import numpy as np

from ...errors import AssetError

PLY_HEADER_MAX = 65536  # bytes searched for 'end_header'
PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
             "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
             "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
             "float64": "f8"}  # PLY property types as numpy type codes
FORMATS = {"ascii": ("ascii", "little"), "binary_little_endian": ("binary", "little"),
           "binary_big_endian": ("binary", "big")}
_WORDS = re.compile(rb"[ \t]+")
_MAX_COUNT_DIGITS = 18


@dataclass
class PlyElement:
    """name, count, properties [(name, "scalar", type) | (name, "list", (count type,
    item type))]; a type is a key of PLY_TYPES."""

    name: str
    count: int
    properties: list

    @property
    def shown(self):
        """The name for a message (:func:`shown`)."""
        return shown(self.name)


@dataclass
class PlyHeader:
    """encoding 'ascii' | 'binary', byte_order 'little' | 'big', elements, body offset."""

    encoding: str
    byte_order: str
    elements: list
    body: int

    def element(self, name):
        """The element called ``name``, or None."""
        return next((e for e in self.elements if e.name == name), None)


def shown(name):
    """A name read from the file, for a message: as it is, or quoted with escapes when it
    holds control characters (a message is one line)."""
    return name if name.isprintable() else repr(name)


def _text(word):
    return word.decode("ascii", errors="replace")


def parse_ply_header(raw, path):
    """:class:`PlyHeader` of a PLY file's bytes; AssetError naming the file otherwise."""
    lines, body = [], None
    at = 0
    head = raw[:PLY_HEADER_MAX]
    while at < len(head):
        end = head.find(b"\n", at)
        if end < 0:  # a last line without its newline: only 'end_header' (an empty body)
            end = len(head) if len(raw) <= PLY_HEADER_MAX else -1
            if end < 0 or head[at:].rstrip(b"\r").strip(b" \t") != b"end_header":
                break
        line = head[at:end]
        line = line[:-1] if line.endswith(b"\r") else line
        at = min(end + 1, len(head))
        if line.strip(b" \t") == b"end_header":
            body = at
            break
        lines.append(line)
    if body is None:
        raise AssetError(f"{path}: malformed PLY (no 'end_header' line in the first "
                         f"{PLY_HEADER_MAX} bytes)")
    if not lines or lines[0].strip(b" \t") != b"ply":
        raise AssetError(f"{path}: not a PLY file (no 'ply' header)")
    fmt, elements = None, []
    for number, line in enumerate(lines[1:], start=2):
        words = [w for w in _WORDS.split(line.strip(b" \t")) if w]
        shown = _text(line.strip())[:60]
        key = words[0] if words else b""
        if key in (b"comment", b"obj_info") or not words and not line.strip(b" \t"):
            continue
        if key == b"format":
            if fmt is not None or elements or len(words) != 3 or \
                    _text(words[1]) not in FORMATS or words[2] != b"1.0":
                raise AssetError(f"{path}: unsupported PLY format line {number} {shown!r} "
                                 "(one 'format ascii|binary_little_endian|binary_big_endian "
                                 "1.0' before the elements)")
            fmt = FORMATS[_text(words[1])]
        elif key == b"element":
            count = words[2] if len(words) == 3 else b""
            if not count.isdigit() or len(count) > _MAX_COUNT_DIGITS:
                raise AssetError(f"{path}: malformed PLY header line {number} {shown!r} "
                                 f"(expected 'element NAME COUNT', COUNT at most "
                                 f"{_MAX_COUNT_DIGITS} digits)")
            name = _text(words[1])
            if any(e.name == name for e in elements):
                raise AssetError(f"{path}: the PLY header declares element {name!r} twice")
            elements.append(PlyElement(name, int(count), []))
        elif key == b"property":
            if not elements:
                raise AssetError(f"{path}: PLY header line {number} {shown!r}: a property "
                                 "before any element")
            types = [_text(w) for w in words[1:-1]]
            if len(words) == 3 and types[0] in PLY_TYPES:
                prop = (_text(words[2]), "scalar", types[0])
            elif len(words) == 5 and types[0] == "list" and all(t in PLY_TYPES for t in types[1:]):
                prop = (_text(words[4]), "list", (types[1], types[2]))
            else:
                raise AssetError(f"{path}: malformed PLY header line {number} {shown!r} "
                                 f"(expected 'property TYPE NAME' or 'property list "
                                 f"COUNT_TYPE ITEM_TYPE NAME', TYPE one of "
                                 f"{', '.join(sorted(set(PLY_TYPES)))})")
            element = elements[-1]
            if any(p[0] == prop[0] for p in element.properties):
                raise AssetError(f"{path}: the PLY header declares property {prop[0]!r} of "
                                 f"element {element.name!r} twice")
            element.properties.append(prop)
        else:
            raise AssetError(f"{path}: unknown PLY header line {number} {shown!r}")
    if fmt is None:
        raise AssetError(f"{path}: the PLY header has no 'format' line")
    header = PlyHeader(fmt[0], fmt[1], elements, body)
    _check_declared_size(header, len(raw) - body, path)
    return header


def _minimum_row(element, encoding):
    """Bytes a row of ``element`` takes at least."""
    if encoding == "ascii":
        return 2 * len(element.properties)  # a digit and a separator per value at least
    return sum(np.dtype(PLY_TYPES[ty if kind == "scalar" else ty[0]]).itemsize
               for _, kind, ty in element.properties)


def _check_declared_size(header, body, path):
    needed = sum(e.count * _minimum_row(e, header.encoding) for e in header.elements) \
        - (1 if header.encoding == "ascii" else 0)
    if needed > body:
        counts = ", ".join(f"{e.shown}: {e.count:,}" for e in header.elements)
        raise AssetError(f"{path}: the PLY header declares {counts} but the body holds only "
                         f"{body:,} bytes (truncated or forged header)")
