"""Compiled reading and writing of large text assets (optional: numba, the 'fast' extra).

One pass over the bytes of an OBJ classifies its lines and parses ``v``/``vn`` numbers
and ``f``/``l``/``p`` corners (likewise the rows of an ``.xyz`` cloud and of an ASCII
PLY element); writing splices newly formatted lines (or values) into the original
bytes, piece by piece (:func:`splice_pieces`, which with :func:`format_lines` also runs
without numba, in numpy and Python). Both give exactly what the numpy/Python path gives:

- numbers are read with the exact fast path of decimal conversion (an integer mantissa
  of at most 15 digits times a power of ten up to 10^22 is one correctly rounded float
  operation); any other number is marked and parsed by Python's ``float``;
- numbers are written as ``%.{p}g`` would: the scaled value's fraction is checked
  against the rounding boundary with a margin above the arithmetic's error bound, and
  the few values too close to call (or outside 1e-14..1e30) are formatted by Python;
- anything unusual (a malformed or out-of-range index, a vertex with extra columns,
  nothing but three numbers expected) returns a status, and the caller uses the
  numpy/Python reader, which owns every error message.

numba is imported on first use (~0.5 s once per process), so callers use these only for
large files (``worth_it``). Compiled code is cached on disk after the first use.
"""

import math
import os

import numpy as np

from ..compiled import Kernels

MIN_BYTES = 16 << 20  # measured break-even ~12 MiB: below it numba's import and loading dominate

OK, IRREGULAR = 0, 1
V, VN, VT, ELEMENT, MTLLIB, OTHER = 1, 2, 3, 4, 6, 0  # line kinds, as obj_document's

POW10 = np.array([10.0 ** i for i in range(23)])  # exact doubles 1e0 .. 1e22

_HELPERS = ("_number", "_index", "_digits", "_put_g", "_tokens_into")


def worth_it(size):
    """Whether a file of ``size`` bytes should take the compiled path (and numba is there)."""
    return size >= MIN_BYTES and kernels() is not None


def prefetch(path):
    """Start loading the kernels in the background when ``path`` is large enough to use
    them (see :meth:`neuralmls.runtime.compiled.Kernels.prefetch`)."""
    try:
        size = os.stat(path).st_size
    except OSError:
        return
    if size >= MIN_BYTES:
        _KERNELS.prefetch()


def status():
    """'compiled (numba X)', or why the numpy/Python readers and writers are used."""
    return _KERNELS.status()


def kernels():
    """{name: compiled function}, or None when numba is missing or cannot compile
    (``_KERNELS.error`` says why)."""
    return _KERNELS.get()


# ----------------------------------------------------------------------------- reading
def _number(buf, i, end, out, row, col, unsure):
    """Parse one decimal number at buf[i:] (after whitespace). Returns the index after it,
    or -1 when the token is not a number. Sets unsure[row] when the exact fast path does
    not apply (the caller re-parses that row)."""
    n = end
    while i < n and (buf[i] == 32 or buf[i] == 9):
        i += 1
    if i >= n:
        return -1
    neg = False
    if buf[i] == 45 or buf[i] == 43:
        neg = buf[i] == 45
        i += 1
    mant = 0
    digits = 0
    scale = 0
    seen = False
    while i < n and 48 <= buf[i] <= 57:
        seen = True
        if mant or buf[i] != 48:
            if digits < 19:
                mant = mant * 10 + (buf[i] - 48)
                digits += 1
            else:
                scale += 1
                unsure[row] = True
        i += 1
    if i < n and buf[i] == 46:
        i += 1
        while i < n and 48 <= buf[i] <= 57:
            seen = True
            if mant or buf[i] != 48:
                if digits < 19:
                    mant = mant * 10 + (buf[i] - 48)
                    digits += 1
                    scale -= 1
                else:
                    unsure[row] = True
            else:
                scale -= 1
            i += 1
    if not seen:
        return -1
    if i < n and (buf[i] == 101 or buf[i] == 69):
        i += 1
        eneg = False
        if i < n and (buf[i] == 45 or buf[i] == 43):
            eneg = buf[i] == 45
            i += 1
        e = 0
        edigits = 0
        while i < n and 48 <= buf[i] <= 57:
            if e < 100000:
                e = e * 10 + (buf[i] - 48)
            edigits += 1
            i += 1
        if not edigits:
            return -1
        scale += -e if eneg else e
    if i < n and not (buf[i] == 32 or buf[i] == 9 or buf[i] == 13):
        return -1
    if digits > 15 or scale > 22 or scale < -22:
        unsure[row] = True
        value = 0.0
    elif mant == 0:
        value = 0.0
    elif scale >= 0:
        value = float(mant) * POW10[scale]
    else:
        value = float(mant) / POW10[-scale]
    out[row, col] = -value if neg else value
    return i


def _index(buf, i, end):
    """(value, index after it) of a signed integer at buf[i:end]; value 0 = absent/bad
    (0 is never a valid OBJ index); index -1 when malformed."""
    neg = False
    if i < end and buf[i] == 45:
        neg = True
        i += 1
    v = 0
    d = 0
    while i < end and 48 <= buf[i] <= 57:
        if v < 1 << 40:
            v = v * 10 + (buf[i] - 48)
        d += 1
        i += 1
    if d == 0:
        return 0, (i if not neg else -1)
    return (-v if neg else v), i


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
        while i < n and buf[i] != 10:
            i += 1
        e = i
        i += 1  # past the newline
        ce = e - 1 if e > s and buf[e - 1] == 13 else e  # content end (before a CR)
        c0 = buf[s] if s < ce else 0
        c1 = buf[s + 1] if s + 1 < ce else 0
        c2 = buf[s + 2] if s + 2 < ce else 0
        k = OTHER
        if c0 == 118 and (c1 == 32 or c1 == 9):
            k = V
        elif c0 == 118 and c1 == 110 and (c2 == 32 or c2 == 9):
            k = VN
        elif c0 == 118 and c1 == 116 and (c2 == 32 or c2 == 9):
            k = VT
        elif (c0 == 102 or c0 == 108 or c0 == 112) and (c1 == 32 or c1 == 9):
            k = ELEMENT
        elif (ce - s > 6 and c0 == 109 and c1 == 116 and c2 == 108 and buf[s + 3] == 108
              and buf[s + 4] == 105 and buf[s + 5] == 98 and (buf[s + 6] == 32 or buf[s + 6] == 9)):
            k = MTLLIB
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
            j = s + 1
            corners = 0
            while True:
                while j < ce and (buf[j] == 32 or buf[j] == 9):
                    j += 1
                if j >= ce:
                    break
                a, j = _index(buf, j, ce)
                if j < 0 or a == 0:
                    return IRREGULAR
                b = 0
                c = 0
                if j < ce and buf[j] == 47:
                    b, j = _index(buf, j + 1, ce)
                    if j < 0:
                        return IRREGULAR
                    if j < ce and buf[j] == 47:
                        c, j = _index(buf, j + 1, ce)
                        if j < 0 or c == 0:
                            return IRREGULAR
                if j < ce and not (buf[j] == 32 or buf[j] == 9):
                    return IRREGULAR
                vi = a - 1 if a > 0 else a + nv
                if vi < 0 or vi >= nv:
                    return IRREGULAR
                if b != 0:
                    ti = b - 1 if b > 0 else b + nvt
                    if ti < 0 or ti >= nvt:
                        return IRREGULAR
                if c != 0:
                    ni = c - 1 if c > 0 else c + nvn
                    if ni < 0 or ni >= nvn:
                        return IRREGULAR
                    corner_n1[nc] = ni + 1
                corner_v[nc] = vi
                nc += 1
                corners += 1
            sizes[ne] = corners
            is_face[ne] = c0 == 102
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


# ----------------------------------------------------------------------------- ASCII PLY
def _scan_ply(buf, starts, ends, kinds, want, run_first, run_last, out, spans, unsure, sizes,
              items, scratch, flags, junk):
    """One pass over an ASCII PLY element's rows (line spans ``starts``/``ends``): every
    token must be a number, each row exactly its properties' values. kinds per property:
    0 a scalar (column c goes to out[row, want[c]]; want -1: only checked), 1 the list
    whose counts go to sizes[row] and items to ``items`` (flat), 2 another list (checked).
    run_first / run_last name, per output slot, the run whose span (spans[row, 2 run],
    spans[row, 2 run + 1]) it starts / ends (-1: none). Sets unsure[row] where a wanted
    value needs Python; values only checked may be inexact (``junk`` takes their flag),
    counts and collected items may not. Returns OK, or IRREGULAR for anything else (the
    numpy reader then owns every message); flags[1] gets the item count."""
    nitems = 0
    nprops = len(kinds)
    for r in range(len(starts)):
        j = starts[r]
        e = ends[r]
        prop = 0
        left = 0  # items still to come in the current list
        while True:
            while j < e and (buf[j] == 32 or buf[j] == 9 or buf[j] == 13):
                j += 1
            if j >= e:
                break
            s = j
            if left > 0:
                if kinds[prop] == 1:
                    j = _number(buf, j, e, scratch, 0, 0, flags)  # flags[0]: unsure
                    if nitems >= items.shape[0]:
                        return IRREGULAR
                    items[nitems, 0] = scratch[0, 0]
                    nitems += 1
                else:
                    j = _number(buf, j, e, scratch, 0, 0, junk)
                left -= 1
                if left == 0:
                    prop += 1
            elif prop >= nprops:
                return IRREGULAR
            elif kinds[prop] == 0:
                slot = want[prop]
                if slot >= 0:
                    j = _number(buf, j, e, out, r, slot, unsure)
                    if run_first[slot] >= 0:
                        spans[r, 2 * run_first[slot]] = s
                    if run_last[slot] >= 0:
                        spans[r, 2 * run_last[slot] + 1] = j
                else:
                    j = _number(buf, j, e, scratch, 0, 0, junk)
                prop += 1
            else:
                j = _number(buf, j, e, scratch, 0, 0, flags)
                v = scratch[0, 0]
                if j < 0 or flags[0] or v < 0 or v != math.floor(v) or v > 1e9:
                    return IRREGULAR
                c = int(v)
                if kinds[prop] == 1:
                    sizes[r] = c
                if c == 0:
                    prop += 1
                else:
                    left = c
            if j < 0 or flags[0]:
                return IRREGULAR
        if prop != nprops or left:
            return IRREGULAR
    flags[1] = nitems
    return OK


def scan_ply_rows(raw, starts, ends, kinds, want=(), runs=(), scan=None):
    """Parse an ASCII PLY element's rows with the compiled scanner, or None (use the
    numpy reader: anything irregular, or numba missing).

    starts, ends : (n,) line spans
    kinds : per property, 0 scalar, 1 the list to collect (one at most), 2 another list
    want : per property, the output slot of a scalar kept (-1: not kept)
    runs : [(first slot, last slot)] whose byte spans are wanted
    scan : the compiled scanner (default: the loaded kernels')
    returns : {"values": (n, slots) float64, "spans": (n, 2 runs) int64, "unsure": (n,)
        bool (rows whose kept values need Python), "sizes": (n,) the collected list's
        counts, "items": (m,) float64 its items}
    """
    if scan is None:
        k = kernels()
        if k is None:
            return None
        scan = k["scan_ply"]
    buf = np.frombuffer(raw, dtype=np.uint8)
    n = len(starts)
    kinds = np.asarray(kinds, dtype=np.int64)
    want = np.asarray(list(want) or [-1] * len(kinds), dtype=np.int64)
    if len(want) != len(kinds) or (kinds == 1).sum() > 1 or not np.isin(kinds, (0, 1, 2)).all():
        raise ValueError("scan_ply_rows: one want per property, kinds 0/1/2, one list kept")
    slots = int(want.max(initial=-1)) + 1
    run_first = np.full(max(slots, 1), -1, np.int64)
    run_last = np.full(max(slots, 1), -1, np.int64)
    for i, (a, b) in enumerate(runs):
        run_first[a], run_last[b] = i, i
    out = np.empty((n, max(slots, 1)))
    spans = np.empty((n, 2 * max(len(runs), 1)), np.int64)
    unsure = np.zeros(n, np.bool_)
    collect = bool((kinds == 1).any())
    sizes = np.zeros(n if collect else 1, np.int64)
    cap = (int(ends[-1]) - int(starts[0])) // 2 + 1 if collect and n else 1
    items = np.empty((cap, 1))
    flags = np.zeros(2, np.int64)
    if scan(buf, np.asarray(starts, np.int64), np.asarray(ends, np.int64), kinds, want,
            run_first, run_last, out, spans, unsure, sizes, items, np.empty((1, 1)),
            flags, np.zeros(1, np.bool_)) != OK:
        return None
    return {"values": out[:, :slots], "spans": spans[:, :2 * len(runs)], "unsure": unsure,
            "sizes": sizes if collect else None, "items": items[:int(flags[1]), 0]}


# ----------------------------------------------------------------------------- .xyz
def _scan_xyz(buf, starts, ends, point_line, pos, nrm, has6, tail3, tail6, unsure, counts):
    """One pass over an ASCII ``.xyz`` (space/tab separated; see :func:`scan_xyz`): every
    line's span, and for point lines (not blank, not '#') the first three numbers, the
    next three when they are numbers (has6), and where the columns after the third and
    the sixth begin. counts gets (lines, points). Returns OK or IRREGULAR."""
    n = len(buf)
    line = 0
    npt = 0
    i = 0
    while i < n:
        s = i
        while i < n and buf[i] != 10:
            i += 1
        e = i
        i += 1
        ce = e - 1 if e > s and buf[e - 1] == 13 else e
        starts[line] = s
        ends[line] = e
        j = s
        while j < ce and (buf[j] == 32 or buf[j] == 9):
            j += 1
        if j < ce and buf[j] != 35:  # a point line
            for col in range(3):
                j = _number(buf, j, ce, pos, npt, col, unsure)
                if j < 0:
                    return IRREGULAR
            tail3[npt] = j
            k = j
            ok = True
            for col in range(3):
                while k < ce and (buf[k] == 32 or buf[k] == 9):
                    k += 1
                if k >= ce:
                    ok = False
                    break
                k = _number(buf, k, ce, nrm, npt, col, unsure)
                if k < 0:  # a word where Python might still read a number: its reader
                    return IRREGULAR
            has6[npt] = ok
            tail6[npt] = k if ok else j
            point_line[npt] = line
            npt += 1
        line += 1
    counts[0] = line
    counts[1] = npt
    return OK


def _tokens_into(buf, a, b, out, p):
    """Copy the whitespace-separated tokens of buf[a:b] to out[p:], each after one space
    (Python's ``"".join(" " + t for t in text.split())``). Returns the new end."""
    i = a
    while i < b:
        while i < b and (buf[i] == 32 or buf[i] == 9):
            i += 1
        if i >= b:
            break
        out[p] = 32
        p += 1
        while i < b and not (buf[i] == 32 or buf[i] == 9):
            out[p] = buf[i]
            p += 1
            i += 1
    return p


def _render_xyz(buf, starts, ends, point_line, tails, xyz, xyz_off, nrm, nrm_off, use_n, out):
    """The file with each point line rebuilt as new x y z [new normals] + its remaining
    columns (single spaces) + its own line ending; other lines as they are."""
    p = 0
    pt = 0
    lines = len(starts)
    for li in range(lines):
        s = starts[li]
        e = ends[li]
        has_nl = e < len(buf)
        if pt < len(point_line) and point_line[pt] == li:
            ce = e - 1 if e > s and buf[e - 1] == 13 else e
            a, b = xyz_off[pt], xyz_off[pt + 1]
            out[p:p + b - a] = xyz[a:b]
            p += b - a
            if use_n:
                a, b = nrm_off[pt], nrm_off[pt + 1]
                out[p:p + b - a] = nrm[a:b]
                p += b - a
            p = _tokens_into(buf, tails[pt], ce, out, p)
            if ce < e:
                out[p] = 13
                p += 1
            pt += 1
        else:
            out[p:p + e - s] = buf[s:e]
            p += e - s
        if has_nl:
            out[p] = 10
            p += 1
    return p


def xyz_fast_path(raw):
    """Whether the compiled ``.xyz`` reader applies: ASCII, no commas, no line separators
    Python's ``splitlines`` knows besides \\n and \\r\\n, no other whitespace."""
    buf = np.frombuffer(raw, dtype=np.uint8)
    if (buf >= 128).any() or (buf == 44).any():
        return False
    controls = buf < 32
    if controls.any():
        odd = controls & (buf != 9) & (buf != 10) & (buf != 13)
        if odd.any():
            return False
        cr = np.flatnonzero(buf == 13)
        if len(cr) and (cr[-1] + 1 >= len(buf) or (buf[cr + 1] != 10).any()):
            return False
    return True


def scan_xyz(raw):
    """Parse a ``.xyz`` with the compiled scanner: None (use the Python reader) or a dict
    of starts, ends, point_line, positions, tail3, and - when columns 4-6 are numbers on
    every point line - column_normals and tail6."""
    k = kernels()
    buf = np.frombuffer(raw, dtype=np.uint8)
    lines = int(np.count_nonzero(buf == 10)) + 1
    starts, ends = np.empty(lines, np.int64), np.empty(lines, np.int64)
    point_line, tail3, tail6 = (np.empty(lines, np.int64) for _ in range(3))
    pos, nrm = np.empty((lines, 3)), np.empty((lines, 3))
    has6, unsure = np.zeros(lines, np.bool_), np.zeros(lines, np.bool_)
    counts = np.zeros(2, np.int64)
    if k["scan_xyz"](buf, starts, ends, point_line, pos, nrm, has6, tail3, tail6, unsure,
                     counts) != OK:
        return None
    nl, npt = int(counts[0]), int(counts[1])
    if npt == 0:  # the Python reader's message
        return None
    six = bool(has6[:npt].all())
    for r in np.flatnonzero(unsure[:npt]).tolist():  # Python's float: correctly rounded too
        li = point_line[r]
        tokens = bytes(buf[starts[li]:ends[li]]).split()
        try:
            pos[r] = [float(t) for t in tokens[:3]]
            if has6[r]:
                nrm[r] = [float(t) for t in tokens[3:6]]
        except ValueError:
            return None
    return {"starts": starts[:nl], "ends": ends[:nl], "point_line": point_line[:npt],
            "positions": pos[:npt], "tail3": tail3[:npt],
            "column_normals": nrm[:npt] if six else None, "tail6": tail6[:npt] if six else None}


def render_xyz(raw, scan, positions, normals, use_normals):
    """The rebuilt file (uint8 array) as the Python writer would produce it."""
    k = kernels()
    buf = np.frombuffer(raw, dtype=np.uint8)
    xyz, xyz_off = format_lines(positions, b"", 9)
    if use_normals:
        nrm, nrm_off = format_lines(normals, b" ", 7)
        tails = scan["tail6"]
    else:
        nrm, nrm_off = np.zeros(0, np.uint8), np.zeros(1, np.int64)
        tails = scan["tail3"]
    out = np.empty(len(buf) + len(xyz) + len(nrm) + len(scan["point_line"]) + 1, np.uint8)
    size = k["render_xyz"](buf, scan["starts"], scan["ends"], scan["point_line"],
                           np.ascontiguousarray(tails, np.int64), xyz, xyz_off, nrm, nrm_off,
                           bool(use_normals), out)
    return out[:size]


# ----------------------------------------------------------------------------- writing
def _digits(a, prec):
    """(d, e, ok): a > 0 rounded to ``prec`` significant digits is d·10^(e-prec+1) with
    10^(prec-1) <= d < 10^prec; ok False when the rounding is too close to call exactly
    (the value's scaled fraction within 4x the arithmetic's error of one half) or the
    scale is beyond 10^±22."""
    e = int(math.floor(math.log10(a)))
    lo = POW10[prec - 1]
    for _ in range(4):
        k = prec - 1 - e
        if k > 22 or k < -22:
            return 0, e, False
        y = a * POW10[k] if k >= 0 else a / POW10[-k]  # one correctly rounded operation
        if y < lo:
            e -= 1
            continue
        if y >= lo * 10.0:
            e += 1
            continue
        f = math.floor(y)
        frac = y - f
        if abs(frac - 0.5) <= y * 4.5e-16:
            return 0, e, False
        d = int(f) + (1 if frac > 0.5 else 0)
        if d >= int(lo) * 10:  # rounded up to the next power of ten
            d //= 10
            e += 1
        return d, e, True
    return 0, e, False


def _put_g(x, prec, out, p, dig):
    """Write ``%.{prec}g`` of x at out[p:]; returns the new end, or -1 if not exact.
    dig : (prec,) uint8 scratch."""
    if x == 0.0:
        if math.copysign(1.0, x) < 0:
            out[p] = 45
            p += 1
        out[p] = 48
        return p + 1
    a = x
    if x < 0:
        out[p] = 45
        p += 1
        a = -x
    d, e, ok = _digits(a, prec)
    if not ok:
        return -1
    for i in range(prec - 1, -1, -1):
        dig[i] = 48 + d % 10
        d //= 10
    last = prec - 1
    while last > 0 and dig[last] == 48:
        last -= 1
    if e < -4 or e >= prec:  # exponent form: d.ddde+XX
        out[p] = dig[0]
        p += 1
        if last > 0:
            out[p] = 46
            p += 1
            for i in range(1, last + 1):
                out[p] = dig[i]
                p += 1
        out[p] = 101
        p += 1
        out[p] = 45 if e < 0 else 43
        p += 1
        ae = -e if e < 0 else e
        if ae >= 100:
            out[p] = 48 + ae // 100
            p += 1
        out[p] = 48 + (ae // 10) % 10
        out[p + 1] = 48 + ae % 10
        return p + 2
    if e >= 0:
        for i in range(e + 1):
            out[p] = dig[i]
            p += 1
        if last > e:
            out[p] = 46
            p += 1
            for i in range(e + 1, last + 1):
                out[p] = dig[i]
                p += 1
        return p
    out[p] = 48
    out[p + 1] = 46
    p += 2
    for _ in range(-e - 1):
        out[p] = 48
        p += 1
    for i in range(last + 1):
        out[p] = dig[i]
        p += 1
    return p


def _format_rows(values, prefix, prec, out, offsets, unsure):
    """Lines ``prefix x y z`` (%.{prec}g, single spaces) of every row into out, row r at
    out[offsets[r]:offsets[r + 1]]; rows with a number too close to call are left empty
    and flagged in ``unsure``. Returns the bytes written."""
    p = 0
    dig = np.empty(prec, np.uint8)
    for r in range(values.shape[0]):
        offsets[r] = p
        start = p
        for i in range(len(prefix)):
            out[p] = prefix[i]
            p += 1
        for c in range(3):
            if c:
                out[p] = 32
                p += 1
            p = _put_g(values[r, c], prec, out, p, dig)
            if p < 0:
                break
        if p < 0:
            unsure[r] = True
            p = start
    offsets[values.shape[0]] = p
    return p


def _splice(raw, starts, content_ends, lines, text, tstart, tlen, out):
    """out = raw with raw[starts[l]:content_ends[l]] replaced by text[tstart[i]:
    tstart[i] + tlen[i]] for l = lines[i] (ascending). Returns the bytes written."""
    p = 0
    src = 0
    for i in range(len(lines)):
        s = starts[lines[i]]
        n = s - src
        out[p:p + n] = raw[src:s]
        p += n
        a = tstart[i]
        out[p:p + tlen[i]] = text[a:a + tlen[i]]
        p += tlen[i]
        src = content_ends[lines[i]]
    n = len(raw) - src
    out[p:p + n] = raw[src:]
    return p + n


def _first_use(corner_n, corner_v, out):
    """out[g] = the vertex of the first corner naming normal g, for each g no earlier
    corner named (out must come as -1): np.unique's first occurrences, in one pass and
    no memory."""
    for c in range(len(corner_n)):
        g = corner_n[c]
        if 0 <= g < len(out) and out[g] < 0:
            out[g] = corner_v[c]


FORMAT_MIN_ROWS = 1 << 14  # fewer rows: Python formats them (no numba to load for them)


def _joined(texts):
    """(text bytes as uint8, offsets (n + 1,)) of a list of bytes, back to back."""
    offsets = np.zeros(len(texts) + 1, np.int64)
    np.cumsum([len(t) for t in texts], out=offsets[1:])
    return np.frombuffer(b"".join(texts), np.uint8), offsets


def python_lines(values, fmt):
    """(text bytes as uint8, offsets (n + 1,)) of ``fmt % row`` for each row of values
    (n, m), rows back to back: Python's own formatting (no numba needed)."""
    return _joined([(fmt % tuple(r)).encode("ascii") for r in np.asarray(values).tolist()])


def format_lines(values, prefix, prec, threads=None):
    """(text bytes as uint8, offsets (n + 1,)) of ``prefix x y z`` lines, exactly as
    ``prefix + "%.{prec}g %.{prec}g %.{prec}g" % row``; rows are formatted in blocks on
    ``threads`` threads (default: one per core; the kernel releases the GIL). Without
    numba, Python formats them (:func:`python_lines`)."""
    from ..cpu import default_threads, run_blocks
    values = np.ascontiguousarray(values, dtype=np.float64).reshape(-1, 3)
    if len(values) < FORMAT_MIN_ROWS or kernels() is None:
        return python_lines(values, prefix.decode("ascii") + " ".join([f"%.{prec}g"] * 3))
    threads = default_threads() if threads is None else max(1, int(threads))
    n = len(values)
    step = max(1 << 16, -(-n // threads))
    parts = run_blocks(lambda lo: _format_block(values[lo:lo + step], prefix, prec),
                       range(0, max(n, 1), step), threads, limit_blas=False)
    if len(parts) == 1:
        return parts[0]
    text = np.concatenate([t for t, _ in parts])
    base = np.cumsum([0] + [len(t) for t, _ in parts[:-1]])
    offsets = np.concatenate([o[:-1] + b for (_, o), b in zip(parts, base, strict=True)]
                             + [[len(text)]]).astype(np.int64)
    return text, offsets


def _format_block(values, prefix, prec):
    k = kernels()
    n = len(values)
    out = np.empty(n * (len(prefix) + 3 * (prec + 8)) + 1, np.uint8)
    offsets = np.empty(n + 1, np.int64)
    unsure = np.zeros(n, np.bool_)
    size = k["format"](values, np.frombuffer(prefix, np.uint8), prec, out, offsets, unsure)
    if not unsure.any():
        return out[:size], offsets
    # the rows too close to call get Python's text, spliced in (each such row is empty)
    rows = np.flatnonzero(unsure)
    fmt = prefix.decode() + " ".join([f"%.{prec}g"] * 3)
    fixed = [(fmt % tuple(values[r].tolist())).encode() for r in rows.tolist()]
    lengths = np.array([len(f) for f in fixed], np.int64)
    text = np.frombuffer(b"".join(fixed), np.uint8)
    tstart = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    merged = np.empty(size + int(lengths.sum()), np.uint8)
    k["splice"](out[:size], offsets[:-1], offsets[1:], rows.astype(np.int64), text, tstart,
                lengths, merged)
    grown = np.zeros(n, np.int64)
    grown[rows] = lengths
    return merged, offsets + np.concatenate([[0], np.cumsum(grown)])


def _splice_numpy(raw, starts, content_ends, lines, text, tstart, tlen, out):
    """:func:`_splice` in numpy (no numba): one gather over the raw and text bytes."""
    s, e = starts[lines], content_ends[lines]
    raw_from = np.concatenate([[0], e])  # segments: raw, text, raw, text, ..., raw
    raw_len = np.concatenate([s, [len(raw)]]) - raw_from
    seg_from = np.empty(2 * len(s) + 1, np.int64)
    seg_len = np.empty(2 * len(s) + 1, np.int64)
    seg_from[0::2], seg_len[0::2] = raw_from, raw_len
    seg_from[1::2], seg_len[1::2] = tstart + len(raw), tlen
    total = int(seg_len.sum())
    pick = np.arange(total, dtype=np.int64) + np.repeat(
        seg_from - (np.cumsum(seg_len) - seg_len), seg_len)
    out[:total] = np.concatenate([raw, text])[pick]
    return total


SPLICE_LINES = 1 << 18  # replaced lines per output piece (a few MiB each)
SPLICE_LINES_NUMPY = 1 << 14  # the same without numba (its gather indexes every byte)
SPLICE_GAP = 1 << 20  # untouched bytes between replaced lines from which they go out as a view
SPLICE_BYTES = 1 << 26  # input bytes a piece spans at most (short gaps are copied into it)


def formatted(values, prefix, prec):
    """A replacement's text maker for :func:`splice_pieces`: rows -> (text, offsets) of
    those rows of ``values`` (n, 3) as :func:`format_lines` writes them."""
    values = np.asarray(values, dtype=np.float64).reshape(-1, 3)
    return lambda rows: format_lines(values[rows], prefix, prec)


def given(texts):
    """A replacement's text maker for :func:`splice_pieces` from a list of bytes."""
    return lambda rows: _joined([texts[r] for r in np.asarray(rows).tolist()])


def splice_pieces(raw, starts, ends, replacements):
    """``raw`` with whole lines replaced, keeping each line's ending (``\\n``, ``\\r\\n``,
    or none on an unterminated last line), in consecutive pieces (uint8 arrays; write
    each as is), so a large file's output never exists whole, next to its input or at all.

    Each piece holds at most SPLICE_LINES replaced lines and spans at most SPLICE_BYTES of
    the input, its replaced lines' text made for that piece alone; a stretch of at least
    SPLICE_GAP untouched bytes (an OBJ's ``vt`` or ``f`` block, the file's tail) goes out
    as a read-only view of ``raw``, not a copy.

    starts, ends : (lines,) byte spans of every line (the newline excluded)
    replacements : list of (line indices (r,), make) with make(rows) -> (text uint8,
        offsets (len(rows) + 1,)) the new text of those of its lines (:func:`formatted`,
        :func:`given`); any order across replacements (v and vn lines may interleave)
    """
    k = kernels() if worth_it(len(raw)) else None  # a small file: not worth loading numba
    splice = _splice_numpy if k is None else k["splice"]
    buf = np.frombuffer(raw, dtype=np.uint8)
    starts, ends = np.asarray(starts), np.asarray(ends)  # (int32 or int64: indexed first)
    sizes = [len(r[0]) for r in replacements]
    if not sum(sizes):
        yield buf
        return
    lines = np.concatenate([np.asarray(r[0], np.int64) for r in replacements])
    source = np.repeat(np.arange(len(replacements), dtype=np.int32), sizes)  # which replacement
    row = np.concatenate([np.arange(n, dtype=np.int64) for n in sizes])  # its row there
    if len(lines) > 1 and (np.diff(lines) <= 0).any():
        order = np.argsort(lines, kind="stable")
        lines, source, row = lines[order], source[order], row[order]
    # pieces: runs of replaced lines, cut after SPLICE_LINES lines or before a long gap
    apart = np.flatnonzero(np.diff(lines) > 1) + 1
    gaps = starts[lines[apart]].astype(np.int64) - ends[lines[apart - 1]]
    cuts = apart[gaps >= SPLICE_GAP].tolist()
    bounds, step = [], max(1, int(SPLICE_LINES if k is not None else SPLICE_LINES_NUMPY))
    budget = max(1, int(SPLICE_BYTES))
    for a, b in zip([0] + cuts, cuts + [len(lines)], strict=True):
        at = starts[lines[a:b]].astype(np.int64)  # a piece also ends after SPLICE_BYTES
        firsts = np.union1d(np.arange(0, b - a, step),
                            np.flatnonzero(np.diff((at - at[0]) // budget)) + 1) + a
        bounds += list(zip(firsts.tolist(), np.append(firsts[1:], b).tolist(), strict=True))
    lo = 0  # raw bytes before ``lo`` are out
    for first, last in bounds:
        piece_lines = lines[first:last]
        line_start = starts[piece_lines].astype(np.int64)
        line_end = ends[piece_lines].astype(np.int64)
        cr = (line_end > line_start) & (buf[np.maximum(line_end - 1, 0)] == 13)
        content_end = line_end - cr  # each replaced line's text ends here (its ending stays)
        if line_start[0] - lo >= SPLICE_GAP:
            yield buf[lo:line_start[0]]
            lo = int(line_start[0])
        texts, tstart = [], np.empty(last - first, np.int64)
        tlen, base = np.empty(last - first, np.int64), 0
        for j in np.unique(source[first:last]).tolist():
            at = np.flatnonzero(source[first:last] == j)
            text, offsets = replacements[j][1](row[first:last][at])
            texts.append(text)
            tstart[at] = offsets[:-1] + base
            tlen[at] = np.diff(offsets)
            base += len(text)
        text = texts[0] if len(texts) == 1 else np.concatenate(texts)
        hi = int(content_end[-1])
        size = hi - lo + int(tlen.sum() - (content_end - line_start).sum())
        out = np.empty(size, np.uint8)
        written = splice(buf[lo:hi], line_start - lo, content_end - lo,
                         np.arange(last - first, dtype=np.int64), text, tstart, tlen, out)
        yield out[:written]
        lo = hi
    if lo < len(buf):
        yield buf[lo:]


def _self_test(found):
    """Compile every kernel now on tiny inputs and check them against Python."""
    raw = b"v 1.5 -2 3e2\r\nvn 0 0 1\nf 1//1 1//1 1//1\n"
    buf = np.frombuffer(raw, np.uint8)
    arrays = _scan_arrays(buf)
    found["scan"](buf, *arrays)
    if arrays[-1].tolist() != [3, 1, 1, 0, 1, 3] or arrays[3][0].tolist() != [1.5, -2.0, 300.0]:
        raise RuntimeError(f"scanner self-test failed: {arrays[-1].tolist()}")
    values = np.array([[1.5, -2.0, 300.0], [1e-7, 123456789.0, -0.0]])
    out, offsets = np.empty(200, np.uint8), np.empty(3, np.int64)
    unsure = np.zeros(2, np.bool_)
    size = found["format"](values, np.frombuffer(b"v ", np.uint8), 9, out, offsets, unsure)
    want = "".join("v %.9g %.9g %.9g" % tuple(r) for r in values.tolist())
    if bytes(out[:size]).decode() != want or unsure.any():
        raise RuntimeError("formatter self-test failed")
    lines = np.array([0], np.int64)
    given = np.frombuffer(b"v 0 0 0", np.uint8)
    for source, text in ((buf, given), (buf, given.copy()), (buf.copy(), given)):
        # read-only or writable input and text (a file's bytes, given lines and Python's
        # numbers are read-only; format_lines' text and its own merge are not): numba
        # compiles each kind once, so all are cached here
        spliced = np.empty(64, np.uint8)
        n = found["splice"](source, np.array([0, 14, 23]), np.array([13, 22, 40]), lines, text,
                            np.array([0], np.int64), np.array([7], np.int64), spliced)
        if bytes(spliced[:n]) != b"v 0 0 0" + raw[13:]:
            raise RuntimeError("splice self-test failed")
    rows = np.frombuffer(b"1 2.5 x\n3 0 1 2 9\n", np.uint8)
    got = scan_ply_rows(rows.tobytes(), np.array([8]), np.array([17]), [1, 0],
                        scan=found["scan_ply"])
    if got is None or got["sizes"].tolist() != [3] or got["items"].tolist() != [0, 1, 2]:
        raise RuntimeError("PLY row scanner self-test failed")
    # the .xyz scanner and writer too (so a set-up that loads the kernels caches them all)
    buf = np.frombuffer(b"# c\n1 2 3 0 0 1 7\n", np.uint8)
    starts, ends, point_line, tail3, tail6 = (np.zeros(3, np.int64) for _ in range(5))
    pos, nrm = np.zeros((3, 3)), np.zeros((3, 3))
    has6, unsure, counts = np.zeros(3, np.bool_), np.zeros(3, np.bool_), np.zeros(2, np.int64)
    if found["scan_xyz"](buf, starts, ends, point_line, pos, nrm, has6, tail3, tail6, unsure,
                         counts) != OK or pos[0].tolist() != [1.0, 2.0, 3.0] or not has6[0]:
        raise RuntimeError(".xyz scanner self-test failed")
    text = np.frombuffer(b"4 5 6", np.uint8).copy()  # writable, as format_lines' text
    out = np.zeros(64, np.uint8)
    n = found["render_xyz"](buf, starts[:2], ends[:2], point_line[:1], tail3[:1], text,
                            np.array([0, 5], np.int64), np.zeros(0, np.uint8),
                            np.zeros(1, np.int64), False, out)
    if not bytes(out[:n]).startswith(b"# c\n4 5 6"):
        raise RuntimeError(f".xyz writer self-test failed: {bytes(out[:n])!r}")
    first = np.full(3, -1, np.int64)
    found["first_use"](np.array([2, -1, 0, 2, 0]), np.array([5, 6, 7, 8, 9]), first)
    if first.tolist() != [7, -1, 5]:
        raise RuntimeError("first-use self-test failed")


_KERNELS = Kernels(globals(), {"scan": _scan, "format": _format_rows, "splice": _splice,
                               "scan_xyz": _scan_xyz, "render_xyz": _render_xyz,
                               "first_use": _first_use, "scan_ply": _scan_ply},
                   helpers=_HELPERS, self_test=_self_test)
