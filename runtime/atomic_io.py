"""Atomic file writes, and the check that an output never lands on an input.

Writes
    :func:`atomic_write_bytes` writes into an *unnamed* file in the target's folder
    (Linux ``O_TMPFILE``): a process killed mid-write (even by SIGKILL) leaves nothing
    behind, because the file never had a name. Once complete it is linked in and
    renamed over the target. Where ``O_TMPFILE`` is unavailable (some network file
    systems, non-Linux) it falls back to a named temporary file.
    :func:`atomic_path` is for writers that need a path (pxr, zipfile, VTK): it yields a
    path inside a private temporary folder beside the target, renamed over the target on
    success and removed on any error, on SIGTERM/SIGINT (the CLI turns them into
    exceptions) and, after a SIGKILL, by the next write into the same folder.
    Every named temporary is ``.<name>.~<host>-<pid>-<random>.tmp<suffix>``; the first
    write of a process into a folder sweeps the ones of this host whose process is gone.
Inputs and outputs
    :func:`check_outputs` refuses an output that names an input (or another output),
    however the two paths are spelled: the same real path (symlinks, ``..``, ``//``) or
    the same inode (hard links). :func:`check_path` refuses paths the operating system
    cannot represent (a component longer than NAME_MAX, a path longer than PATH_MAX,
    NUL bytes) with one line instead of an OSError deep inside a reader.
"""

import contextlib
import errno
import hashlib
import os
import re
import secrets
import shutil
import socket
from pathlib import Path

from .errors import OutputError, UsageError

NAME_MAX = 255  # bytes per path component (Linux, macOS)
PATH_MAX = 4096  # bytes per path (Linux)
_SHOWN = 80  # characters of an over-long path shown in a message
_TMP_NAME = re.compile(r"^\..*\.~(?P<host>[0-9a-f]{8})-(?P<pid>\d+)-[0-9a-f]{8}\.tmp")


# --------------------------------------------------------------------------- paths
def shown(path):
    """``path`` as text for a one-line message: long paths are shortened, and every
    character that is not printable (CR, LF, tab, other controls, a byte that is not UTF-8)
    is written as its escape (``\\r``, ``\\x07``, ``\\udcff``)."""
    text = os.fsdecode(path) if isinstance(path, bytes) else str(path)
    if len(text) > _SHOWN:  # shortened first, so that no escape is cut in two
        text = text[:_SHOWN // 2] + "..." + text[-_SHOWN // 2:]
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii")
                   for c in text)


def check_path(path, error=UsageError, what="path"):
    """``error`` unless the OS can represent ``path`` (no NUL, components <= NAME_MAX
    bytes, whole <= PATH_MAX bytes). Returns ``path``."""
    text = os.fspath(path)
    raw = os.fsencode(text)
    if b"\x00" in raw:
        raise error(f"{shown(text)}: {what} contains a NUL byte")
    if len(raw) >= PATH_MAX:
        raise error(f"{shown(text)}: {what} is {len(raw)} bytes long (the limit is {PATH_MAX})")
    longest = max((len(part) for part in raw.split(b"/")), default=0)
    if longest > NAME_MAX:
        raise error(f"{shown(text)}: {what} has a file name of {longest} bytes (the limit is "
                    f"{NAME_MAX})")
    return path


def resolved(path, realpath=os.path.realpath):
    """``os.path.realpath(path)``, resolving the parent folder (which many paths share, so a
    memoised ``realpath`` pays off) and the last component only when it is a symlink."""
    text = os.fspath(path)
    head, name = os.path.split(text)
    if name in ("", ".", ".."):
        return realpath(text)
    real = os.path.join(realpath(head or "."), name)
    return realpath(real) if os.path.islink(real) else real


def file_keys(path, realpath=os.path.realpath):
    """Keys under which ``path`` is known: its real path, and its inode when it exists.

    Two paths name the same file exactly when their key sets intersect.
    """
    real = resolved(path, realpath)
    keys = {("path", real)}
    try:
        st = os.stat(real)
    except (OSError, ValueError):
        return keys
    keys.add(("inode", st.st_dev, st.st_ino))
    return keys


def check_outputs(outputs, inputs, replaceable=()):
    """Refuse outputs that would write over an input, or over each other.

    outputs : paths the command will write
    inputs : paths the command reads (all of them: assets, rigs, JSON, manifests, reports)
    replaceable : inputs that may be replaced on purpose (``--force``)
    Raises OutputError (exit 6) naming both paths; UsageError for unrepresentable paths.
    """
    outputs = [o for o in outputs if o is not None]
    inputs = [i for i in inputs if i is not None]
    for path in inputs:
        check_path(path, UsageError, "input path")
    for path in outputs:
        check_path(path, OutputError, "output path")
    spared = set()
    for path in replaceable:
        if path is not None:
            spared |= file_keys(path)
    owner = {}
    for path in inputs:
        for key in file_keys(path) - spared:
            owner.setdefault(key, path)
    written = {}
    for out in outputs:
        keys = file_keys(out)
        hit = next((owner[k] for k in keys if k in owner), None)
        if hit is not None:
            raise OutputError(f"{shown(out)}: output would overwrite the input {shown(hit)} "
                              "(choose another output path)")
        other = next((written[k] for k in keys if k in written), None)
        if other is not None:
            raise OutputError(f"{shown(out)}: output is also written as {shown(other)}")
        for key in keys:
            written[key] = out


def check_not_input(output, inputs, allow=False):
    """Raise :class:`OutputError` if ``output`` is one of ``inputs`` (unless ``allow``)."""
    check_outputs([output], [] if allow else inputs)


# --------------------------------------------------------------------------- temporaries
def _host_tag():
    return hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]


def _temporary_name(target):
    name = target.name[:100]
    return f".{name}.~{_host_tag()}-{os.getpid()}-{secrets.token_hex(4)}.tmp{target.suffix[:16]}"


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def remove_stale_temporaries(folder, targets=()):
    """Remove this host's temporaries in ``folder`` whose process has ended.

    targets : names of outputs whose temporaries go whatever their process (for a
        caller that knows nothing writes them any more, e.g. batch once its jobs ended;
        these may come from workers on other hosts).
    Returns the number removed.
    """
    prefixes = tuple(f".{name[:100]}.~" for name in targets)
    host, uid, removed = _host_tag(), os.getuid(), 0
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return 0
    for entry in entries:
        m = _TMP_NAME.match(entry.name)
        if not m:
            continue
        pid = int(m["pid"])
        if not (prefixes and entry.name.startswith(prefixes)):
            if m["host"] != host or pid == os.getpid() or _alive(pid):
                continue
        try:
            if entry.stat(follow_symlinks=False).st_uid != uid:
                continue
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                os.unlink(entry.path)
            removed += 1
        except OSError:
            pass
    return removed


_SWEPT = set()  # folders this process has already swept (a folder may hold many outputs)


def _sweep_once(folder):
    key = os.path.realpath(folder)
    if key not in _SWEPT:
        _SWEPT.add(key)
        remove_stale_temporaries(folder)


def _folder_of(target):
    check_path(target, OutputError, "output path")
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"{shown(target)}: output folder {shown(folder)} does not exist")
    if target.is_dir():
        raise OutputError(f"{shown(target)}: is a directory")
    return folder


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_error(target, exc):
    return OutputError(f"{shown(target)}: cannot write: {exc.strerror or exc}")


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; rename it to ``path`` on success.

    The caller writes the temporary file however it likes (numpy, pxr, zipfile...),
    including its own temporaries next to it: they all live in a private folder that is
    removed afterwards. On any exception the target is untouched.
    """
    target = Path(path)
    folder = _folder_of(target)
    _sweep_once(folder)
    private = folder / _temporary_name(target)
    try:
        _mkdir_private(private)
    except OSError as exc:
        raise OutputError(f"{shown(target)}: cannot write to {shown(folder)}: "
                          f"{exc.strerror}") from None
    tmp = private / (target.name[:100] or "output")
    try:
        yield tmp
        if not tmp.is_file():
            raise OutputError(f"{shown(target)}: the writer produced no file")
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except OSError as exc:
        raise _write_error(target, exc) from None
    finally:
        shutil.rmtree(private, ignore_errors=True)


def _mkdir_private(path):
    """The private temporary folder of one atomic write (a seam for tests)."""
    os.mkdir(path, 0o700)


_UNNAMED_FAILS = set()  # st_dev of folders where unnamed files cannot be linked in


def _open_unnamed(folder):
    """A file descriptor of an unnamed file in ``folder`` (O_TMPFILE), or None."""
    flag = getattr(os, "O_TMPFILE", None)
    if flag is None:
        return None
    try:
        if os.stat(folder).st_dev in _UNNAMED_FAILS:
            return None
        return os.open(folder, flag | os.O_WRONLY | getattr(os, "O_CLOEXEC", 0), 0o666)
    except OSError as exc:
        if exc.errno in (errno.EOPNOTSUPP, errno.EISDIR, errno.EINVAL, errno.ENOENT):
            return None
        raise


def _link_unnamed(fd, dest):
    """Name the unnamed file ``fd`` ``dest`` (which must not exist): linkat(AT_EMPTY_PATH)
    where the kernel allows it, else through /proc/self/fd."""
    import ctypes
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.linkat(fd, b"", -100, os.fsencode(dest), 0x1000) == 0:  # AT_FDCWD, AT_EMPTY_PATH
            return
        code = ctypes.get_errno()
        if code in (errno.EEXIST, errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EROFS):
            raise OSError(code, os.strerror(code), str(dest))
    except (OSError, AttributeError) as exc:
        if isinstance(exc, OSError) and exc.errno is not None:
            raise
    os.link(f"/proc/self/fd/{fd}", dest, follow_symlinks=True)


def _write_all(fd, data):
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]
    os.fsync(fd)


def atomic_write_bytes(path, data):
    """Write ``data`` (bytes) to ``path`` atomically; nothing is left behind on any failure,
    including the process being killed mid-write."""
    target = Path(path)
    folder = _folder_of(target)
    _sweep_once(folder)
    try:
        fd = _open_unnamed(folder)
    except OSError as exc:
        raise OutputError(f"{shown(target)}: cannot write to {shown(folder)}: "
                          f"{exc.strerror}") from None
    if fd is not None:
        try:
            _write_all(fd, data)
            if _link_over(fd, target, folder):
                return
            _UNNAMED_FAILS.add(os.fstat(fd).st_dev)
        except OSError as exc:
            raise _write_error(target, exc) from None
        finally:
            os.close(fd)
    with atomic_path(target) as tmp, open(tmp, "wb") as fh:
        _write_all(fh.fileno(), data)


_CANNOT_LINK = (errno.EXDEV, errno.ENOENT, errno.EPERM, errno.EOPNOTSUPP, errno.EINVAL)


def _link_over(fd, target, folder):
    """Give the unnamed file ``fd`` the name ``target``, replacing what is there. False
    when this file system cannot link unnamed files in (the caller falls back)."""
    try:
        _link_unnamed(fd, target)  # atomic when the target is new
        return True
    except FileExistsError:
        pass
    except OSError as exc:
        if exc.errno in _CANNOT_LINK:
            return False
        raise
    tmp = folder / _temporary_name(target)
    try:
        _link_unnamed(fd, tmp)
    except OSError as exc:
        if exc.errno in _CANNOT_LINK:
            return False
        raise
    try:
        os.replace(tmp, target)
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return True


def atomic_write_text(path, text):
    """Write ``text`` (str, UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))
