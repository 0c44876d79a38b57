"""ASCII PLY read from its bytes and written back in its own layout.

The body is read as the header declares it (:mod:`.ply_header`), values of ``float``
properties as the float32 they stand for (the same as a binary file's): one line per element
row, in the header's element order, values separated by spaces or tabs (lines may end
in ``\\r\\n``; blank lines are skipped). Every row must hold exactly its properties' values:
scalars, and for a list its count followed by that many items. Vertices hold scalar
properties only, with float ``x y z``; face corners name existing vertices.

Writing copies the input bytes and replaces only the ``x y z`` (and ``nx ny nz``) values
of each vertex row, in place in its line: every other value, separator, line ending,
comment and element stays as read. A ``float`` value is written as ``%.9g`` of the
float32 it stands for (it reads back as that float), a ``double`` as ``%.17g``; three
replaced values in a row (``x y z``) are joined by single spaces.

The compiled row scanner (:func:`.kernel.scan_ply_rows`) reads large files
(``kernel.worth_it``) and, in a file of any size, at least WALK_ROWS rows that numpy cannot
split (several lists, which Python would walk row by row: :func:`_compiled_rows`).
Anything it finds irregular, the other rows, and every file on an install without numba
are read by numpy in blocks of CHUNK_LINES rows (bounded temporaries), which owns every
error message. The output is spliced piece by piece (:func:`..text_io.splice_pieces`).
"""

import math
import warnings
from dataclasses import dataclass

import numpy as np

from ...errors import AssetError
from .. import text_io
from . import kernel
from .header import shown

CHUNK_LINES = 1 << 17  # element rows tokenised at once
WALK_ROWS = 1 << 16  # rows from which the compiled scanner reads what Python would walk
FACE_LISTS = ("vertex_indices", "vertex_index")  # the face element's corner list, by name
_REPLACED = (("x", "y", "z"), ("nx", "ny", "nz"))


@dataclass
class AsciiLayout:
    """Where the replaced values are: per run of consecutive replaced properties of the
    vertex rows, (which: 0 positions / 1 normals, axes (m,), precisions (m,), starts (n,),
    ends (n,)) with the byte span of the run in each row."""

    runs: list


def read_ascii_ply(path, raw, header):
    """(positions (n, 3) float64, normals (n, 3) float64 or None, faces (sizes, corners)
    or None, AsciiLayout) of an ASCII PLY: its bytes ``raw`` and parsed ``header``."""
    vertex = header.element("vertex")
    if vertex is None or vertex.count == 0:
        raise AssetError(f"{path}: PLY has no vertices")
    columns = _vertex_columns(path, vertex)
    buf = np.frombuffer(raw, dtype=np.uint8)
    starts, ends = _body_lines(buf, header.body)
    declared = sum(e.count for e in header.elements)
    first_line = raw[:header.body].count(b"\n") + 1  # the body's first line, 1-based
    numbers = _LineNumbers(buf, header.body, first_line, starts)
    if len(starts) < declared:
        at = len(starts)
        element = _element_at(header.elements, at)
        raise AssetError(f"{path}: the PLY body ends inside element {element.name!r} "
                         f"(declared {declared:,} rows in all, found {len(starts):,} lines)")
    positions = normals = faces = layout = None
    row = 0
    for element in header.elements:
        rows = slice(row, row + element.count)
        if element is vertex:
            positions, normals, layout = _read_vertices(path, buf, starts[rows], ends[rows],
                                                        vertex, columns, numbers, row)
        elif element.name == "face":
            faces = _read_faces(path, buf, starts[rows], ends[rows], element, numbers, row,
                                vertex.count)
        else:
            _check_rows(path, buf, starts[rows], ends[rows], element, numbers, row)
        row += element.count
    if len(starts) > declared:  # after the rows: a row split over two lines is named there
        raise AssetError(f"{path}: line {numbers(declared)}: {len(starts) - declared:,} "
                         "line(s) after the PLY's last element (the header does not describe "
                         "the body)")
    return positions, normals, faces, layout


def render_ascii_ply(raw, layout, positions, normals=None):
    """The file's bytes with ``positions`` (n, 3) and, when given, ``normals`` (n, 3) in
    place of the values :func:`read_ascii_ply` found, in consecutive pieces (bytes-like;
    write each as is)."""
    values = (np.asarray(positions, dtype=np.float64),
              None if normals is None else np.asarray(normals, dtype=np.float64))
    runs = [r for r in layout.runs if values[r[0]] is not None]
    if not runs:
        yield raw
        return
    n = len(runs[0][3])
    span_starts = np.stack([r[3] for r in runs], axis=1).reshape(-1)
    span_ends = np.stack([r[4] for r in runs], axis=1).reshape(-1)
    parts = []
    for j, (which, axes, precs, _, _) in enumerate(runs):
        spans = np.arange(n, dtype=np.int64) * len(runs) + j
        parts.append((spans, _values_text(values[which][:, list(axes)], precs)))
    yield from text_io.splice_pieces(raw, span_starts, span_ends, parts)


# --------------------------------------------------------------------------- reading
def _vertex_columns(path, vertex):
    """{name: (column, precision)} of the replaced vertex properties present (x y z always,
    nx ny nz when all three are float); AssetError for vertices this reader cannot keep."""
    if any(kind != "scalar" for _, kind, _ in vertex.properties):
        raise AssetError(f"{path}: PLY vertices with list properties are not supported")
    types = {name: ty for name, _, ty in vertex.properties}
    missing = [n for n in "xyz" if n not in types]
    if missing:
        raise AssetError(f"{path}: PLY vertices have no {'/'.join(missing)} property")
    ints = [n for n in "xyz" if types[n] not in ("float", "float32", "double", "float64")]
    if ints:
        raise AssetError(f"{path}: PLY vertex coordinates {'/'.join(ints)} are integers, which "
                         "cannot hold deformed positions (convert them to float)")
    index = {name: i for i, (name, _, _) in enumerate(vertex.properties)}
    out = {}
    for names in _REPLACED:
        if all(types.get(n) in ("float", "float32", "double", "float64") for n in names):
            for n in names:
                out[n] = (index[n], 9 if types[n] in ("float", "float32") else 17)
    return out


def _body_lines(buf, body):
    """(starts, ends) int64 of the body's non-blank lines (ends before the newline and a
    trailing ``\\r``)."""
    nl = np.flatnonzero(buf[body:] == 10) + body
    starts = np.concatenate([[body], nl + 1]).astype(np.int64)
    ends = np.concatenate([nl, [len(buf)]]).astype(np.int64)
    if starts[-1] == len(buf):
        starts, ends = starts[:-1], ends[:-1]
    cr = (ends > starts) & (buf[np.maximum(ends - 1, 0)] == 13)
    ends = ends - cr
    # a line is blank if all whitespace: only lines that are empty or start with it can be
    maybe = np.flatnonzero((ends == starts) | _space(buf[np.minimum(starts, len(buf) - 1)]))
    if not len(maybe):
        return starts, ends
    filled = np.ones(len(starts), dtype=bool)
    if len(maybe) <= (1 << 16):
        filled[maybe] = [bool(bytes(buf[a:b]).strip(b" \t\r\x0b\x0c"))
                         for a, b in zip(starts[maybe].tolist(), ends[maybe].tolist(),
                                         strict=True)]
        return starts[filled], ends[filled]
    for lo in range(0, len(starts), CHUNK_LINES):
        s, e = starts[lo:lo + CHUNK_LINES], ends[lo:lo + CHUNK_LINES]
        ink = ~_space(buf[s[0]:e[-1]])
        before = np.concatenate([[0], np.cumsum(ink, dtype=np.int64)])
        filled[lo:lo + len(s)] = before[e - s[0]] > before[s - s[0]]
    return starts[filled], ends[filled]


class _LineNumbers:
    """The file's 1-based line number of a body row (blank lines counted)."""

    def __init__(self, buf, body, first_line, starts):
        self.buf, self.body, self.first, self.starts = buf, body, first_line, starts

    def __call__(self, row):
        if row >= len(self.starts):
            return self.first + int(np.count_nonzero(self.buf[self.body:] == 10))
        return self.first + int(np.count_nonzero(self.buf[self.body:self.starts[row]] == 10))


def _element_at(elements, row):
    for element in elements:
        if row < element.count:
            return element
        row -= element.count
    return elements[-1]


def _float32(values):
    """values rounded to float32 (beyond its range: inf, like a binary file's cast)."""
    with np.errstate(over="ignore"):
        return values.astype(np.float32).astype(np.float64)


def _space(b):
    return (b == 32) | (b == 9) | (b == 13) | (b == 11) | (b == 12)


def _tokens(buf, starts, ends):
    """Token spans of a block of lines: (token starts (t,), token ends (t,), tokens per
    line (lines,)), absolute byte offsets."""
    lo, hi = int(starts[0]), int(ends[-1])
    b = buf[lo:hi]
    space = _space(b) | (b == 10)
    ink = ~space
    edge = np.diff(np.concatenate([[0], ink.view(np.int8), [0]]))
    ts = np.flatnonzero(edge == 1)
    te = np.flatnonzero(edge == -1)
    per_line = np.diff(np.searchsorted(ts, np.concatenate([starts - lo, [hi - lo]])))
    return ts + lo, te + lo, per_line


def _parse_numbers(buf, ts, te, path, numbers, row0, line_of_token):
    """float64 values of the tokens (every token must be a number); row0: the block's
    first row, line_of_token(i): the row of token i (both rows of the body)."""
    lo, hi = int(ts[0]), int(te[-1])
    data = buf[lo:hi].tobytes()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            values = np.fromstring(data, dtype=np.float64, sep=" ")
    except (ValueError, DeprecationWarning):
        values = None
    if values is not None and len(values) == len(ts):
        return values
    for i, (s, e) in enumerate(zip(ts.tolist(), te.tolist(), strict=True)):
        token = bytes(buf[s:e])
        try:
            float(token)
        except ValueError:
            shown = token.decode("ascii", "replace")[:40]
            raise AssetError(f"{path}: line {numbers(int(line_of_token(i)))}: "
                             f"{shown!r} is not a number") from None
    raise AssetError(f"{path}: malformed PLY body near line {numbers(row0)}")


def _blocks(starts, ends):
    for lo in range(0, len(starts), CHUNK_LINES):
        yield lo, starts[lo:lo + CHUNK_LINES], ends[lo:lo + CHUNK_LINES]


def _count_error(path, numbers, row, element, found, want):
    return AssetError(f"{path}: line {numbers(row)}: {element.shown} row has {found} value(s), "
                      f"the header declares {want}")


def _read_vertices(path, buf, starts, ends, vertex, columns, numbers, row0):
    n, p = len(starts), len(vertex.properties)
    order = sorted(columns, key=lambda k: columns[k][0])
    groups = _run_groups(order, columns)
    if kernel.worth_it(len(buf)):
        fast = _scan_vertices(buf, starts, ends, p, columns, order, groups)
        if fast is not None:
            return fast
    positions = np.empty((n, 3))
    normals = np.empty((n, 3)) if "nx" in columns else None
    spans = {name: (np.empty(n, np.int64), np.empty(n, np.int64)) for name in order}
    for lo, s, e in _blocks(starts, ends):
        ts, te, values = _scalar_rows(path, buf, s, e, vertex, numbers, row0 + lo)
        for column, prec in columns.values():
            if prec == 9:  # a float property holds a float32, as in a binary file
                values[:, column] = _float32(values[:, column])
        for axis, name in enumerate("xyz"):
            positions[lo:lo + len(s), axis] = values[:, columns[name][0]]
        if normals is not None:
            for axis, name in enumerate(("nx", "ny", "nz")):
                normals[lo:lo + len(s), axis] = values[:, columns[name][0]]
        for name in order:
            spans[name][0][lo:lo + len(s)] = ts[:, columns[name][0]]
            spans[name][1][lo:lo + len(s)] = te[:, columns[name][0]]
    runs = [_run(group, columns, spans[group[0]][0], spans[group[-1]][1]) for group in groups]
    return positions, normals, AsciiLayout(runs)


_KINDS = {**{n: (0, a) for a, n in enumerate("xyz")},
          **{n: (1, a) for a, n in enumerate(("nx", "ny", "nz"))}}


def _run_groups(order, columns):
    """Runs of consecutive replaced columns of one kind (x y z, or nx ny nz), in column
    order (lists of names): each becomes one span per row."""
    runs, current = [], []
    for name in order:
        if current and (_KINDS[name][0] != _KINDS[current[-1]][0]
                        or columns[name][0] != columns[current[-1]][0] + 1):
            runs.append(current)
            current = []
        current.append(name)
    if current:
        runs.append(current)
    return runs


def _run(group, columns, starts, ends):
    """One AsciiLayout run of the names in ``group`` with its spans."""
    return (_KINDS[group[0]][0], tuple(_KINDS[n][1] for n in group),
            tuple(columns[n][1] for n in group), starts, ends)


def _scan_vertices(buf, starts, ends, p, columns, order, groups):
    """:func:`_read_vertices` by the compiled scanner, or None (irregular rows: the numpy
    reader then finds and names the problem)."""
    slot = {name: i for i, name in enumerate(order)}
    want = [-1] * p
    for name in order:
        want[columns[name][0]] = slot[name]
    runs = [(slot[g[0]], slot[g[-1]]) for g in groups]
    got = kernel.scan_ply_rows(buf, starts, ends, [0] * p, want=want, runs=runs)
    if got is None:
        return None
    values = got["values"]
    for r in np.flatnonzero(got["unsure"]).tolist():  # Python's float: correctly rounded
        tokens = bytes(buf[starts[r]:ends[r]]).split()
        values[r] = [float(tokens[columns[name][0]]) for name in order]
    for name in order:
        if columns[name][1] == 9:  # a float property holds a float32, as in a binary file
            values[:, slot[name]] = _float32(values[:, slot[name]])
    positions = np.stack([values[:, slot[n]] for n in "xyz"], axis=1)
    normals = (np.stack([values[:, slot[n]] for n in ("nx", "ny", "nz")], axis=1)
               if "nx" in columns else None)
    spans = got["spans"]
    runs = [_run(g, columns, spans[:, 2 * i].copy(), spans[:, 2 * i + 1].copy())
            for i, g in enumerate(groups)]
    return positions, normals, AsciiLayout(runs)


def _list_position(path, element):
    """(scalars before the corner list, scalars after it) of the face element, or None
    when its rows cannot be split by position (another list property)."""
    names = [p[0] for p in element.properties if p[1] == "list" and p[0] in FACE_LISTS]
    if len(names) != 1:
        raise AssetError(f"{path}: the PLY face element has " + (
            "no vertex_indices list" if not names else
            f"two corner lists ({' and '.join(names)})"))
    props = element.properties
    at = [p[0] for p in props].index(names[0])
    item = props[at][2][1]
    if item in ("float", "float32", "double", "float64"):
        raise AssetError(f"{path}: PLY face corners ({names[0]}) must be integers, not {item}")
    if sum(p[1] == "list" for p in props) != 1:
        return None
    return at, len(props) - at - 1


def _read_faces(path, buf, starts, ends, element, numbers, row0, vertex_count):
    """(sizes (f,), corners (sum,)) int64 of the face element's corner lists."""
    where = _list_position(path, element)
    if len(starts) and _compiled_rows(buf, starts, walked=where is None):
        got = kernel.scan_ply_rows(buf, starts, ends, _kinds(element, FACE_LISTS))
        if got is not None:
            return _checked_corners(path, got["sizes"], got["items"], vertex_count, numbers,
                                    row0)
    if where is None:
        return _walk_rows(path, buf, starts, ends, element, numbers, row0, vertex_count)
    before, after = where
    sizes, corners = [], []
    for lo, s, e in _blocks(starts, ends):
        ts, te, per_line = _tokens(buf, s, e)
        first = np.concatenate([[0], np.cumsum(per_line)[:-1]])
        short = np.flatnonzero(per_line < before + 1 + after)
        if len(short):
            raise _count_error(path, numbers, row0 + lo + int(short[0]), element,
                               int(per_line[short[0]]), f"at least {before + 1 + after}")
        values = _parse_numbers(buf, ts, te, path, numbers, row0 + lo,
                                lambda i, first=first, lo=lo: row0 + lo + int(np.searchsorted(
                                    first, i, side="right")) - 1)
        count = values[first + before]
        want = before + 1 + after + count
        whole = np.isfinite(count) & (count >= 0) & (count == np.floor(count))
        bad = np.flatnonzero(~(whole & (per_line == want)))
        if len(bad):
            i = int(bad[0])
            if not whole[i]:
                raise AssetError(f"{path}: line {numbers(row0 + lo + i)}: a corner count of "
                                 f"{count[i]:g} (not a count)")
            raise AssetError(f"{path}: line {numbers(row0 + lo + i)}: face row has "
                             f"{int(per_line[i])} value(s) but its corner count "
                             f"{count[i]:g} needs {want[i]:g}")
        count = count.astype(np.int64)
        j = np.arange(int(count.sum()), dtype=np.int64) - np.repeat(np.cumsum(count) - count,
                                                                     count)
        picked = values[np.repeat(first + before + 1, count) + j]
        sizes.append(count)
        corners.append(picked)
    return _checked_corners(path, np.concatenate(sizes) if sizes else np.zeros(0, np.int64),
                            np.concatenate(corners) if corners else np.zeros(0), vertex_count,
                            numbers, row0)


def _compiled_rows(buf, starts, walked=False):
    """Whether the compiled scanner should read these rows: a large file, or rows that
    numpy cannot split (several lists: a Python walk, ~10 us a row) numerous enough that
    loading numba costs less (WALK_ROWS)."""
    return kernel.worth_it(len(buf)) or (
        walked and len(starts) >= WALK_ROWS and kernel.kernels() is not None)


def _kinds(element, collected=()):
    """Per property of ``element``, for :func:`.kernel.scan_ply_rows`: 0 scalar, 1 a
    list named in ``collected``, 2 another list."""
    return [0 if kind == "scalar" else 1 if name in collected else 2
            for name, kind, _ in element.properties]


def _checked_corners(path, sizes, corners, vertex_count, numbers, row0):
    bad = np.flatnonzero(~((corners >= 0) & (corners < vertex_count)
                           & (corners == np.floor(corners))))
    if len(bad):
        face = int(np.searchsorted(np.cumsum(sizes), bad[0], side="right"))
        value = float(corners[bad[0]])
        shown = f"{int(value)}" if abs(value) < 1e15 and value == int(value) else f"{value:g}"
        raise AssetError(f"{path}: face {face + 1} refers to vertex {shown} but the PLY has "
                         f"{vertex_count} vertices (0-based)")
    return sizes.astype(np.int64), corners.astype(np.int64)


def _walk_rows(path, buf, starts, ends, element, numbers, row0, vertex_count=None):
    """Rows checked one by one against the element's properties (elements with several
    lists); for the face element also its (sizes, corners)."""
    sizes, corners = [], []
    for i, (s, e) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        tokens = bytes(buf[s:e]).split()
        at = 0
        for name, kind, _ in element.properties:
            if at >= len(tokens):
                raise _count_error(path, numbers, row0 + i, element, len(tokens), "more")
            if kind == "scalar":
                at += 1
                continue
            try:
                count = float(tokens[at])
                whole = math.isfinite(count) and count >= 0 and count == int(count)
                items = [float(t) for t in tokens[at + 1:at + 1 + int(count)]] if whole else []
            except ValueError:
                raise AssetError(f"{path}: line {numbers(row0 + i)}: a {shown(name)} list that is "
                                 "not numbers") from None
            if not whole or len(items) != count:
                raise AssetError(f"{path}: line {numbers(row0 + i)}: a {shown(name)} count of "
                                 f"{count:g} does not fit the row")
            if name in FACE_LISTS:
                sizes.append(int(count))
                corners.extend(items)
            at += 1 + int(count)
        if at != len(tokens):
            raise _count_error(path, numbers, row0 + i, element, len(tokens), at)
        try:
            [float(t) for t in tokens]
        except ValueError:
            raise AssetError(f"{path}: line {numbers(row0 + i)}: a value that is not a "
                             "number") from None
    if vertex_count is None:
        return None
    return _checked_corners(path, np.asarray(sizes, np.int64), np.asarray(corners, np.float64),
                            vertex_count, numbers, row0)


def _check_rows(path, buf, starts, ends, element, numbers, row0):
    """Rows of another element: numbers, as many as its properties ask for."""
    if not len(starts):
        return
    lists = any(kind == "list" for _, kind, _ in element.properties)
    if _compiled_rows(buf, starts, walked=lists) and kernel.scan_ply_rows(
            buf, starts, ends, _kinds(element)) is not None:
        return
    if lists:
        _walk_rows(path, buf, starts, ends, element, numbers, row0)
        return
    for lo, s, e in _blocks(starts, ends):
        _scalar_rows(path, buf, s, e, element, numbers, row0 + lo)


def _scalar_rows(path, buf, starts, ends, element, numbers, first):
    """(token starts, token ends, values), each (rows, properties), of a block of rows of
    scalars only, ``first`` the body row of its first; an AssetError naming the line of a
    row with another count of values or a value that is not a number."""
    p = len(element.properties)
    ts, te, per_line = _tokens(buf, starts, ends)
    bad = np.flatnonzero(per_line != p)
    if len(bad):
        raise _count_error(path, numbers, first + int(bad[0]), element, int(per_line[bad[0]]), p)
    values = _parse_numbers(buf, ts, te, path, numbers, first, lambda i: first + i // p)
    return ts.reshape(-1, p), te.reshape(-1, p), values.reshape(-1, p)


# --------------------------------------------------------------------------- writing
def _values_text(values, precs):
    """A replacement's text maker (:func:`..text_io.splice_pieces`) for the rows of
    ``values`` (n, m): each row's m numbers, single spaces between them."""
    m = values.shape[1]
    stored = values.copy()
    for c, prec in enumerate(precs):
        if prec == 9:  # a float property: the float32 it will read back as
            stored[:, c] = _float32(stored[:, c])
    if m == 3 and len(set(precs)) == 1:
        return text_io.formatted(stored, b"", precs[0])
    fmt = " ".join(f"%.{p}g" for p in precs)

    def make(rows):
        return text_io.python_lines(stored[rows], fmt)
    return make
