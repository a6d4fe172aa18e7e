"""A cache of the design, one entry per topology and per problem.

Each of the three design problems of a topology (controller, observer,
analysis) is keyed by a hash of exactly the numbers it is built from: the
matrices, the structure masks, the weights and bounds, the design options
and Clarabel settings it uses.  Changing an option therefore re-solves only
the problems it enters (``q_e`` only the analysis LMIs; ``omega_bound_input``
the observer and analysis; a new link graph only the coalition partitions
not seen before), and an interrupted design keeps what it finished.
Entries are small ``.npz`` files written atomically, so parallel workers can
share one directory.

Every entry carries a sha256 `checksum` of its arrays and metadata.  An
entry that does not parse, was made for another key, or fails its checksum
is discarded with a `coalenv.errors.CacheWarning` naming the file, and the
caller solves the problem again (docs/choices.md, "The design cache heals
itself").
"""

from __future__ import annotations

import hashlib
import json
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .atomic import write_npz
from .errors import CacheWarning


def digest(*parts: object) -> str:
    """A stable hash of numbers, arrays, strings and JSON-able mappings."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            a = np.ascontiguousarray(part)
            h.update(f"array{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(json.dumps(part, sort_keys=True, default=str).encode())
        h.update(b"|")
    return h.hexdigest()[:32]


def checksum(arrays: Mapping[str, np.ndarray], meta: Mapping[str, object]) -> str:
    """sha256 of named arrays (name, dtype, shape, bytes) and of ``meta`` without its ``"checksum"``.

    ``meta`` must be JSON-able; it is hashed as canonical JSON, so a
    mapping and its JSON round trip give the same checksum.
    """
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a)  # the array's buffer: the bytes of a.tobytes(), without the copy
    rest = {k: v for k, v in meta.items() if k != "checksum"}
    h.update(json.dumps(rest, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()


class StageCache:
    """Directory of per-problem design results (``None`` = caching off)."""

    def __init__(self, root: str | Path | None) -> None:
        self.root = None if root is None else Path(root)

    def path(self, stage: str, key: str) -> Path:
        assert self.root is not None
        return self.root / f"{stage}-{key}.npz"

    def get(self, stage: str, key: str) -> tuple[dict[str, np.ndarray], dict] | None:
        """``(arrays, meta)`` of a stored result, or None (missing, or discarded as unusable)."""
        if self.root is None:
            return None
        path = self.path(stage, key)
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                arrays = {k: np.array(z[k]) for k in z.files if k != "meta"}
        except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            why = "not a numpy .npz archive" if "pickle" in str(exc) else f"{type(exc).__name__}: {exc}"
            self.discard(stage, key, f"it does not parse: {why}", what="an unreadable")
            return None
        if not isinstance(meta, dict):
            self.discard(stage, key, "its metadata is not a mapping", what="an unreadable")
            return None
        if meta.get("stage") != stage or meta.get("key") != key:
            self.discard(stage, key, "it was made for another problem")
            return None
        if "checksum" not in meta:
            self.discard(stage, key, "it has no checksum")
            return None
        if meta["checksum"] != checksum(arrays, meta):
            self.discard(stage, key, "it fails its checksum")
            return None
        return arrays, meta

    def discard(self, stage: str, key: str, why: str, what: str = "an unusable") -> None:
        """Delete an unusable entry, with a `CacheWarning` that names its file and says why."""
        path = self.path(stage, key)
        warnings.warn(
            f"discarding {what} design cache entry {path} ({why}); it is solved again and rewritten",
            CacheWarning,
            stacklevel=3,
        )
        self.remove(stage, key)

    def remove(self, stage: str, key: str) -> None:
        """Delete an entry if it is there (a cache that cannot be changed is left as it is)."""
        if self.root is None:
            return
        try:
            self.path(stage, key).unlink(missing_ok=True)
        except OSError:
            pass

    def put(self, stage: str, key: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
        if self.root is None:
            return
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            payload = json.loads(json.dumps({**meta, "stage": stage, "key": key}))
            payload["checksum"] = checksum(arrays, payload)
            meta_bytes = np.frombuffer(json.dumps(payload).encode(), dtype=np.uint8)
            write_npz(self.path(stage, key), meta=meta_bytes, **arrays)
        except OSError as exc:  # a read-only cache is not fatal
            warnings.warn(f"could not write the design cache entry for {stage}: {exc}", CacheWarning, stacklevel=2)
