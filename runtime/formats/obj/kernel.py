"""The OBJ room's compiled half (optional: numba): one pass over an OBJ's bytes classifies
its lines and parses ``v``/``vn`` numbers and ``f``/``l``/``p`` corners, giving exactly
what the numpy/Python reader (:mod:`.document`) gives; anything unusual (a malformed or
out-of-range index, a vertex with extra columns) returns a status and that reader, which
owns every error message, is used. Only files of at least ``text_io_kernel.MIN_BYTES``
take this path; its own self-test runs when it is compiled, and a failure turns off only
this scanner.
"""


import numpy as np

from ..text_io_kernel import (IRREGULAR, OK, TextKernels, _index, _line_span,  # noqa: F401
                              _number)

V, VN, VT, ELEMENT, MTLLIB, OTHER = 1, 2, 3, 4, 6, 0  # line kinds, as document's

_HELPERS = ("_number", "_index", "_line_span", "_line_kind", "_element")


def _line_kind(buf, s, ce):
    """The kind of the line buf[s:ce] from its first bytes: V, VN, VT, ELEMENT (f, l, p),
    MTLLIB or OTHER."""
    c0 = buf[s] if s < ce else 0
    c1 = buf[s + 1] if s + 1 < ce else 0
    c2 = buf[s + 2] if s + 2 < ce else 0
    if c0 == 118 and (c1 == 32 or c1 == 9):
        return V
    if c0 == 118 and c1 == 110 and (c2 == 32 or c2 == 9):
        return VN
    if c0 == 118 and c1 == 116 and (c2 == 32 or c2 == 9):
        return VT
    if (c0 == 102 or c0 == 108 or c0 == 112) and (c1 == 32 or c1 == 9):
        return ELEMENT
    if (ce - s > 6 and c0 == 109 and c1 == 116 and c2 == 108 and buf[s + 3] == 108
            and buf[s + 4] == 105 and buf[s + 5] == 98 and (buf[s + 6] == 32 or buf[s + 6] == 9)):
        return MTLLIB
    return OTHER


def _element(buf, j, ce, nv, nvt, nvn, corner_v, corner_n1, nc):
    """The corners of an f/l/p line, buf[j:ce], into corner_v (vertex) and corner_n1
    (normal + 1, 0: none) from index nc: the index after its last corner, or -1 for
    anything irregular (a malformed or out-of-range index)."""
    while True:
        while j < ce and (buf[j] == 32 or buf[j] == 9):
            j += 1
        if j >= ce:
            return nc
        a, j = _index(buf, j, ce)
        if j < 0 or a == 0:
            return -1
        b = 0
        c = 0
        if j < ce and buf[j] == 47:
            b, j = _index(buf, j + 1, ce)
            if j < 0:
                return -1
            if j < ce and buf[j] == 47:
                c, j = _index(buf, j + 1, ce)
                if j < 0 or c == 0:
                    return -1
        if j < ce and not (buf[j] == 32 or buf[j] == 9):
            return -1
        vi = a - 1 if a > 0 else a + nv
        if vi < 0 or vi >= nv:
            return -1
        if b != 0:
            ti = b - 1 if b > 0 else b + nvt
            if ti < 0 or ti >= nvt:
                return -1
        if c != 0:
            ni = c - 1 if c > 0 else c + nvn
            if ni < 0 or ni >= nvn:
                return -1
            corner_n1[nc] = ni + 1
        corner_v[nc] = vi
        nc += 1


def _scan(buf, starts, ends, kind, pos, nrm, unsure_v, unsure_n, sizes, is_face, corner_v,
          corner_n1, v_line, vn_line, counts):
    """One pass over an OBJ's bytes, filling arrays sized by upper bounds (lines for the
    per-line arrays, bytes / 2 for corners): untouched pages cost no memory. corner_n1
    holds normal index + 1 (0: none) and must come zeroed. ``counts`` gets lines, v, vn,
    vt, elements, corners. Returns OK or IRREGULAR (then the caller uses the numpy/Python
    reader)."""
    n = len(buf)
    line = 0
    nv = nvn = nvt = ne = nc = 0
    i = 0
    while i < n:
        s = i
        e, ce = _line_span(buf, s, n)  # ce: the content's end (before a CR)
        i = e + 1  # past the newline
        k = _line_kind(buf, s, ce)
        starts[line] = s
        ends[line] = e
        kind[line] = k
        if k == V or k == VN:
            j = s + (1 if k == V else 2)
            for col in range(3):
                j = (_number(buf, j, ce, pos, nv, col, unsure_v) if k == V
                     else _number(buf, j, ce, nrm, nvn, col, unsure_n))
                if j < 0:
                    return IRREGULAR
            while j < ce and (buf[j] == 32 or buf[j] == 9):
                j += 1
            if j != ce:  # a tail (w, colours) or a fourth number
                return IRREGULAR
            if k == V:
                v_line[nv] = line
                nv += 1
            else:
                vn_line[nvn] = line
                nvn += 1
        elif k == VT:
            nvt += 1
        elif k == ELEMENT:
            first = nc
            nc = _element(buf, s + 1, ce, nv, nvt, nvn, corner_v, corner_n1, nc)
            if nc < 0:
                return IRREGULAR
            sizes[ne] = nc - first
            is_face[ne] = buf[s] == 102
            ne += 1
        line += 1
    counts[0] = line
    counts[1] = nv
    counts[2] = nvn
    counts[3] = nvt
    counts[4] = ne
    counts[5] = nc
    return OK


def _scan_arrays(buf):
    """Upper-bound-sized arrays for :func:`_scan` (lines <= newlines + 1, corners <=
    bytes / 2: every corner takes a digit and a separator)."""
    lines = int(np.count_nonzero(buf == 10)) + 1
    corners = len(buf) // 2 + 1
    return (np.empty(lines, np.int64), np.empty(lines, np.int64), np.empty(lines, np.int8),
            np.empty((lines, 3)), np.empty((lines, 3)), np.zeros(lines, np.bool_),
            np.zeros(lines, np.bool_), np.empty(lines, np.int64), np.empty(lines, np.bool_),
            np.empty(corners, np.int64), np.zeros(corners, np.int64), np.empty(lines, np.int64),
            np.empty(lines, np.int64), np.zeros(6, np.int64))


def scan_obj(raw):
    """Parse an OBJ's bytes with the compiled scanner.

    Returns None (use the numpy/Python reader) or a dict: starts, ends (line byte spans,
    the newline excluded), kind (per line), positions (n, 3), normals (m, 3), v_line (n,),
    vn_line (m,), sizes (e,), is_face (e,), corner_v (c,), corner_n (c,) (-1: no normal;
    None when the file has no normals).
    """
    k = kernels()
    buf = np.frombuffer(raw, dtype=np.uint8)
    arrays = _scan_arrays(buf)
    if k["scan"](buf, *arrays) != OK:
        return None
    (starts, ends, kind, pos, nrm, unsure_v, unsure_n, sizes, is_face, corner_v, corner_n1,
     v_line, vn_line, counts) = arrays
    lines, nv, nvn, _, ne, nc = (int(c) for c in counts)
    span = np.int32 if len(buf) < 2 ** 31 else np.int64  # kept with the document: half
    out = {"starts": starts[:lines].astype(span), "ends": ends[:lines].astype(span),
           "kind": kind[:lines],
           "positions": pos[:nv], "normals": nrm[:nvn], "v_line": v_line[:nv],
           "vn_line": vn_line[:nvn], "sizes": sizes[:ne], "is_face": is_face[:ne],
           "corner_v": corner_v[:nc],
           "corner_n": np.subtract(corner_n1[:nc], 1, out=corner_n1[:nc]) if nvn else None}
    for rows, unsure, line_of in ((out["positions"], unsure_v[:nv], out["v_line"]),
                                  (out["normals"], unsure_n[:nvn], out["vn_line"])):
        for r in np.flatnonzero(unsure).tolist():  # Python's float: correctly rounded too
            li = line_of[r]
            tokens = bytes(buf[starts[li]:ends[li]]).split()
            try:
                rows[r] = [float(t) for t in tokens[1:4]]
            except ValueError:
                return None
    return out


def _first_use(corner_n, corner_v, out):
    """out[g] = the vertex of the first corner naming normal g, for each g no earlier
    corner named (out must come as -1): np.unique's first occurrences, in one pass and
    no memory."""
    for c in range(len(corner_n)):
        g = corner_n[c]
        if 0 <= g < len(out) and out[g] < 0:
            out[g] = corner_v[c]


def _self_test(found):
    """Compile the scanner and the first-use pass now on tiny inputs and check them."""
    raw = b"v 1.5 -2 3e2\r\nvn 0 0 1\nf 1//1 1//1 1//1\n"
    buf = np.frombuffer(raw, np.uint8)
    arrays = _scan_arrays(buf)
    found["scan"](buf, *arrays)
    if arrays[-1].tolist() != [3, 1, 1, 0, 1, 3] or arrays[3][0].tolist() != [1.5, -2.0, 300.0]:
        raise RuntimeError(f"scanner self-test failed: {arrays[-1].tolist()}")
    first = np.full(3, -1, np.int64)
    found["first_use"](np.array([2, -1, 0, 2, 0]), np.array([5, 6, 7, 8, 9]), first)
    if first.tolist() != [7, -1, 5]:
        raise RuntimeError("first-use self-test failed")


_KERNELS = TextKernels(globals(), {"scan": _scan, "first_use": _first_use},
                   helpers=_HELPERS, self_test=_self_test)
# worth_it(size), prefetch(path), status(), kernels(): see text_io_kernel.TextKernels
worth_it, prefetch, status, kernels = (_KERNELS.worth_it, _KERNELS.prefetch_for, _KERNELS.status,
                                       _KERNELS.get)
