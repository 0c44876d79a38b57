"""Shared text I/O of the text formats (OBJ, ASCII PLY, .xyz), owned by none of them:
numbers written exactly as ``%.{p}g`` would (:func:`format_lines`, :func:`python_lines`)
and new lines or values spliced into the original bytes piece by piece
(:func:`splice_pieces`), so that every byte not replaced is kept.

Large files use the compiled half (:mod:`.text_io_kernel`, numba); everything here also
runs without it, in numpy and Python, with the same bytes as the result.
"""

import numpy as np

from . import text_io_kernel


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
    if len(values) < FORMAT_MIN_ROWS or text_io_kernel.kernels() is None:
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
    k = text_io_kernel.kernels()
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
    # a small file: not worth loading numba
    k = text_io_kernel.kernels() if text_io_kernel.worth_it(len(raw)) else None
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
