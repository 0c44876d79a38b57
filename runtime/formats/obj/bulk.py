"""The OBJ reader's numpy path for regular files: every line classified by its first bytes,
``v``/``vn`` numbers and face corners parsed in bulk (no Python loop over lines). What it
cannot read in bulk it leaves to the line-by-line reader (:mod:`.document`), which owns
every error message.
"""

import numpy as np


def _line_kinds(data):
    """Classify every line by its first bytes, in numpy.

    Returns (buf, starts, ends, kind) with kind per line: 1 v, 2 vn, 3 vt, 4 f, 5 l/p,
    6 mtllib, 0 other.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate([[0], nl + 1])
    ends = np.concatenate([nl, [len(buf)]])
    if starts[-1] == len(buf):  # the file ends with a newline: no last partial line
        starts, ends = starts[:-1], ends[:-1]
    pad = np.concatenate([buf, np.zeros(7, dtype=np.uint8)])
    c0, c1, c2 = pad[starts], pad[starts + 1], pad[starts + 2]
    ws1 = (c1 == 32) | (c1 == 9)
    ws2 = (c2 == 32) | (c2 == 9)
    kind = np.zeros(len(starts), dtype=np.int8)
    is_v = c0 == ord("v")
    kind[is_v & ws1] = 1
    kind[is_v & (c1 == ord("n")) & ws2] = 2
    kind[is_v & (c1 == ord("t")) & ws2] = 3
    kind[(c0 == ord("f")) & ws1] = 4
    kind[((c0 == ord("l")) | (c0 == ord("p"))) & ws1] = 5
    head = np.stack([pad[starts + i] for i in range(7)], axis=1)
    mtllib = (head[:, :6] == np.frombuffer(b"mtllib", dtype=np.uint8)).all(axis=1)
    kind[mtllib & ((head[:, 6] == 32) | (head[:, 6] == 9))] = 6
    return buf, starts, ends, kind


def _select_bytes(buf, starts, line_mask, tag):
    """Bytes of the selected lines (newline-separated) with their ``tag`` bytes blanked."""
    owner = np.repeat(line_mask, np.diff(np.concatenate([starts, [len(buf)]])))
    copy = buf.copy()
    sel = np.flatnonzero(line_mask)
    for off in range(tag):
        copy[starts[sel] + off] = 32
    return copy[owner].tobytes(), sel


def _bulk_vectors(buf, starts, line_mask, tag):
    """(n, 3) floats of lines holding exactly three numbers, or None (use the slow path)."""
    data, sel = _select_bytes(buf, starts, line_mask, tag)
    if len(sel):  # exactly three tokens on every line (a total of 3n could hide a shift)
        b = np.frombuffer(data, dtype=np.uint8)
        space = (b == 32) | (b == 9) | (b == 10) | (b == 13) | (b == 11) | (b == 12)
        token_start = ~space & np.concatenate([[True], space[:-1]])
        line_start = np.concatenate([[0], np.flatnonzero(b == 10) + 1])
        line_start = line_start[line_start < len(b)]
        per_line = np.add.reduceat(token_start.view(np.uint8), line_start, dtype=np.int32)
        if len(per_line) != len(sel) or (per_line != 3).any():
            return None
    try:
        values = np.fromstring(data, dtype=np.float64, sep=" ")
    except ValueError:
        return None
    if values.size != 3 * len(sel):
        return None
    return values.reshape(-1, 3)


def _bulk_corners(buf, starts, ends, line_mask):
    """(sizes (e,), table (c, 3)) for f/l/p lines of one uniform corner format, or None."""
    data, sel = _select_bytes(buf, starts, line_mask, 1)
    if not len(sel):
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3), dtype=np.int64)
    b = np.frombuffer(data, dtype=np.uint8)
    space = (b == 32) | (b == 9) | (b == 10) | (b == 13)
    token_start = ~space & np.concatenate([[True], space[:-1]])
    lengths = ends[sel] - starts[sel] + (ends[sel] < len(buf))
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    # (byte views summed into int32: ~2x faster than bool -> int64 on large files)
    sizes = np.add.reduceat(token_start.view(np.uint8), offsets, dtype=np.int32).astype(np.int64)
    slashes = np.add.reduceat((b == 47).view(np.uint8), offsets, dtype=np.int32).astype(np.int64)
    corners = int(sizes.sum())
    if not corners:
        return None
    per = int(slashes.sum()) // corners
    if per not in (0, 1, 2) or not np.array_equal(slashes, sizes * per):
        return None
    if per:  # every corner, not only every line, has ``per`` slashes (f 1/1/1 2 3/1 mixes)
        token = np.cumsum(token_start) - 1
        if not (np.bincount(token[b == 47], minlength=corners) == per).all():
            return None
    if per:
        data = data.replace(b"//", b"/0/").replace(b"/", b" ")
    try:
        raw = np.fromstring(data, dtype=np.int64, sep=" ")
    except ValueError:
        return None
    if raw.size != corners * (per + 1):
        return None
    table = np.zeros((corners, 3), dtype=np.int64)
    table[:, : per + 1] = raw.reshape(corners, per + 1)
    return sizes, table
