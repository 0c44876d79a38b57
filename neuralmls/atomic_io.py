"""Atomic file writes: write to a temporary file beside the target, then rename.

A crash or an error mid-write never leaves a half-written output, and an existing
file at the target is replaced only once the new content is complete.
"""

import contextlib
import os
import tempfile
from pathlib import Path

from .errors import OutputError


def check_not_input(output, inputs, allow=False):
    """Raise :class:`OutputError` if ``output`` is one of ``inputs`` (unless ``allow``)."""
    out = Path(output)
    if allow:
        return
    for inp in inputs:
        inp = Path(inp)
        if out.exists() and inp.exists() and os.path.samefile(out, inp):
            raise OutputError(f"{out}: output would overwrite the input {inp} "
                              "(choose another output path or pass --force)")


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path in the target's folder; rename it to ``path`` on success.

    The caller writes the temporary file however it likes (numpy, pxr, zipfile...).
    On any exception the temporary file is removed and the target is untouched.
    """
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"{target}: output folder {folder} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + target.suffix,
                                   dir=folder)
    except OSError as exc:
        raise OutputError(f"{target}: cannot write to {folder}: {exc.strerror}") from None
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())
    try:
        yield Path(tmp)
        os.replace(tmp, target)
    except OSError as exc:
        raise OutputError(f"{target}: cannot write: {exc.strerror or exc}") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path, data):
    """Write ``data`` (bytes) to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def atomic_write_text(path, text):
    """Write ``text`` (str, UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))
