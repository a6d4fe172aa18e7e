"""Files written whole or not at all, and output paths checked before the work that fills them.

Every file coalenv writes goes through `replacing`: the content is written to a hidden temporary
file in the same folder (``.NAME.PID-RANDOM.tmp``), flushed and fsynced, then renamed over
``NAME`` with `os.replace`, which is atomic on one file system. A reader, or a run that was
killed, sees the old file or the new one, never half of one; a failure while writing (an
exception, a full disk, ``kill -9``) leaves the old file as it was and at most the hidden
temporary file. The folder is fsynced after the rename so that the new name survives a crash.

`check_output_file` and `check_output_folder` are the checks a command makes before it starts
its work: the file name's extension must be that of what is written there, and the folder
must be one this process can create files in. They create nothing. See docs/choices.md
("Files and run folders").
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import secrets
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from .errors import RunFolderError

#: The end of the hidden temporary names (``.NAME.PID-RANDOM.tmp``).
TMP_SUFFIX = ".tmp"


def temporary_name(path: Path) -> Path:
    """A fresh hidden name beside ``path`` (no glob of visible names matches it)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}{TMP_SUFFIX}")


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # a folder that cannot be opened (some platforms): the rename stands anyway
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def replacing(path: str | Path, mode: str = "wb", **open_kwargs: Any) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on a clean exit it replaces ``path``, whole.

    ``mode`` is ``"wb"`` or ``"w"`` (text; ``open_kwargs`` such as ``newline`` go to `open`).
    The parent folder is created. On an exception the temporary file is removed and ``path``
    is left as it was.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode: expected 'w' or 'wb' but found {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    # O_EXCL: a fresh file; 0o666 less the umask, the permissions a plain open() gives
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        if mode == "w":
            open_kwargs.setdefault("encoding", "utf-8")
        with os.fdopen(fd, mode, **open_kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_folder(path.parent)


def publish(tmp: str | Path, path: str | Path) -> Path:
    """Move a finished file ``tmp`` (written by a library that takes only a name) over ``path``:
    fsync, `os.replace`, fsync the folder. ``tmp`` must be in ``path``'s folder."""
    tmp, path = Path(tmp), Path(path)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    _fsync_folder(path.parent)
    return path


def write_bytes(path: str | Path, data: bytes) -> Path:
    with replacing(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    with replacing(path, "w") as fh:
        fh.write(text)
    return Path(path)


def write_json(path: str | Path, doc: Any, indent: int | None = 1, **dumps_kwargs: Any) -> Path:
    """``doc`` as JSON and a newline; serialised before the file is opened, so that a value JSON
    cannot hold leaves no file behind."""
    return write_text(path, json.dumps(doc, indent=indent, **dumps_kwargs) + "\n")


def write_csv(path: str | Path, header: Iterable[Any], rows: Iterable[Iterable[Any]]) -> Path:
    with replacing(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(list(header))
        w.writerows(rows)
    return Path(path)


def write_npz(path: str | Path, **arrays: Any) -> Path:
    import numpy as np

    with replacing(path, "wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)


def save_figure(fig: Any, path: str | Path, **savefig_kwargs: Any) -> Path:
    """``fig.savefig`` in the format of ``path``'s extension (``.png``, ``.pdf``, ...)."""
    path = Path(path)
    savefig_kwargs.setdefault("format", path.suffix.lstrip(".").lower() or None)
    with replacing(path, "wb") as fh:
        fig.savefig(fh, **savefig_kwargs)
    return path


def save_model(model: Any, path: str | Path) -> Path:
    """A Stable-Baselines3 model's ``save`` (a zip archive)."""
    with replacing(path, "wb") as fh:
        model.save(fh)
    return Path(path)


def save_replay_buffer(model: Any, path: str | Path) -> Path:
    """A Stable-Baselines3 off-policy model's ``save_replay_buffer`` (a pickle)."""
    with replacing(path, "wb") as fh:
        model.save_replay_buffer(fh)
    return Path(path)


# --------------------------------------------------------------------------- checks before the work


def _nearest_existing(path: Path) -> Path:
    p = path
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    return p


def _check_writable(folder: Path, label: str) -> None:
    """``folder`` exists and takes a new file, or can be made: its nearest existing ancestor is a
    folder that takes a new file (permissions, read-only mounts). Creates nothing that stays."""
    anc = _nearest_existing(folder)
    if not anc.is_dir():
        where = f"{folder} is not a folder" if anc == folder else f"{folder} cannot be created: {anc} is not a folder"
        raise RunFolderError(f"{label}: {where}")
    tmp = temporary_name(anc / ".coalenv-probe")
    try:
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except OSError as exc:
        raise RunFolderError(f"{label}: cannot write in {anc} ({exc.strerror or exc})") from None
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def check_output_folder(path: str | Path, what: str = "output folder") -> Path:
    """Fail now, naming ``what`` and ``path``, unless ``path`` is a folder this process can write
    in or can create. Creates nothing."""
    path = Path(path)
    _check_writable(path, f"{what} {path}")
    return path


def check_output_file(path: str | Path, suffix: str, what: str, kind: str | None = None) -> Path:
    """Fail now, naming ``what`` and ``path``, when ``path`` cannot take the ``suffix`` file (e.g.
    ``".json"``) written there: another extension, an existing folder, or a folder this process
    cannot write in or create. ``kind`` names the content in the message. Creates nothing."""
    path = Path(path)
    label = f"{what} {path}"
    if path.suffix.lower() != suffix.lower():
        found = repr(path.suffix) if path.suffix else "no extension"
        kind = kind or suffix.lstrip(".").upper()
        raise RunFolderError(f"{label}: expected a {suffix} file name ({kind} is written there) but found {found}")
    if path.is_dir():
        raise RunFolderError(f"{label}: is a folder; expected a {suffix} file name")
    _check_writable(path.parent, label)
    return path


__all__ = [
    "TMP_SUFFIX",
    "check_output_file",
    "check_output_folder",
    "publish",
    "replacing",
    "save_figure",
    "save_model",
    "save_replay_buffer",
    "temporary_name",
    "write_bytes",
    "write_csv",
    "write_json",
    "write_npz",
    "write_text",
]
