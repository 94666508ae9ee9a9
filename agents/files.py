"""Writing files safely: atomic writes, one-line errors for a full disk, and the lock of a run folder.

Every file the ``agents`` package and the ``flexarm`` command line write goes through :func:`atomic_path`: the
writer fills a temporary file in the same folder (the same file system, so the rename is atomic; the same suffix, so
writers that go by the extension, such as matplotlib's ``savefig``, still work), which is flushed to disk and then
renamed onto the destination. A crash, a signal or a full disk therefore leaves either the previous file or the new
one, never a truncated one; the temporary file is removed on failure. An ``OSError`` while writing (``ENOSPC``,
``EFBIG``, ``EDQUOT``, a read-only file system, ...) becomes a :class:`WriteError` whose one-line message names the
destination.

:class:`FolderLock` is an advisory lock (``flock``) on ``FOLDER/.lock``, held while a run writes its folder: a second
``flexarm train`` on the same folder is refused instead of interleaving its files with the first one's. The kernel
releases the lock when its process ends, however it ends (SIGKILL included), so a killed run can be resumed at once.
"""

from __future__ import annotations

import errno
import itertools
import json
import logging
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = [
    "LOCK_NAME",
    "FolderLock",
    "FolderLocked",
    "WriteError",
    "atomic_folder",
    "atomic_path",
    "is_scratch",
    "write_bytes",
    "write_json",
    "write_text",
]

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"
_TMP = ".tmp-"  # the marker of temporary names (``.NAME.tmp-PID-K.SUFFIX``)
_counter = itertools.count()


class WriteError(OSError):
    """A file could not be written (the disk is full, the file too large, the folder read-only, ...). Its message
    is one line naming the destination and the reason."""

    def __init__(self, path: str | Path, cause: OSError) -> None:
        code = errno.errorcode.get(cause.errno or 0, "")
        reason = cause.strerror or str(cause) or type(cause).__name__
        super().__init__(cause.errno, f"cannot write {path}: {reason}{f' ({code})' if code else ''}")
        self.path = Path(path)

    def __str__(self) -> str:
        return str(self.strerror)


def is_scratch(name: str) -> bool:
    """Whether a file name is one of this module's own (the lock, a temporary file or folder)."""
    return name == LOCK_NAME or _TMP in name


def _temp_path(path: Path) -> Path:
    """A fresh temporary name beside ``path``, with its suffix (tests replace this to simulate a full disk)."""
    return path.with_name(f".{path.stem}{_TMP}{os.getpid()}-{next(_counter)}{path.suffix}")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(path: Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        pass


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path to write ``path``'s content to; on leaving the block it is flushed and renamed onto
    ``path``; on an error it is removed (an ``OSError`` raised as a :class:`WriteError` naming ``path``)."""
    path = Path(path)
    tmp = _temp_path(path)
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        _remove(tmp)
        if isinstance(exc, WriteError):
            raise
        raise WriteError(path, exc) from None
    except BaseException:
        _remove(tmp)
        raise


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, data: Any, indent: int | None = 2, allow_nan: bool = True) -> Path:
    """Write ``data`` as JSON (and a final newline) to ``path`` atomically."""
    return write_text(path, json.dumps(data, indent=indent, allow_nan=allow_nan) + "\n")


@contextmanager
def atomic_folder(path: str | Path) -> Iterator[Path]:
    """A temporary folder beside ``path`` to fill; on leaving the block it replaces ``path`` (a folder of that name
    is removed first, so the old one is gone only once the new one is complete); removed on an error."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}{_TMP}{os.getpid()}-{next(_counter)}")
    tmp.mkdir(parents=True)
    try:
        yield tmp
        for f in tmp.iterdir():
            _fsync(f)
        if path.exists():
            _remove(path)
        os.replace(tmp, path)
    except OSError as exc:
        _remove(tmp)
        if isinstance(exc, WriteError):
            raise
        raise WriteError(path, exc) from None
    except BaseException:
        _remove(tmp)
        raise


# --------------------------------------------------------------------------- the lock of a run folder
class FolderLocked(OSError):
    """Another process holds the lock of a folder."""


def _lock_fd(fd: int) -> bool:
    """Try to take an exclusive lock on ``fd`` without waiting; False if another process holds it."""
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


class FolderLock:
    """An exclusive lock on ``folder/.lock`` (created with the folder if missing); ``what`` names the folder in the
    error, e.g. ``"--out runs/a"``. Use it as a context manager, or :meth:`acquire` and :meth:`release`."""

    def __init__(self, folder: str | Path, what: str | None = None) -> None:
        self.folder = Path(folder)
        self.what = what or str(self.folder)
        self.created = False  # whether acquire() made the folder (so that a failed command can remove it)
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        if not self.folder.is_dir():
            try:
                self.folder.mkdir(parents=True)
            except FileExistsError:
                pass
            except OSError as exc:
                raise WriteError(self.folder, exc) from None
            else:
                self.created = True
        path = self.folder / LOCK_NAME
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise WriteError(path, exc) from None
        if not _lock_fd(fd):
            error = self._locked(fd)
            os.close(fd)
            raise error
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def check_free(self) -> None:
        """A :class:`FolderLocked` error if another process holds the lock now; creates nothing."""
        try:
            fd = os.open(self.folder / LOCK_NAME, os.O_RDWR)
        except OSError:
            return  # no lock file (or no folder): free
        try:
            if not _lock_fd(fd):
                raise self._locked(fd)
        finally:
            os.close(fd)  # also drops the probe's own lock

    def _locked(self, fd: int) -> FolderLocked:
        holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
        return FolderLocked(errno.EBUSY, f"{self.what}: another flexarm process (pid {holder}) is writing this "
                                         "folder; wait for it to finish or give another folder")  # fmt: skip

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the lock; the file stays (removing it would race)
            self._fd = None

    def remove_if_unused(self) -> None:
        """After :meth:`release`: remove the folder if this lock created it and nothing but scratch files is in it
        (a command that failed before writing anything leaves no empty folder behind)."""
        if self.created and self.folder.is_dir() and all(is_scratch(p.name) for p in self.folder.iterdir()):
            shutil.rmtree(self.folder, ignore_errors=True)

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def files_that_exist(folder: str | Path, described: dict[str, str], exists: Callable[[Path], bool] | None = None
                     ) -> dict[str, str]:  # fmt: skip
    """The entries of ``described`` (``{relative name: what it is}``) whose file or folder is in ``folder``."""
    folder = Path(folder)
    test = exists or (lambda p: p.exists())
    return {name: text for name, text in described.items() if test(folder / name.rstrip("/"))}
