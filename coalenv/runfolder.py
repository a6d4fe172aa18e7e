"""Run folders held by one run at a time.

`claim_folder` creates the folder if needed and takes its lock file, ``FOLDER/.lock``: the file
is opened (created if missing) and locked with `fcntl.flock` for as long as the claim is held,
and it names the holder (pid and host). A second claim while the holder runs fails at once with
`RunFolderError`, naming the folder and the holder. The kernel drops a lock when its process
ends, however it ends (``kill -9`` included), so a later claim takes the folder over, says
whose run left it, and removes the hidden temporary files that run left unfinished. A released
claim removes the lock file. See docs/choices.md ("Files and run folders").
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
from collections.abc import Callable
from pathlib import Path

from .atomic import TMP_SUFFIX
from .errors import RunFolderError

LOCK_NAME = ".lock"


def _holder_text() -> str:
    return f"pid {os.getpid()} on {socket.gethostname()}"


def _read(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    return os.read(fd, 4096).decode(errors="replace").strip()


class FolderClaim:
    """A held claim on a folder; `release` (or leaving the ``with`` block) gives it up."""

    def __init__(self, path: Path, fd: int, previous: str | None) -> None:
        self.path = path
        self.lock = path / LOCK_NAME
        self._fd: int | None = fd
        #: The holder named in a lock left behind by a run that ended without releasing it, else None.
        self.previous = previous

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            # remove the name while still holding the lock; a claim that opened it meanwhile sees
            # that its file is no longer the folder's lock and opens the new one
            if os.path.samestat(os.fstat(self._fd), os.stat(self.lock)):
                os.unlink(self.lock)
        except OSError:
            pass
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FolderClaim:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _remove_temporaries(path: Path, holder: str) -> int:
    """Remove the hidden temporary files (`coalenv.atomic.temporary_name`) that the ended run
    ``holder`` ("pid N on HOST") left unfinished under ``path``; returns how many."""
    m = re.fullmatch(r"pid (\d+) on (.+)", holder)
    if not m or m.group(2) != socket.gethostname():
        return 0
    n = 0
    for p in path.rglob(f".*.{m.group(1)}-*{TMP_SUFFIX}"):
        if re.fullmatch(rf"\..+\.{m.group(1)}-[0-9a-f]{{8}}{re.escape(TMP_SUFFIX)}", p.name):
            with contextlib.suppress(OSError):
                p.unlink()
                n += 1
    return n


def _in_use(what: str, path: Path, holder: str) -> RunFolderError:
    return RunFolderError(
        f"{what} {path}: in use by another run ({holder or 'another process'}); wait for it to end or choose "
        "another folder"
    )


def check_folder_free(path: str | Path, what: str = "--out") -> None:
    """`RunFolderError` now when a live run holds ``path``; takes nothing and creates nothing
    (a check before slow start-up work; `claim_folder` is what holds the folder)."""
    import fcntl

    path = Path(path)
    try:
        fd = os.open(path / LOCK_NAME, os.O_RDONLY)
    except OSError:  # no lock file: no holder (a folder that cannot be read is claim_folder's to report)
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        raise _in_use(what, path, _read(fd)) from None
    finally:
        os.close(fd)


def claim_folder(path: str | Path, what: str = "--out", log: Callable[[str], None] | None = print) -> FolderClaim:
    """Create ``path`` if needed and hold it; `RunFolderError` when another live run holds it or the
    folder cannot be made or written. ``what`` names the option in messages; ``log`` says when a
    lock left by an ended run is taken over."""
    import fcntl

    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise RunFolderError(f"{what} {path}: exists and is not a folder") from None
    except OSError as exc:
        raise RunFolderError(f"{what} {path}: cannot create the folder ({exc.strerror or exc})") from None
    lock = path / LOCK_NAME
    for _ in range(100):
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise RunFolderError(f"{what} {path}: cannot write in the folder ({exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read(fd)
            os.close(fd)
            raise _in_use(what, path, holder) from None
        try:
            current = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            current = False
        if not current:  # the holder released it between our open and our lock: try the new file
            os.close(fd)
            continue
        previous = _read(fd) or None
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (_holder_text() + "\n").encode())
        os.fsync(fd)
        if previous:
            removed = _remove_temporaries(path, previous)
            if log is not None:
                log(
                    f"{path}: taking over the folder from a run that ended without releasing it ({previous})"
                    + (f"; removed {removed} unfinished temporary file(s) it left" if removed else "")
                )
        return FolderClaim(path, fd, previous)
    raise RunFolderError(f"{what} {path}: its lock changed hands 100 times in a row; try again")


__all__ = ["LOCK_NAME", "FolderClaim", "check_folder_free", "claim_folder"]
