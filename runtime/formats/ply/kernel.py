"""The PLY room's compiled half (optional: numba): one pass over an ASCII PLY element's
rows, every token a number, each row exactly its properties' values, giving what the
numpy reader (:mod:`.ascii`) gives; anything irregular returns a status and that reader,
which owns every message, is used. Its own self-test runs when it is compiled, and a
failure turns off only this scanner.
"""

import math

import numpy as np

from ..text_io_kernel import IRREGULAR, OK, TextKernels, _index, _number  # noqa: F401 (helpers)

_HELPERS = ("_number", "_index")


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


def _self_test(found):
    """Compile the row scanner now on a tiny element and check it."""
    rows = np.frombuffer(b"1 2.5 x\n3 0 1 2 9\n", np.uint8)
    got = scan_ply_rows(rows.tobytes(), np.array([8]), np.array([17]), [1, 0],
                        scan=found["scan_ply"])
    if got is None or got["sizes"].tolist() != [3] or got["items"].tolist() != [0, 1, 2]:
        raise RuntimeError("PLY row scanner self-test failed")


_KERNELS = TextKernels(globals(), {"scan_ply": _scan_ply}, helpers=_HELPERS, self_test=_self_test)
# worth_it(size), prefetch(path), status(), kernels(): see text_io_kernel.TextKernels
worth_it, prefetch, status, kernels = (_KERNELS.worth_it, _KERNELS.prefetch_for, _KERNELS.status,
                                       _KERNELS.get)
