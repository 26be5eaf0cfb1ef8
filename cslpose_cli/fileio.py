"""Safe output (imports only errors.py): atomic files, so nothing half-written is ever left under
the final name; one-line errors for a full disk; and a lock per output, so two processes never
write one output at once."""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import BusyError, WriteError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    The temporary file keeps the final suffix (so writers that pick a format from the suffix, such
    as OpenCV and numpy, still work). Parent folders are created.
    An ``OSError`` while writing (in the block or in the rename) becomes a :class:`WriteError`
    naming ``path`` (see :func:`write_error`); the temporary file is removed.
    """
    path = Path(path)
    tmp_path = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        os.chmod(tmp_path, file_mode())  # mkstemp makes 0600; outputs get the usual permissions
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as err:
        raise write_error(path, err) from None
    finally:
        if tmp_path is not None and tmp_path.exists():
            tmp_path.unlink()


def write_error(path: str | os.PathLike, err: OSError | None = None) -> WriteError:
    """The one-line error for a failed write of ``path``: ``err`` the OSError, or None when a writer
    only reported failure (OpenCV's imwrite), in which case a nearly full disk is taken as the cause."""
    full = disk_full(err) if err is not None else _nearly_full(Path(path).parent)
    if full:
        return WriteError(f"no space left on device while writing {path}; free space and rerun the same command "
                          "to resume")
    why = f"{err.strerror or err}" if err is not None else "the writer failed"
    return WriteError(f"cannot write {path} ({why}); fix that and rerun the same command to resume")


def disk_full(err: OSError) -> bool:
    """Whether an OSError says the disk (or the user's quota) is full."""
    return err.errno in (errno.ENOSPC, errno.EDQUOT)


def reserve(path: str | os.PathLike) -> None:
    """Allocate the disk blocks of the whole file ``path`` now (a sparse file, e.g. a fresh
    ``numpy.lib.format.open_memmap``), so that filling it through a memory map later cannot meet a
    full disk: that kills the process with SIGBUS instead of raising. A full disk raises
    :class:`WriteError` naming ``path``; a filesystem without fallocate is left as it is."""
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError as err:
        raise write_error(path, err) from None
    try:
        os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
    except OSError as err:
        if disk_full(err):
            raise write_error(path, err) from None
    finally:
        os.close(fd)


def _nearly_full(folder: Path, margin: int = 1 << 20) -> bool:
    try:
        st = os.statvfs(folder)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < margin


def file_mode() -> int:
    """The permissions a newly created file gets here (0o666 less the umask)."""
    return 0o666 & ~_umask()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def append_record(path: str | os.PathLike, data: bytes) -> int:
    """Append ``data`` (one whole record, e.g. a JSON line) to ``path`` and flush it to the disk;
    returns the offset it starts at. A failed write leaves the file as it was (what was appended
    is cut off again) and raises :class:`WriteError`, so a record is there whole or not at all."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, file_mode())
    except OSError as err:
        raise write_error(path, err) from None
    try:
        offset = os.lseek(fd, 0, os.SEEK_END)
        view = memoryview(data)
        while view:  # unbuffered: nothing is left in a buffer to be flushed after the cut
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except OSError as err:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, offset)
        raise write_error(path, err) from None
    finally:
        os.close(fd)
    return offset


@contextlib.contextmanager
def output_lock(lock_path: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold the lock file ``lock_path`` while the block writes ``what`` (e.g. "these results"),
    so a second process on the same output stops at once with a :class:`BusyError` naming the
    holder's PID and the folder.

    The lock is ``fcntl.flock`` on the file (released by the kernel when the holder exits, however
    it exits), which records ``PID@HOST``; the file is removed on release. A file left by a killed
    process is stale and simply taken over. Where the filesystem has no flock (some network
    filesystems), the recorded PID decides: held while that process lives on this host.
    """
    import fcntl

    lock_path = Path(lock_path)
    me = f"{os.getpid()}@{os.uname().nodename}"
    try:
        lock_path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, file_mode())
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _holder(fd)
                os.close(fd)
                raise _busy(lock_path, what, holder) from None
            except OSError as err:
                if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                    os.close(fd)
                    raise
                holder = _holder(fd)
                if holder and holder != me and _alive(holder):
                    os.close(fd)
                    raise _busy(lock_path, what, holder) from None
            try:  # the holder before us may have removed the file between our open and our lock
                same = os.stat(lock_path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{me}\n".encode())
    except OSError as err:
        raise write_error(lock_path, err) from None
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            lock_path.unlink()  # while still holding it: a waiting process re-checks the inode
        os.close(fd)


def _holder(fd: int) -> str:
    try:
        return os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
    except OSError:
        return ""


def _alive(holder: str) -> bool:
    """Whether the PID@HOST of a lock file names a live process (True for another host: unknowable)."""
    pid, _, host = holder.partition("@")
    if host and host != os.uname().nodename:
        return True
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _busy(lock_path: Path, what: str, holder: str) -> BusyError:
    pid, _, host = holder.partition("@")
    who = f"PID {pid}" + (f" on {host}" if host and host != os.uname().nodename else "") if pid else "a process"
    return BusyError(f"another cslpose process ({who}) is writing {what} here; wait for it to end (or stop it), then "
                     f"rerun the same command to resume (lock: {lock_path.name})", path=lock_path.parent)
