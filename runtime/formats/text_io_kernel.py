"""The compiled half of :mod:`.text_io` (optional: numba, the 'fast' extra): the number
reader every text format's scanner inlines (:func:`_number`, :func:`_index`), and the
number writer and splicer every text writer uses.

- numbers are read with the exact fast path of decimal conversion (an integer mantissa
  of at most 15 digits times a power of ten up to 10^22 is one correctly rounded float
  operation); any other number is marked and parsed by Python's ``float``;
- numbers are written as ``%.{p}g`` would: the scaled value's fraction is checked
  against the rounding boundary with a margin above the arithmetic's error bound, and
  the few values too close to call (or outside 1e-14..1e30) are formatted by Python;
- anything unusual returns a status, and the caller uses the numpy/Python path, which
  owns every error message.

Each format's room has its own compiled scanner (``obj/kernel.py``, ``ply/kernel.py``,
``xyz/kernel.py``) with its own self-test, so a kernel that fails to compile turns off only
its own path. numba is imported on first use (~0.5 s once per process), so callers use
these for files of at least ``MIN_BYTES`` (``worth_it``) and, in the PLY room, for the
many rows of any file that numpy cannot split (``ply/ascii.py``, ``WALK_ROWS``); other
small files are read and written by numpy and Python. Compiled code is cached on disk
after the first use.
"""

import math
import os

import numpy as np

from ..compiled import Kernels, start_background

MIN_BYTES = 16 << 20  # measured break-even ~12 MiB: below it numba's import and loading dominate

OK, IRREGULAR = 0, 1

POW10 = np.array([10.0 ** i for i in range(23)])  # exact doubles 1e0 .. 1e22

_HELPERS = ("_digits", "_put_g")


def worth_it(size):
    """Whether a file of ``size`` bytes should take the compiled writers (and they compiled)."""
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
    """'compiled (numba X)', or why the numpy/Python writers are used."""
    return _KERNELS.status()


def kernels():
    """{name: compiled function}, or None when numba is missing or cannot compile
    (``_KERNELS.error`` says why)."""
    return _KERNELS.get()


class TextKernels(Kernels):
    """The compiled half of a text format's room (``obj/kernel.py``, ...): its own kernels
    and self-test, used for files of at least MIN_BYTES."""

    def worth_it(self, size):
        """Whether a file of ``size`` bytes should take this compiled path (it compiled)."""
        return size >= MIN_BYTES and self.get() is not None

    def prefetch_for(self, path):
        """Start loading these kernels and the shared writers' in the background when
        ``path`` is large enough to use them."""
        try:
            size = os.stat(path).st_size
        except OSError:
            return
        if size >= MIN_BYTES:
            start_background(lambda: (self.get(), kernels()), "neuralmls-kernels")


# ----------------------------------------------------------------------------- reading lines, numbers
def _line_span(buf, i, n):
    """(end, content end) of the line starting at buf[i]: the index of its newline (n when
    the last line has none) and of its content's end (before a CR)."""
    e = i
    while e < n and buf[e] != 10:
        e += 1
    return e, (e - 1 if e > i and buf[e - 1] == 13 else e)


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
    frac = 0  # 1 after the decimal point: each digit there divides by 10
    while i < n:
        if buf[i] == 46 and not frac:
            frac = 1
            i += 1
            continue
        if not 48 <= buf[i] <= 57:
            break
        seen = True
        if mant or buf[i] != 48:
            if digits < 19:
                mant = mant * 10 + (buf[i] - 48)
                digits += 1
                scale -= frac
            else:  # a digit past the 19 kept: 10x more before the point, nothing after
                scale += 1 - frac
                unsure[row] = True
        else:  # a leading zero
            scale -= frac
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


def _self_test(found):
    """Compile the writer and the splicer now on tiny inputs and check them against Python."""
    values = np.array([[1.5, -2.0, 300.0], [1e-7, 123456789.0, -0.0]])
    out, offsets = np.empty(200, np.uint8), np.empty(3, np.int64)
    unsure = np.zeros(2, np.bool_)
    size = found["format"](values, np.frombuffer(b"v ", np.uint8), 9, out, offsets, unsure)
    want = "".join("v %.9g %.9g %.9g" % tuple(r) for r in values.tolist())
    if bytes(out[:size]).decode() != want or unsure.any():
        raise RuntimeError("formatter self-test failed")
    raw = b"v 1.5 -2 3e2\r\nvn 0 0 1\nf 1//1 1//1 1//1\n"
    buf = np.frombuffer(raw, np.uint8)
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


_KERNELS = Kernels(globals(), {"format": _format_rows, "splice": _splice},
                   helpers=_HELPERS, self_test=_self_test)
