"""Every topology of a platoon: one design per coalition partition, in spawned worker processes.

`design_all` designs one representative per partition (`partition_groups`),
the largest problems first, in ``options.processes`` spawned processes that
run one thread each (`coalenv.threads`), and gives every topology of the
group that design.  A script that designs at import time without the
``if __name__ == "__main__":`` guard still works: the parent designs in its
own process instead.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from ..config import DesignOptions, PlatoonConfig
from ..stagecache import StageCache
from ..threads import one_thread_per_child
from ..topology import check_mask, coalition_labels, coalitions, n_topologies
from .result import DesignFailure, TopologyGains
from .stages import design_topology

if TYPE_CHECKING:
    from tqdm import tqdm

#: A job for one worker: the config and solver options as dicts, the mask, the cache directory.
_Job = tuple[dict, dict, int, str | None]


def partition_groups(config: PlatoonConfig, topologies: Iterable[int]) -> dict[int, list[int]]:
    """Topologies grouped by their coalition partition: ``{representative: [masks...]}``.

    The design of a topology depends on its links only through the
    coalitions they make (`coalenv.topology.masks`), so one design serves
    the whole group.  Representatives are the smallest masks.
    """
    groups: dict[tuple[int, ...], list[int]] = {}
    for m in sorted(int(t) for t in topologies):
        groups.setdefault(tuple(coalition_labels(m, config).tolist()), []).append(int(m))
    return {ms[0]: ms for ms in groups.values()}


def design_all(
    config: PlatoonConfig,
    options: DesignOptions,
    topologies: Iterable[int] | None = None,
    progress: bool = False,
    cache: str | Path | None = None,
) -> tuple[dict[int, TopologyGains], dict[int, DesignFailure]]:
    """Design every topology (in ``options.processes`` spawned processes): ``(gains, failures)``.

    One design is made per coalition partition (`partition_groups`) and
    shared by every topology with that partition (``sources`` then says
    ``"shared:<mask>"``, a failure's ``shared_from`` the representative).
    ``cache`` is a directory for the per-problem `StageCache` (None = no
    caching).
    """
    todo = list(range(n_topologies(config))) if topologies is None else [int(m) for m in topologies]
    for m in todo:
        check_mask(m, config)
    groups = partition_groups(config, todo)
    reps = sorted(groups, key=lambda m: -_work_estimate(config, m))
    opt = options.solver_dict()
    cache_root = None if cache is None else str(cache)
    jobs = [(config.to_dict(), opt, m, cache_root) for m in reps]
    parallel = options.processes > 1 and len(jobs) > 1
    if parallel and _importing_main_in_a_worker():
        # a spawned worker re-runs an unguarded script: leave quietly, the parent designs serially
        raise SystemExit(1)
    results = None
    if parallel:
        from concurrent.futures.process import BrokenProcessPool  # imported here: `import coalenv` stays light

        try:
            results = _run_parallel(jobs, min(options.processes, len(jobs)), progress)
        except BrokenProcessPool:
            warnings.warn(
                "parallel design failed to start its worker processes (a script that designs "
                "at import time needs the `if __name__ == '__main__':` guard); designing in "
                "this process instead",
                RuntimeWarning,
                stacklevel=2,
            )
    if results is None:
        with _progress_bar(len(jobs), progress) as bar:
            results = []
            for job in jobs:
                results.append(_worker(job))
                bar.update(1)
    gains: dict[int, TopologyGains] = {}
    dropped: dict[int, DesignFailure] = {}
    for rep, res in results:
        for m in groups[rep]:
            if isinstance(res, DesignFailure):
                dropped[m] = res if m == rep else dataclasses.replace(res, shared_from=rep)
            elif m == rep:
                gains[m] = res
            else:
                gains[m] = dataclasses.replace(
                    res,
                    mask=m,
                    status=dict(res.status),
                    margins=dict(res.margins),
                    sources={k: f"shared:{rep}" for k in res.sources},
                )
    return dict(sorted(gains.items())), dict(sorted(dropped.items()))


def _work_estimate(config: PlatoonConfig, mask: int) -> int:
    """Relative cost of a topology for scheduling: the largest problems (big coalitions) first."""
    return sum(len(c) ** 3 for c in coalitions(mask, config))


def _worker(job: _Job) -> tuple[int, TopologyGains | DesignFailure]:
    cfg, opt, mask, cache_root = job
    cache = StageCache(cache_root)
    return mask, design_topology(PlatoonConfig.from_dict(cfg), mask, DesignOptions.from_dict(opt), cache)


def _recording_worker(job: _Job):
    """`_worker` in a spawned process: its warnings (a healed cache entry, ...) go back to the parent."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mask, res = _worker(job)
    return mask, res, [(w.category, str(w.message)) for w in caught]


def _importing_main_in_a_worker() -> bool:
    """True inside a spawned process that is still importing the parent's main module."""
    # set by multiprocessing's spawn while the child unpickles its preparation data
    return bool(getattr(mp.current_process(), "_inheriting", False))


def _run_parallel(jobs: list[_Job], processes: int, progress: bool):
    from concurrent.futures import ProcessPoolExecutor, as_completed

    out = []
    with one_thread_per_child(), _progress_bar(len(jobs), progress) as bar:
        with ProcessPoolExecutor(max_workers=processes, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(_recording_worker, j) for j in jobs]  # already ordered: largest first
            try:
                for f in as_completed(futs):
                    mask, res, caught = f.result()  # a worker's exception (a bug) is raised here
                    for category, message in caught:  # shown here, where the caller can see or filter them
                        warnings.warn(message, category, stacklevel=4)
                    out.append((mask, res))
                    bar.update(1)
            except BaseException:
                for f in futs:  # the topologies not yet started are not designed for nothing
                    f.cancel()
                raise
    return out


def _progress_bar(total: int, enabled: bool) -> tqdm:
    from tqdm import tqdm

    return tqdm(total=total, desc="designing topologies", unit="topology", disable=not enabled)
