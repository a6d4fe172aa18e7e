"""Where a `GainTable` comes from: shipped with the package, cached, or freshly designed.

``design_gains(config)`` returns the table for ``config``: a table shipped
inside the package (``coalenv/data``: the paper's and the named scenarios'
of `coalenv.scenarios`) when one was made for ``config``'s design fields,
else a cached design, else a fresh design (which is then cached).  Loading
checks a table's fingerprint and checksum and re-verifies every topology in
numpy (a shipped table, verified when it was written and by the tests, is
checked by its checksum only).  A cached table that fails any of it is
rebuilt with a `coalenv.errors.CacheWarning`.

The table itself and its file format are `coalenv.gain_table`; its names are
importable from here too (``from coalenv.gains import GainTable``).
"""

from __future__ import annotations

import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

from .config import DesignOptions, PlatoonConfig
from .design import DesignFailure, design_all
from .errors import CacheWarning, DesignError, GainTableError
from .gain_table import (  # noqa: F401  (re-exported: coalenv.gains is where tables are imported from)
    FORMAT_VERSION,
    GainTable,
    check_table_matches,
    config_differences,
    fingerprint,
    pack_stack,
    unpack_stack,
)
from .topology import n_topologies

DATA_DIR = Path(__file__).with_name("data")
"""Where the shipped tables live: every ``*.npz`` in it is one (``benchmarks/scenario_tables.py`` writes them)."""
SHIPPED_PATH = DATA_DIR / "paper_gains.npz"


# ----------------------------------------------------------------- shipped
_SHIPPED_INDEX: dict[tuple, dict[str, Path]] = {}


def shipped_tables() -> dict[str, Path]:
    """Fingerprint -> file of every table shipped in `DATA_DIR` (read from each file: its
    ``fingerprint`` member, or its metadata where it has none).

    A shipped file whose metadata cannot be read is a broken install: a
    `GainTableError` names it. Memoized on the files' names, sizes and times.
    """
    files = sorted(DATA_DIR.glob("*.npz"))
    key = tuple((f.name, *_stat(f)) for f in files)
    if key not in _SHIPPED_INDEX:
        index: dict[str, Path] = {}
        for f in files:
            try:
                with np.load(f, allow_pickle=False) as z:
                    if "fingerprint" in z.files:  # a stacked file (see GainTable.save)
                        fp = bytes(z["fingerprint"]).decode()
                    else:
                        fp = json.loads(bytes(z["meta"]).decode())["fingerprint"]
                index[fp] = f
            except Exception as exc:
                raise GainTableError(
                    f"{f}: unreadable shipped gain table ({type(exc).__name__}); reinstall coalenv"
                ) from None
        _SHIPPED_INDEX.clear()
        _SHIPPED_INDEX[key] = index
    return dict(_SHIPPED_INDEX[key])


def _stat(f: Path) -> tuple[int, int]:
    st = f.stat()
    return st.st_size, st.st_mtime_ns


def shipped_path(config: PlatoonConfig, options: DesignOptions | None = None) -> Path | None:
    """The shipped file that holds the table of ``config`` (and ``options``), or None.

    Only the design fields count (the fingerprint), so a config that differs
    from a shipped one in ``link_cost``, ``kappa_steps`` or ``period_steps``
    is served that file.
    """
    return shipped_tables().get(fingerprint(config, options or DesignOptions()))


def load_shipped(path: str | Path, config: PlatoonConfig, options: DesignOptions | None = None) -> GainTable:
    """A shipped table for ``config``: its checksum is required and checked, its gains are not re-verified.

    Every shipped table was verified in numpy when it was written and is
    verified again by the test suite; the sha256 checksum then proves the
    bytes are those, so loading one costs no solver run and no
    verification (docs/choices.md, "Named scenarios").
    """
    return GainTable.load(path, config, options, verify=False, require_checksum=True)


# ------------------------------------------------------------------- cache
def cache_dir() -> Path:
    """``$COALENV_CACHE_DIR``, else ``$XDG_CACHE_HOME/coalenv``, else ``~/.cache/coalenv``."""
    env = os.environ.get("COALENV_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "coalenv"


def cache_path(config: PlatoonConfig, options: DesignOptions) -> Path:
    return cache_dir() / f"gains-{fingerprint(config, options)}.npz"


def stage_cache_dir() -> Path:
    """Where the per-problem design cache lives: ``cache_dir() / "stages"``."""
    return cache_dir() / "stages"


def design_table(
    config: PlatoonConfig,
    options: DesignOptions | None = None,
    progress: bool = False,
    stage_cache: str | Path | None = None,
) -> GainTable:
    """Design a table, reusing per-problem results from ``stage_cache`` (None = solve all).

    Stops if the all-links topology fails (Assumption 1).
    """
    return _design(config, options or DesignOptions(), progress, stage_cache)[0]


def _design(
    config: PlatoonConfig, options: DesignOptions, progress: bool, stage_cache: str | Path | None
) -> tuple[GainTable, dict[int, DesignFailure]]:
    """`design_table` and the failures behind its ``dropped`` reasons."""
    t0 = time.perf_counter()
    gains, failures = design_all(config, options, progress=progress, cache=stage_cache)
    full = n_topologies(config) - 1
    if full in failures:
        raise DesignError(
            f"the topology with every link on (mask {full}) failed, so Assumption 1 cannot be met: {failures[full]}"
        )
    dropped = {m: str(f) for m, f in failures.items()}
    return GainTable(config, options, gains, dropped, time.perf_counter() - t0), failures


def design_gains(
    config: PlatoonConfig | None = None,
    options: DesignOptions | None = None,
    *,
    cache: bool = True,
    progress: bool = False,
) -> GainTable:
    """The certified gain table of ``config``: shipped, cached or freshly designed."""
    config = config or PlatoonConfig.paper()
    options = options or DesignOptions()
    shipped = shipped_path(config, options)
    if shipped is not None:
        table = load_shipped(shipped, config, options)
        table.source = "shipped"
        return table
    if cache:
        path = cache_path(config, options)
        if path.exists():
            try:
                table = GainTable.load(path, config, options, require_checksum=True)
                table.source = "cache"
                return table
            except GainTableError as exc:
                warnings.warn(f"rebuilding the cached gain table: {exc}", CacheWarning, stacklevel=2)
                try:
                    path.unlink(missing_ok=True)
                except OSError:
                    pass
        table, failures = _design(config, options, progress, stage_cache_dir())
        transient = {m: f for m, f in failures.items() if f.transient}
        if transient:  # the next call designs those topologies again instead of reading a degraded table
            m, failure = next(iter(transient.items()))
            warnings.warn(
                f"not caching the gain table {path}: topology {m} was dropped because the solver raised ({failure})",
                CacheWarning,
                stacklevel=2,
            )
            return table
        try:
            table.save(path)
        except OSError as exc:  # a read-only cache is not fatal
            warnings.warn(f"could not write the gain cache {path}: {exc}", CacheWarning, stacklevel=2)
        return table
    return design_table(config, options, progress=progress)


__all__ = [
    "GainTable",
    "GainTableError",
    "cache_dir",
    "cache_path",
    "check_table_matches",
    "config_differences",
    "design_gains",
    "design_table",
    "load_shipped",
    "shipped_path",
    "shipped_tables",
    "stage_cache_dir",
]
