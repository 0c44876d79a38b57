"""Using the CPU well: blocks of numpy work on all cores, and the C allocator's settings.

numpy releases the GIL inside its loops, so independent blocks run in parallel threads.
"""

import contextlib
import ctypes
import ctypes.util
import os
import sys
from concurrent.futures import ThreadPoolExecutor


def default_threads():
    """Cores this process may use (at most 8)."""
    try:
        return max(1, min(len(os.sched_getaffinity(0)), 8))
    except AttributeError:  # not on Linux
        return max(1, min(os.cpu_count() or 1, 8))


_controller = None


def _one_blas_thread():
    """Context holding BLAS to one thread (the library scan is done once per process)."""
    global _controller
    if _controller is None:
        from threadpoolctl import ThreadpoolController  # ~15 ms to import: only when needed
        _controller = ThreadpoolController()
    return _controller.limit(limits=1, user_api="blas")


def run_blocks(fn, items, threads, limit_blas=True):
    """[fn(item) for item in items], computed on ``threads`` threads.

    limit_blas : hold BLAS to one thread meanwhile (its own threads would oversubscribe
    the cores), so results do not depend on the thread count.
    The first exception raised by a block is re-raised here.
    """
    items = list(items)
    with _one_blas_thread() if limit_blas else contextlib.nullcontext():
        if threads <= 1 or len(items) <= 1:
            return [fn(item) for item in items]
        with ThreadPoolExecutor(max_workers=min(threads, len(items))) as pool:
            return [future.result() for future in [pool.submit(fn, item) for item in items]]


# glibc's defaults hand every temporary of >= 128 KiB to mmap (fresh, zero-filled pages
# each time) and give freed memory back at once; the solver's per-block temporaries
# are 128 KiB - 2 MiB, so a numpy-heavy process spends much of its time in page faults
# (measured: one (18, 16384) float64 product 2.5 ms -> 0.21 ms with the settings below).
_MMAP_THRESHOLD = 32 << 20  # M_MMAP_THRESHOLD: blocks this big or bigger still use mmap
_TRIM_THRESHOLD = 128 << 20  # M_TRIM_THRESHOLD: free memory kept for reuse, at most
_tuned = None


def tune_allocator():
    """Keep numpy's mid-sized temporaries in the malloc heap (glibc only; idempotent).

    Process-wide: raises glibc's mmap threshold to 32 MiB and its trim threshold to
    128 MiB, so freed temporaries are reused instead of being mapped and faulted in
    again. Peak memory is unchanged; up to 128 MiB of freed memory may stay with the
    process. The CLI and batch workers call it; library users may. Returns True when
    the settings were applied. Environment variable NEURALMLS_NO_MALLOC_TUNING=1 skips it.
    """
    global _tuned
    if _tuned is None:
        _tuned = False
        if sys.platform.startswith("linux") and not os.environ.get("NEURALMLS_NO_MALLOC_TUNING"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                mallopt = libc.mallopt
            except (OSError, AttributeError):  # not glibc (musl has no mallopt)
                return False
            # M_TRIM_THRESHOLD = -1, M_MMAP_THRESHOLD = -3; mallopt returns 1 on success
            _tuned = bool(mallopt(-1, _TRIM_THRESHOLD)) and bool(mallopt(-3, _MMAP_THRESHOLD))
    return _tuned
