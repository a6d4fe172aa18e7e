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
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
import zipfile
from pathlib import Path

import numpy as np

STAGES = ("controller", "observer", "analysis")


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


class StageCache:
    """Directory of per-problem design results (``None`` = caching off)."""

    def __init__(self, root: str | Path | None) -> None:
        self.root = None if root is None else Path(root)

    def path(self, stage: str, key: str) -> Path:
        assert self.root is not None
        return self.root / f"{stage}-{key}.npz"

    def get(self, stage: str, key: str) -> tuple[dict[str, np.ndarray], dict] | None:
        """``(arrays, meta)`` of a stored result, or None (missing or unreadable)."""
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
            warnings.warn(f"ignoring an unreadable design cache entry {path}: {exc}", stacklevel=2)
            return None
        if meta.get("stage") != stage or meta.get("key") != key:
            warnings.warn(f"ignoring a design cache entry made for something else: {path}", stacklevel=2)
            return None
        return arrays, meta

    def put(self, stage: str, key: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
        if self.root is None:
            return
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            path = self.path(stage, key)
            tmp = path.with_name(path.name + f".tmp{os.getpid()}")
            payload = {**meta, "stage": stage, "key": key}
            with open(tmp, "wb") as fh:
                np.savez(fh, meta=np.frombuffer(json.dumps(payload).encode(), dtype=np.uint8), **arrays)
            os.replace(tmp, path)
        except OSError as exc:  # a read-only cache is not fatal
            warnings.warn(f"could not write the design cache entry for {stage}: {exc}", stacklevel=2)
