"""Writing files safely: atomic writes, a lock for the one writer of a folder, and a check
that an output folder is writable before any compute is spent.

Every file the project writes (voxel files, labels, images, depth maps, checkpoints) goes
through `atomic_write`, so a killed process never leaves a half-written file; `FolderLock`
keeps a second training or generator out of a folder that one is filling.
"""

from __future__ import annotations

import os
import secrets
import socket
import sys
import warnings
from pathlib import Path

__all__ = ["atomic_write", "check_writable", "FolderLock"]


def atomic_write(path: str | os.PathLike, write) -> None:
    """Write a file so that `path` never holds a half-written one: `write(tmp)` writes a
    temporary file beside it (a name of its own per call: process id and a random token,
    so concurrent writers, on one machine or several, never share one), which is then
    renamed into place. The parent folder is created when missing.

    Args:
        path: the file to write.
        write: a function of one `Path`, the temporary file to write (bytes, `np.save`,
            `torch.save`, ...); it must write exactly that path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def check_writable(folder: str | os.PathLike, what: str = "output folder") -> Path:
    """Create `folder` when missing and check that files can be written in it (a probe file
    is written and removed), so that a bad output folder is found before any compute.

    Raises:
        OSError: the folder cannot be created or written; the message names it.
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test.{os.getpid()}.{secrets.token_hex(4)}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise OSError(f"{folder}: cannot write the {what} there ({exc.strerror or exc})") from None
    return folder


class FolderLock:
    """An exclusive lock held by the one writer that may fill a folder (a training's
    output folder, a sequence being generated), from `acquire` (or `with`) to `release`.

    The lock is an OS file lock (`fcntl.flock`; on Windows `msvcrt.locking`) on the file
    FOLDER/NAME, which records who holds it (process, host) and is removed on release. An
    OS lock dies with its process, so a crashed writer never leaves a stale one. Taking a
    lock that another process holds raises at once, naming the holder.
    """

    def __init__(self, folder: str | os.PathLike, what: str = "folder", name: str = ".lock"):
        self.folder, self.what, self.path, self._file = Path(folder), what, Path(folder) / name, None

    def acquire(self) -> "FolderLock":
        check_writable(self.folder, self.what)
        while True:
            f = open(self.path, "a+")
            try:
                _lock_file(f)
            except _HELD:
                f.seek(0)
                holder = f.read().strip() or "another process"
                f.close()
                raise OSError(f"{self.folder}: the {self.what} is in use by {holder} (lock {self.path}); wait for "
                              "it to finish or choose another folder") from None
            except OSError as exc:  # a filesystem without locks: go on, unprotected, and say so
                f.close()
                warnings.warn(f"{self.folder}: cannot lock the {self.what} ({exc.strerror or exc}); a second writer "
                              "into it would not be stopped", stacklevel=2)
                return self
            try:  # the holder before us may have removed the file between our open and our lock
                same = os.fstat(f.fileno()).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            f.close()
        f.seek(0)
        f.truncate()
        f.write(f"process {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        self._file = f
        return self

    def release(self) -> None:
        if self._file is None:
            return
        if sys.platform != "win32":  # removed while still locked, so no one locks a file on its way out
            self.path.unlink(missing_ok=True)
        self._file.close()  # closing the file releases the lock
        self._file = None
        if sys.platform == "win32":
            try:
                self.path.unlink(missing_ok=True)
            except OSError:
                pass

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


_HELD = (BlockingIOError, PermissionError)  # what a non-blocking lock raises when another process holds it


def _lock_file(f) -> None:
    """An exclusive, non-blocking OS lock on an open file (`_HELD` when another holds it)."""
    if sys.platform == "win32":
        import msvcrt

        f.seek(0)
        msvcrt.locking(f.fileno(), msvcrt.LK_NBLCK, 1)
    else:
        import fcntl

        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
