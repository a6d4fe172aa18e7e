"""The design of one topology: its three problems in order, each read from the design cache or solved.

`design_topology` returns the verified gains or a `DesignFailure`.  Only
what a solve can raise without a bug behind it (`SOLVER_FAILURES`) becomes
a failure; any other exception propagates.  A failure with a cached result
heals the cache: the entries read are deleted and everything is solved
afresh (docs/choices.md, "The design cache heals itself").
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable

import numpy as np

from ..closedloop import closed_loop_matrix, masked_plant
from ..config import DesignOptions, PlatoonConfig
from ..errors import CacheWarning, VerificationError
from ..model import plant
from ..stagecache import StageCache
from ..topology import masks as topology_masks
from .keys import analysis_key, controller_key, observer_key, stage_entry_problem
from .problems import CONTROLLER_RETRY_FACTOR, design_analysis, design_controller, design_observer
from .result import CHECK_FAILED, SOLVER_ERROR, DesignFailure, TopologyGains
from .verify import CONTROLLER_TOL, theorem1_margin, verify_topology

#: What a solve may raise that drops the topology instead of stopping the design: the solver is not
#: installed, it ran out of memory, or a factorisation of its solution failed (scipy.linalg raises
#: numpy's LinAlgError too).  A Clarabel panic is already a status (`coalenv.lmi`).  Anything else
#: is a bug and propagates.
SOLVER_FAILURES: tuple[type[BaseException], ...] = (ImportError, MemoryError, np.linalg.LinAlgError)
#: A negative σ down to this is solver round-off and is clipped to 0; below it the topology fails.
SIGMA_CLIP_TOL = 1e-8

#: A stage's arrays and metadata; arrays None where the solver's status was not accepted.
_Result = tuple[dict[str, np.ndarray] | None, dict]


def design_topology(
    config: PlatoonConfig, mask: int, options: DesignOptions, cache: StageCache | None = None
) -> TopologyGains | DesignFailure:
    """Design and verify one topology; return its gains or why it failed.

    With a `StageCache`, each of the three problems is looked up by its key
    (`controller_key`, ...) and only solved when missing; ``sources`` of the
    result records ``"solved"`` or ``"cache"`` per problem.  Cached results
    go through the same numpy verification as fresh ones.  A cached entry
    that lacks what the design reads (`stage_entry_problem`) is discarded
    and solved again.  When a topology fails with any cached result, the
    entries it read are deleted and every problem is solved afresh: if the
    fresh design passes, the cache was bad, and a `coalenv.errors.CacheWarning`
    names its files; if it fails too, that failure is returned.
    """
    cache = cache or StageCache(None)
    first = _Attempt(config, mask, options, cache, read_cache=True)
    result = first.run()
    if isinstance(result, TopologyGains) or not first.read:
        return result
    for stage, key, _, _ in first.read:
        cache.remove(stage, key)
    again = _Attempt(config, mask, options, cache, read_cache=False)
    fresh = again.run()
    if isinstance(fresh, TopologyGains):
        # the entries a fresh solve does not reproduce are the bad ones (all read, if none differs)
        read, solved = first.read, again.solved
        bad = [(st, key) for st, key, arrays, meta in read if not _same_result(solved.get((st, key)), arrays, meta)]
        files = ", ".join(str(cache.path(st, key)) for st, key in bad or [e[:2] for e in read])
        warnings.warn(
            f"discarding the design cache entry {files}: it gave topology {mask} gains that fail "
            f"({result}); solved again and rewritten",
            CacheWarning,
            stacklevel=2,
        )
    return fresh


def _same_result(fresh: tuple[dict, dict] | None, arrays: dict[str, np.ndarray], meta: dict) -> bool:
    """Whether a cached result equals a fresh solve's ``(arrays, meta)`` of the same key."""
    if fresh is None:
        return False
    f_arrays, f_meta = fresh
    return (
        set(f_arrays) == set(arrays)
        and all(np.array_equal(f_arrays[k], arrays[k]) for k in arrays)
        and all(meta.get(k) == v for k, v in f_meta.items())
    )


class _Attempt:
    """One pass of `design_topology`: the three problems in order, then the numpy verification.

    Records every cached entry it read in ``read`` as ``(stage, key, arrays,
    meta)`` and every problem it solved in ``solved`` as ``{(stage, key):
    (arrays, meta)}``.
    """

    def __init__(
        self, config: PlatoonConfig, mask: int, options: DesignOptions, cache: StageCache, read_cache: bool
    ) -> None:
        self.config, self.mask, self.options, self.cache, self.read_cache = config, mask, options, cache, read_cache
        self.mk = topology_masks(mask, config)
        self.status: dict[str, str] = {}
        self.sources: dict[str, str] = {}
        self.read: list[tuple[str, str, dict, dict]] = []
        self.solved: dict[tuple[str, str], tuple[dict, dict]] = {}

    def run(self) -> TopologyGains | DesignFailure:
        t0 = time.perf_counter()
        config, mask, options, mk = self.config, self.mask, self.options, self.mk
        out = self.stage("controller", lambda: controller_key(config, mask, options), self.solve_controller)
        if isinstance(out, DesignFailure):
            return out
        ctrl, _ = out
        k = _project_k(config, mk, ctrl["K"])
        kx, ku, pz = k[:, : config.n_x], k[:, config.n_x :], ctrl["Pz"]
        out = self.stage("observer", lambda: observer_key(config, mask, options), self.solve_observer)
        if isinstance(out, DesignFailure):
            return out
        obs, obs_meta = out
        gain_l = np.where(mk["L"], obs["L"], 0.0)
        beta, sigma = float(obs_meta["beta"]), float(obs_meta["sigma"])
        if sigma < -SIGMA_CLIP_TOL:
            return DesignFailure("observer", CHECK_FAILED, f"σ = {sigma:.3g} < 0 beyond round-off")
        # σ comes back about -1e-10 where E = 0 (one coalition); raising σ only relaxes the LMI
        sigma = max(sigma, 0.0)
        p = plant(config)
        a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
        amat = closed_loop_matrix(p, a_lam, b_lam, kx, ku, gain_l)

        def solve_analysis():
            st, pmat, _ = design_analysis(config, mask, kx, ku, gain_l, options)
            return st, None if pmat is None else {"P": pmat}, {}

        out = self.stage("analysis", lambda: analysis_key(config, mask, amat, options), solve_analysis)
        if isinstance(out, DesignFailure):
            return out
        pmat = out[0]["P"]
        structured = options.analysis != "lyapunov"
        pmat = 0.5 * (pmat + pmat.T)
        if structured:
            pmat = np.where(mk["P"], pmat, 0.0)
        g = TopologyGains(mask, kx, ku, gain_l, pmat, pz, beta, sigma, self.status, {}, 0.0)
        try:
            margins = verify_topology(config, g, structured_p=structured)
        except VerificationError as exc:
            return DesignFailure("verification", CHECK_FAILED, str(exc))
        return dataclasses.replace(g, margins=margins, time=time.perf_counter() - t0, sources=self.sources)

    def stage(
        self, name: str, key_of: Callable[[], str], solve: Callable[[], tuple[str, dict | None, dict]]
    ) -> tuple[dict[str, np.ndarray], dict] | DesignFailure:
        """``(arrays, meta)`` of one problem, from the cache or ``solve() -> (status, arrays, meta)``.

        A status `coalenv.lmi.status_ok` rejects and a `SOLVER_FAILURES`
        exception (from the solve or from the key, which reads the solver's
        version) are returned as a `DesignFailure`.
        """
        try:
            arrays, meta = self._lookup_or_solve(name, key_of(), solve)
        except SOLVER_FAILURES as exc:
            return DesignFailure(name, SOLVER_ERROR, f"{type(exc).__name__}: {exc}")
        if arrays is None:
            return DesignFailure(name, meta["status"])
        return arrays, meta

    def _lookup_or_solve(self, name: str, key: str, solve) -> _Result:
        hit = self.cache.get(name, key) if self.read_cache else None
        if hit is not None:
            problem = stage_entry_problem(self.config, name, *hit)
            if problem is not None:
                self.cache.discard(name, key, f"it {problem}")
                hit = None
        if hit is not None:
            arrays, meta = hit
            self.sources[name] = "cache"
            self.read.append((name, key, arrays, meta))
        else:
            st, arrays, meta = solve()
            meta = {"status": st, **meta}
            self.sources[name] = "solved"
            if arrays is not None:
                self.solved[(name, key)] = (arrays, meta)
                self.cache.put(name, key, arrays, meta)
        self.status[name] = meta["status"]
        return arrays, meta

    def solve_controller(self) -> tuple[str, dict | None, dict]:
        config, mask, options = self.config, self.mask, self.options
        st, k, pz, _ = design_controller(config, mask, options)
        if k is None or theorem1_margin(config, _project_k(config, self.mk, k), pz)[0] < -CONTROLLER_TOL:
            # measured: near the boundary Clarabel's chordal solve can come back inaccurate
            # (AlmostSolved, Theorem 1 violated by ~1e-3); a stricter LMI margin cures it
            stricter = CONTROLLER_RETRY_FACTOR * options.controller_margin
            retry = dataclasses.replace(options, controller_margin=stricter)
            st2, k, pz, _ = design_controller(config, mask, retry)
            st = f"{st} (retry with margin {retry.controller_margin:g}: {st2})"
        return st, None if k is None else {"K": k, "Pz": pz}, {}

    def solve_observer(self) -> tuple[str, dict | None, dict]:
        st, gain_l, beta, sigma, _ = design_observer(self.config, self.mask, self.options)
        return st, None if gain_l is None else {"L": gain_l}, {"beta": beta, "sigma": sigma}


def _project_k(config: PlatoonConfig, mk: dict[str, np.ndarray], k: np.ndarray) -> np.ndarray:
    """``K = [Kx, Ku]`` with the entries outside ``M_Λ`` set to exact zeros."""
    return np.hstack([np.where(mk["Kx"], k[:, : config.n_x], 0.0), np.where(mk["Ku"], k[:, config.n_x :], 0.0)])
