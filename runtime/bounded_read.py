"""Reading untrusted files: regular files only, size checked before reading.

A path given by a user or a manifest may name a FIFO (opening it for reading would block
until a writer appears), a character device (``/dev/zero`` never ends), a directory, or a
file far larger than its kind can sensibly be. :func:`read_regular_file` opens without
blocking (``O_NONBLOCK``), checks with ``fstat`` on the open descriptor (no race with a
rename between the check and the read) that it is a regular file within ``limit`` bytes,
and only then reads - never more than ``limit`` bytes, even if the file grows meanwhile.
"""

import os
import stat

from .atomic_io import check_path, shown


def describe_mode(mode):
    """'a FIFO', 'a directory', ... for a non-regular ``st_mode``."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def open_regular_file(path, limit, error, what):
    """File descriptor of ``path`` opened for reading once it is known to be a regular file
    of at most ``limit`` bytes (``limit=None``: any size). Returns (fd, size); raises
    ``error`` (an error class) with one line naming the file otherwise."""
    check_path(path, error, f"{what} path")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise error(f"{shown(path)}: {what} not found") from None
    except IsADirectoryError:
        raise error(f"{shown(path)}: {what} is a directory") from None
    except OSError as exc:
        raise error(f"{shown(path)}: cannot read {what}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{shown(path)}: {what} is {describe_mode(st.st_mode)}, not a regular file")
        if limit is not None and st.st_size > limit:
            raise error(f"{shown(path)}: {what} is {st.st_size / 2**20:.1f} MiB; at most "
                        f"{limit / 2**20:g} MiB are accepted")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd, st.st_size


def read_regular_file(path, limit, error, what):
    """The bytes of ``path`` (a regular file of at most ``limit`` bytes), else ``error``."""
    fd, size = open_regular_file(path, limit, error, what)
    try:
        cap = size if limit is None else limit
        chunks, total = [], 0
        while True:
            block = os.read(fd, max(1 << 20, min(cap - total + 1, 1 << 26)))
            if not block:
                break
            chunks.append(block)
            total += len(block)
            if limit is not None and total > limit:
                raise error(f"{shown(path)}: {what} grew beyond {limit / 2**20:g} MiB while "
                            "being read")
    except OSError as exc:
        raise error(f"{shown(path)}: cannot read {what}: {exc.strerror}") from None
    finally:
        os.close(fd)
    return b"".join(chunks)


def check_regular_file(path, error, what, limit=None):
    """``error`` unless ``path`` is a readable regular file (for readers that open the
    file themselves, e.g. pxr). Never blocks on a FIFO."""
    fd, _ = open_regular_file(path, limit, error, what)
    os.close(fd)
