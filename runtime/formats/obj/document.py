"""OBJ files read and rewritten line by line, so a deformed file is the input file with
new positions.

Nothing is merged, split or reordered: every ``v`` keeps its index, faces keep their
``v/vt/vn`` indices, and ``vt``, groups, ``usemtl``, smoothing groups and comments are
copied byte for byte. Only ``v`` lines (positions; a ``w`` or vertex colour tail is
kept), ``vn`` lines (refitted to the deformed faces, :mod:`neuralmls.runtime.normals`)
and, for an output in another folder, ``mtllib`` lines (:mod:`neuralmls.runtime.formats.mtl`)
are rewritten. (trimesh re-serialises and
splits vertices at UV seams, which is why it is not used to write OBJ here.)
"""

import gc
from dataclasses import dataclass

import numpy as np

from ...bounded_read import read_regular_file
from ...errors import AssetError
from .. import text_io
from . import kernel
from .bulk import _bulk_corners, _bulk_vectors, _line_kinds
from ..base import fan_triangulate, split_bom


@dataclass
class ObjDocument:
    """A parsed OBJ file.

    lines : list of str, the file's lines with their line endings (None when the compiled
        scanner read it: ``raw`` and the line spans stand in, see :meth:`line`)
    positions : (n, 3) float64, the ``v`` positions in file order
    v_line : (n,) int, line index of each ``v``
    v_tail : list of n str, tokens after x y z (w or colours), kept verbatim (None: none)
    normals : (m, 3) float64, the ``vn`` normals in file order
    vn_line : (m,) int, line index of each ``vn``
    vn_vertex : (m,) int, a vertex index using each normal (-1 when unused)
    face_count : int, number of ``f``/``l``/``p`` elements
    face_sizes : (f,) int, corner count of each ``f`` polygon
    face_vertices : (sum(face_sizes),) int, 0-based vertex index of each corner
    face_normal_index : (sum(face_sizes),) int, 0-based ``vn`` index of each corner (-1: none)
    mtllib_line : (l,) int, line index of each ``mtllib`` statement
    """

    path: str
    lines: list
    positions: np.ndarray
    v_line: np.ndarray
    v_tail: list
    normals: np.ndarray
    vn_line: np.ndarray
    vn_vertex: np.ndarray
    face_count: int
    face_sizes: np.ndarray
    face_vertices: np.ndarray
    face_normal_index: np.ndarray = None
    mtllib_line: np.ndarray = None  # (l,) int, line index of each ``mtllib``
    has_cr: bool = True  # the file holds a carriage return somewhere (False: "\n" endings only)
    raw: bytes = None  # the file's bytes, kept when read by the compiled scanner (lines None)
    line_starts: np.ndarray = None  # (lines,) byte offset of each line in ``raw``
    line_ends: np.ndarray = None  # (lines,) byte offset of each line's newline
    bom: bytes = b""  # a UTF-8 byte-order mark before the first line, written back as read

    def line(self, i):
        """The text of line ``i`` with its line ending."""
        if self.lines is not None:
            return self.lines[i]
        end = int(self.line_ends[i])
        return self.raw[int(self.line_starts[i]):end + 1].decode("utf-8", "surrogateescape")

    def triangles(self):
        """Fan triangulation of the polygons, (t, 3) int (degenerate polygons dropped)."""
        return fan_triangulate(self.face_sizes, self.face_vertices)

    def render_bytes(self, positions, normals=None, replaced=None):
        """The file's bytes with ``positions`` (n, 3), optionally ``normals`` (m, 3) and
        ``replaced`` lines ({line index: new line with its ending}): every other byte as
        read (bytes-like)."""
        pieces = list(self.render_pieces(positions, normals, replaced))
        return pieces[0] if len(pieces) == 1 else b"".join(pieces)

    def render_pieces(self, positions, normals=None, replaced=None):
        """:meth:`render_bytes` in consecutive pieces: large files read by the compiled
        scanner are spliced piece by piece without building text (:mod:`..text_io`),
        so their output never exists whole in memory; the bytes are the same."""
        if self.raw is None:
            yield self.bom + self.render(positions, normals, replaced).encode(
                "utf-8", "surrogateescape")
            return
        parts = [(self.v_line, text_io.formatted(positions, b"v ", 9))]
        if normals is not None and len(self.vn_line):
            parts.append((self.vn_line, text_io.formatted(normals, b"vn ", 7)))
        if replaced:
            idx = sorted(replaced)
            parts.append((np.array(idx, dtype=np.int64), text_io.given(
                [replaced[i].rstrip("\r\n").encode("utf-8", "surrogateescape") for i in idx])))
        if self.bom:
            yield self.bom
        yield from text_io.splice_pieces(self.raw, self.line_starts, self.line_ends, parts)

    def render(self, positions, normals=None, replaced=None):
        """The file's text with ``positions`` (n, 3), optionally ``normals`` (m, 3) and
        ``replaced`` lines ({line index: new line}); without ``bom``."""
        lines = list(self.lines)
        for li, text in (replaced or {}).items():
            lines[li] = text
        _replace_lines(lines, self.lines, self.v_line, positions, "v %.9g %.9g %.9g",
                       self.v_tail, self.has_cr)
        if normals is not None:
            _replace_lines(lines, self.lines, self.vn_line, normals, "vn %.7g %.7g %.7g",
                           None, self.has_cr)
        return "".join(lines)


def _replace_lines(lines, src, line_index, values, fmt, tails, has_cr):
    """Write ``fmt % row`` (+ tail + the original line ending) into lines[line_index]."""
    values = np.asarray(values, dtype=np.float64).reshape(-1, 3)
    n = len(values)
    if not n:
        return
    if not has_cr and (tails is None or not any(tails)):
        # Every line ends in "\n" (but perhaps the file's last): format all rows in one
        # C-level operation instead of one Python format per line.
        # (The formatted numbers hold no line separators, so splitlines splits at "\n" only.)
        parts = ((fmt + "\n") * n % tuple(values.ravel().tolist())).splitlines(keepends=True)
        idx = line_index.tolist()
        if idx[-1] - idx[0] == n - 1:  # one contiguous block (the usual layout)
            lines[idx[0]:idx[-1] + 1] = parts
        else:
            for li, part in zip(idx, parts, strict=True):
                lines[li] = part
        if not src[idx[-1]].endswith("\n"):  # the file's last line, without a newline
            lines[idx[-1]] = parts[-1][:-1]
        return
    tails = tails if tails is not None else [""] * n
    for li, row, tail in zip(line_index.tolist(), values.tolist(), tails, strict=True):
        lines[li] = fmt % tuple(row) + tail + _ending(src[li])


def _ending(line):
    """A line's ending as the splicing path keeps it: "\r\n", "\n", or on the file's
    unterminated last line its trailing CR (a byte not replaced) or nothing."""
    if line.endswith("\r\n"):
        return "\r\n"
    if line.endswith("\n"):
        return "\n"
    return "\r" if line.endswith("\r") else ""


def _resolve(index_token, count, path, lineno, what):
    try:
        idx = int(index_token)
    except ValueError:
        raise AssetError(f"{path}:{lineno}: malformed {what} index {index_token!r}") from None
    if idx > 0:
        idx -= 1
    elif idx < 0:
        idx += count
    else:
        raise AssetError(f"{path}:{lineno}: {what} index 0 is not valid in OBJ (indices start at 1)")
    if not 0 <= idx < count:
        raise AssetError(f"{path}:{lineno}: face refers to {what} {index_token} but only "
                         f"{count} are defined before it")
    return idx


def _corner_table(corner_tokens):
    """(c, 3) int array of raw v/vt/vn indices (0 = absent), or None when the corners
    mix formats (the slow path then parses them one by one)."""
    if not corner_tokens:
        return np.zeros((0, 3), dtype=np.int64)
    joined = " ".join(corner_tokens).replace("//", "/0/")
    slashes = joined.count("/")
    n = len(corner_tokens)
    if slashes not in (0, n, 2 * n) or (slashes and any(t.count("/") != slashes // n
                                                         for t in corner_tokens[:: max(1, n // 64)])):
        return None
    try:
        raw = np.array(joined.replace("/", " ").split(), dtype=np.int64)
    except (ValueError, OverflowError):
        return None
    per = slashes // n + 1
    if raw.size != n * per:
        return None
    table = np.zeros((n, 3), dtype=np.int64)
    table[:, :per] = raw.reshape(n, per)
    return table


def _zero(token):
    try:
        return int(token) == 0
    except ValueError:
        return False


def _slow_corners(path, corner_tokens, elements):
    """Corner-by-corner parsing with exact messages (mixed formats, malformed input).
    A texture-coordinate or normal index of 0 counts as absent, as the bulk and compiled
    readers take it (their tables hold 0 for "none"); a vertex index of 0 is an error."""
    table = np.zeros((len(corner_tokens), 3), dtype=np.int64)
    i = 0
    for size, lineno, nv, nvt, nvn, _ in elements.tolist():
        for corner in corner_tokens[i:i + size]:
            fields = corner.split("/")
            table[i, 0] = _resolve(fields[0], nv, path, lineno + 1, "vertex") + 1
            if len(fields) > 1 and fields[1] and not _zero(fields[1]):
                table[i, 1] = _resolve(fields[1], nvt, path, lineno + 1, "texture coordinate") + 1
            if len(fields) > 2 and fields[2] and not _zero(fields[2]):
                table[i, 2] = _resolve(fields[2], nvn, path, lineno + 1, "normal") + 1
            i += 1
    return table


def _resolve_corners(path, corner_tokens, elements, table=None):
    """Vectorised index resolution and validation of every f/l/p corner.

    table : (c, 3) raw indices when already parsed in bulk, else parsed from corner_tokens.
    Returns (sizes (e,), vertex index (c,), normal index (c,) or -1, is_face (e,)).
    """
    if not len(elements):
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty, np.zeros(0, dtype=bool)
    meta = np.asarray(elements, dtype=np.int64)
    sizes, line_of, is_face = meta[:, 0], meta[:, 1], meta[:, 5].astype(bool)
    if table is None:
        table = _corner_table(corner_tokens)
    if table is None:
        table = _slow_corners(path, corner_tokens, elements)
    resolved = np.full(table.shape, -1, dtype=np.int64)
    names = ("vertex", "texture coordinate", "normal")
    for col in range(3):
        raw = table[:, col]
        if col and not raw.any():  # no vt (or vn) indices anywhere: nothing to resolve
            continue
        count = np.repeat(meta[:, 2 + col], sizes)
        present = raw != 0 if col else np.ones(len(raw), dtype=bool)
        idx = np.where(raw > 0, raw - 1, raw + count)
        bad = present & ((idx < 0) | (idx >= count) | (raw == 0))
        if bad.any():
            c = int(np.argmax(bad))
            lineno = int(np.repeat(line_of, sizes)[c]) + 1
            if raw[c] == 0:
                raise AssetError(f"{path}:{lineno}: {names[col]} index 0 is not valid in OBJ "
                                 "(indices start at 1)")
            raise AssetError(f"{path}:{lineno}: face refers to {names[col]} {int(raw[c])} but "
                             f"only {int(count[c])} are defined before it")
        resolved[:, col] = np.where(present, idx, -1)
    return sizes, resolved[:, 0], resolved[:, 2], is_face


def _read_bytes(path):
    raw = read_regular_file(path, None, AssetError, "asset")
    if b"\x00" in raw[:65536]:
        raise AssetError(f"{path}: not a text OBJ file (binary data)")
    return raw


def _decode(raw):
    """Text whose bytes come back exactly (``surrogateescape``): names and comments in
    any 8-bit encoding are written as they were read, and file names match the disk's."""
    return raw.decode("utf-8", "surrogateescape")


def _vectors(path, lines, index, what, keep_tail):
    """Parse ``what`` lines (x y z [tail]) at ``index``: (n, 3) floats and tails."""
    selected = [lines[i] for i in index]
    tokens = " ".join(selected).split()
    n = len(selected)
    if len(tokens) == 4 * n:  # the common case: exactly three numbers on every line
        try:
            values = np.array([tokens[1::4], tokens[2::4], tokens[3::4]], dtype=np.float64).T
            return values, [""] * n
        except ValueError:
            pass  # fall through to the line-by-line parse for an exact message
    values, tails = np.empty((n, 3)), []
    for row, (i, line) in enumerate(zip(index, selected, strict=True)):
        parts = line.split()
        try:
            values[row] = float(parts[1]), float(parts[2]), float(parts[3])
        except (ValueError, IndexError):
            raise AssetError(f"{path}:{i + 1}: malformed {what} {line.strip()[:60]!r}") from None
        tails.append("".join(" " + t for t in parts[4:]) if keep_tail else "")
    return values, tails


def parse_obj(path):
    """Read an OBJ file into an :class:`ObjDocument` (AssetError on malformed input).

    Lines are classified by their first characters in one pass; vertices, normals and
    face corners are then parsed in bulk (numpy), so large files read in seconds.
    """
    # Millions of short-lived strings: the cyclic GC would rescan them over and over.
    enabled = gc.isenabled()
    gc.disable()
    try:
        return _parse_obj(path)
    finally:
        if enabled:
            gc.enable()


def _parse_obj(path):
    bom, raw = split_bom(_read_bytes(path))
    doc = _parse_body(path, raw)
    doc.bom = bom
    return doc


def _parse_body(path, raw):
    if kernel.worth_it(len(raw)):
        doc = _parse_compiled(path, raw)
        if doc is not None:
            return doc
    text = _decode(raw)
    body = text.split("\n")
    lines = [ln + "\n" for ln in body[:-1]]
    if body[-1]:
        lines.append(body[-1])
    buf, starts, ends, kind = _line_kinds(raw)  # '\n' is one byte in UTF-8 and Latin-1 alike
    if len(starts) != len(lines):  # a decoding corner case: classify the slow way
        return _parse_lines(path, lines)
    v_idx, vn_idx, vt_idx = (np.flatnonzero(kind == k) for k in (1, 2, 3))
    el_mask = (kind == 4) | (kind == 5)
    el_idx = np.flatnonzero(el_mask)
    if not len(v_idx):
        raise AssetError(f"{path}: no vertices (no 'v' lines)")
    pos = _bulk_vectors(buf, starts, kind == 1, 1)
    if pos is None:  # tails (w, colours) or a malformed line: parse line by line
        pos, v_tail = _vectors(path, lines, v_idx, "vertex", keep_tail=True)
    else:
        v_tail = [""] * len(pos)
    normals = _bulk_vectors(buf, starts, kind == 2, 2) if len(vn_idx) else np.zeros((0, 3))
    if normals is None:
        normals, _ = _vectors(path, lines, vn_idx, "normal", keep_tail=False)
    bulk = _bulk_corners(buf, starts, ends, el_mask)
    if bulk is None:
        tokens, sizes = _element_tokens(lines, el_idx)
        table = None
    else:
        sizes, table = bulk
        tokens = None
    doc = _assemble(path, lines, pos, v_tail, normals, v_idx, vt_idx, vn_idx, el_idx, sizes,
                    kind[el_idx] == 4, table, tokens)
    doc.has_cr = b"\r" in raw
    doc.mtllib_line = np.flatnonzero(kind == 6)
    return doc


def _parse_compiled(path, raw):
    """The compiled scanner's document, or None when the file needs the numpy/Python
    reader (anything irregular: that reader owns every error message)."""
    scan = kernel.scan_obj(raw)
    if scan is None or not len(scan["positions"]) or not np.isfinite(scan["positions"]).all():
        return None
    sizes, is_face = scan["sizes"], scan["is_face"]
    vi, ni = scan["corner_v"], scan["corner_n"]
    normals = scan["normals"]
    vn_vertex = np.full(len(normals), -1, dtype=np.int64)
    if ni is not None:  # as _assemble's np.unique, without its sorted copies
        kernel.kernels()["first_use"](ni, vi, vn_vertex)
    if max(len(scan["positions"]), len(normals)) < 2 ** 31:  # the corner tables kept: half
        vi = vi.astype(np.int32)
        ni = None if ni is None else ni.astype(np.int32)
    if is_face.all():  # the usual case: no l/p elements to leave out
        face_vertices, face_ni, face_sizes = vi, ni, sizes
    else:
        corner_face = np.repeat(is_face, sizes)
        face_vertices, face_sizes = vi[corner_face], sizes[is_face]
        face_ni = None if ni is None else ni[corner_face]
    if face_ni is None:  # no vn in the file: no corner names a normal (read only)
        face_ni = np.broadcast_to(np.array(-1, face_vertices.dtype), face_vertices.shape)
    return ObjDocument(path=str(path), lines=None, positions=scan["positions"],
                       v_line=scan["v_line"], v_tail=None, normals=normals,
                       vn_line=scan["vn_line"], vn_vertex=vn_vertex, face_count=len(sizes),
                       face_sizes=face_sizes, face_vertices=face_vertices,
                       face_normal_index=face_ni,
                       mtllib_line=np.flatnonzero(scan["kind"] == kernel.MTLLIB),
                       has_cr=b"\r" in raw, raw=raw, line_starts=scan["starts"],
                       line_ends=scan["ends"])


def _element_tokens(lines, el_idx):
    """Corner tokens of the f/l/p lines at ``el_idx`` and the corner count of each."""
    split = [lines[i].split() for i in el_idx]
    tokens = [t for parts in split for t in parts[1:]]
    return tokens, np.array([len(parts) - 1 for parts in split], dtype=np.int64)


def _parse_lines(path, lines):
    """Line-by-line classification (used only if byte and text line counts disagree)."""
    heads = [ln[:3] for ln in lines]
    v_idx = np.array([i for i, h in enumerate(heads) if h[:2] in ("v ", "v\t")], dtype=np.int64)
    vn_idx = np.array([i for i, h in enumerate(heads) if h in ("vn ", "vn\t")], dtype=np.int64)
    vt_idx = np.array([i for i, h in enumerate(heads) if h in ("vt ", "vt\t")], dtype=np.int64)
    el_idx = np.array([i for i, h in enumerate(heads)
                       if h[:2] in ("f ", "l ", "p ", "f\t", "l\t", "p\t")], dtype=np.int64)
    if not len(v_idx):
        raise AssetError(f"{path}: no vertices (no 'v' lines)")
    pos, v_tail = _vectors(path, lines, v_idx, "vertex", keep_tail=True)
    normals, _ = _vectors(path, lines, vn_idx, "normal", keep_tail=False)
    tokens, sizes = _element_tokens(lines, el_idx)
    is_face = np.array([lines[i][0] == "f" for i in el_idx], dtype=bool)
    doc = _assemble(path, lines, pos, v_tail, normals, v_idx, vt_idx, vn_idx, el_idx, sizes,
                    is_face, None, tokens)
    doc.mtllib_line = np.array([i for i, ln in enumerate(lines)
                                if ln.startswith(("mtllib ", "mtllib\t"))], dtype=np.int64)
    return doc


def _assemble(path, lines, pos, v_tail, normals, v_idx, vt_idx, vn_idx, el_idx, sizes, is_face,
              table, tokens):
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        first = int(np.argmax(bad))
        raise AssetError(f"{path}:{int(v_idx[first]) + 1}: vertex {first + 1} is not finite "
                         f"({int(bad.sum())} such vertices)")
    # Elements: how many v/vt/vn were defined before each f/l/p line.
    counts = [np.searchsorted(idx, el_idx) for idx in (v_idx, vt_idx, vn_idx)]
    elements = (np.stack([sizes, el_idx, *counts, is_face.astype(np.int64)], axis=1)
                if len(el_idx) else np.zeros((0, 6), dtype=np.int64))
    sizes, vi, ni, is_face = _resolve_corners(path, tokens, elements, table)
    vn_vertex = np.full(len(normals), -1, dtype=np.int64)
    used = ni >= 0
    if used.any():
        first_use, where = np.unique(ni[used], return_index=True)
        vn_vertex[first_use] = vi[used][where]
    corner_face = np.repeat(is_face, sizes)
    return ObjDocument(path=str(path), lines=lines, positions=pos,
                       v_line=np.asarray(v_idx, dtype=np.int64), v_tail=v_tail,
                       normals=np.asarray(normals, dtype=np.float64).reshape(-1, 3),
                       vn_line=np.asarray(vn_idx, dtype=np.int64), vn_vertex=vn_vertex,
                       face_count=len(el_idx), face_sizes=sizes[is_face],
                       face_vertices=vi[corner_face], face_normal_index=ni[corner_face])
