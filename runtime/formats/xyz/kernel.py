"""The .xyz room's compiled half (optional: numba): one pass reads a cloud's rows, and
the writer rebuilds the file with new numbers and every other byte kept, giving what the
Python reader and writer (:mod:`.document`) give; anything unusual returns a status and
the Python path, which owns every message, is used. Its own self-test runs when it is
compiled, and a failure turns off only this room's kernels.
"""


import numpy as np

from ..text_io_kernel import (IRREGULAR, OK, TextKernels, _index, _line_span,  # noqa: F401
                              _number)
from ..text_io import format_lines

_HELPERS = ("_number", "_tokens_into", "_line_span")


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
        e, ce = _line_span(buf, s, n)
        i = e + 1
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


def _self_test(found):
    """Compile the scanner and the writer now on a tiny cloud and check them."""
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


_KERNELS = TextKernels(globals(), {"scan_xyz": _scan_xyz, "render_xyz": _render_xyz},
                   helpers=_HELPERS, self_test=_self_test)
# worth_it(size), prefetch(path), status(), kernels(): see text_io_kernel.TextKernels
worth_it, prefetch, status, kernels = (_KERNELS.worth_it, _KERNELS.prefetch_for, _KERNELS.status,
                                       _KERNELS.get)
