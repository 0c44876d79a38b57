"""Optional compiled kernels (numba, the 'fast' extra), loaded once per process.

A module with numba kernels describes them as pure-Python functions; :class:`Kernels`
compiles them on first use (``nogil``, cached on disk after the first compilation in an
environment), with their helpers inlined, runs the module's self-test, and otherwise
reports why the numpy path is used. numba's import costs ~0.5 s once per process, so
callers use kernels only for inputs large enough to repay it.
"""

import os
import threading

_background = []  # threads loading kernels in the background (see start_background)
_background_lock = threading.Lock()


def start_background(target, name):
    """Run ``target()`` in a daemon thread, registered so :func:`wait_for_background` can
    wait for it."""
    thread = threading.Thread(target=target, name=name, daemon=True)
    with _background_lock:
        _background[:] = [t for t in _background if t.is_alive()] + [thread]
    thread.start()


def wait_for_background():
    """Wait until no background load is running (timings taken meanwhile would measure
    the loading thread's share of the cores and of the GIL, not the work)."""
    with _background_lock:
        threads = list(_background)
    for thread in threads:
        thread.join()


def inline_helpers(numba, module_globals, names):
    """Make the module globals ``names`` numba functions that the kernels calling them
    inline (``inline="always"``): a kernel finds its helpers as module globals."""
    inline = numba.njit(inline="always")
    for name in names:
        fn = module_globals[name]
        module_globals[name] = inline(getattr(fn, "py_func", fn))


class Kernels:
    """kernels = Kernels(globals(), {"scan": _scan}, helpers=("_number",), self_test=fn)
    kernels.get() -> {name: compiled} or None; kernels.error -> why None;
    kernels.status() -> one line for ``neuralmls --version --verbose``.

    The kernels are compiled with numba's defaults: no fastmath, so no reassociation or
    contraction of floating-point operations (a self-test may compare bit for bit with
    numpy when both sides write one order of operations)."""

    def __init__(self, module_globals, functions, helpers=(), self_test=None):
        self._globals = module_globals
        self._functions = dict(functions)
        self._helpers = tuple(helpers)
        self._self_test = self_test
        self._compiled = None
        self.error = None
        self._lock = threading.Lock()  # a prefetching thread and the caller load once

    def get(self):
        with self._lock:
            return self._load()

    def status(self):
        """'compiled (numba X)', or why the numpy path is used (loads the kernels)."""
        if self.get() is None:
            return self.error
        import numba
        return f"compiled (numba {numba.__version__})"

    def prefetch(self):
        """Load in a background thread (numba's import and the cached code overlap other
        start-up work, e.g. loading the rig); :meth:`get` then waits for it."""
        start_background(self.get, "neuralmls-kernels")

    def _load(self):
        if self._compiled is None and self.error is None:
            if os.environ.get("NEURALMLS_NO_NUMBA"):
                self.error = "numba disabled by NEURALMLS_NO_NUMBA"
                return None
            try:
                import numba
            except ImportError:
                self.error = "numba not installed (the 'fast' extra provides it)"
                return None
            for cache in (True, False):  # no writable cache folder: compile per process
                try:
                    inline_helpers(numba, self._globals, self._helpers)
                    jit = numba.njit(nogil=True, cache=cache)
                    found = {name: jit(fn) for name, fn in self._functions.items()}
                    if self._self_test is not None:
                        self._self_test(found)
                except Exception as exc:  # numba/LLVM trouble must never stop the work
                    self.error = (str(exc).splitlines()[0][:200] if str(exc)
                                  else type(exc).__name__)
                    continue
                self._compiled, self.error = found, None
                break
        return self._compiled
