"""A schedule run through `coalenv.core.PlatoonCore` exactly as the env runs it, and the checks of
the episode arguments that `best_schedule` and `replay_schedule` share."""

from __future__ import annotations

import math

import numpy as np

from ..core import Disturbance, PlatoonCore
from ..episode import EnvOptions, certificate_bounds, make_options
from ..errors import ConfigError, ConfigTypeError
from ..gains import GainTable
from ..links import check_no_links_certified
from .certificate import certificate_allows, certificate_budget
from .model import model_of
from .results import Replay


def check_inputs(table, x0, xhat0, horizon_steps, disturbance, links_up=None):
    """``(config, x0, xhat0, periods, disturbance, links_up)`` checked, each refused by name.

    ``links_up`` comes back as a tuple of ints, or None when it is None or has every link up in
    every period (the reliable episode).
    """
    if not isinstance(table, GainTable):
        raise ConfigTypeError(f"table: expected a GainTable but found {type(table).__name__}")
    cfg = table.config
    x = np.asarray(x0, dtype=float)
    xh = np.asarray(xhat0, dtype=float)
    for name, v in (("x0", x), ("xhat0", xh)):
        if v.shape != (cfg.n_x,) or not np.all(np.isfinite(v)):
            raise ConfigError(f"{name}: expected {cfg.n_x} finite numbers but found shape {v.shape}")
    if isinstance(horizon_steps, bool) or not isinstance(horizon_steps, (int, np.integer)) or horizon_steps < 1:
        raise ConfigError(f"horizon_steps: expected an integer >= 1 but found {horizon_steps!r}")
    T = cfg.period_steps
    periods = int(math.ceil(int(horizon_steps) / T))
    dist = None
    if disturbance is not None:
        if not isinstance(disturbance, Disturbance):
            raise ConfigTypeError(
                f"disturbance: expected a coalenv.core.Disturbance or None but found {type(disturbance).__name__}"
            )
        S = periods * T
        parts = []
        for name, arr, width in (
            ("leader", disturbance.leader, None),
            ("process", disturbance.process, cfg.n_x),
            ("measurement", disturbance.measurement, cfg.n_y),
        ):
            if arr is None:
                if name == "leader":
                    raise ConfigError("disturbance.leader: expected an array but found None")
                parts.append(None)
                continue
            a = np.asarray(arr, dtype=float)
            want = (S,) if width is None else (S, width)
            if a.shape[:1] == (1,) and a.shape[1:] == want:
                a = a[0]
            if a.shape != want or not np.all(np.isfinite(a)):
                raise ConfigError(
                    f"disturbance.{name}: expected finite values of shape {want} "
                    f"({periods} periods of {T} steps) but found {np.shape(arr)}"
                )
            parts.append(np.ascontiguousarray(a))
        dist = Disturbance(*parts)
    return cfg, x, xh, periods, dist, check_links_up(table, links_up, periods)


def check_links_up(table: GainTable, links_up, periods: int) -> tuple[int, ...] | None:
    """``links_up`` as a tuple of ``periods`` link bitmasks (None: every link up in every period)."""
    if links_up is None:
        return None
    n_links = table.config.n_links
    every = (1 << n_links) - 1
    want = f"{periods} link bitmasks in [0, {every}] (one per period)"
    if isinstance(links_up, (str, bytes)) or not hasattr(links_up, "__len__"):
        raise ConfigTypeError(f"links_up: expected {want} or None but found {type(links_up).__name__}")
    arr = np.asarray(links_up)
    if arr.ndim != 1 or arr.size != periods:
        raise ConfigError(f"links_up: expected {want} but found shape {arr.shape}")
    if arr.size and (arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer)):
        raise ConfigTypeError(f"links_up: expected {want} but found values of type {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() > every):
        raise ConfigError(f"links_up: expected {want} but found {arr.min()}..{arr.max()}")
    up = tuple(int(u) for u in arr)
    if all(u == every for u in up):
        return None
    check_no_links_certified(0 in table, "links_up: links are down in some period")
    return up


def _period_disturbance(dist: Disturbance | None, j: int, T: int) -> Disturbance | None:
    if dist is None:
        return None
    sl = slice(j * T, (j + 1) * T)
    return Disturbance(
        np.ascontiguousarray(dist.leader[None, sl]),
        None if dist.process is None else np.ascontiguousarray(dist.process[None, sl]),
        None if dist.measurement is None else np.ascontiguousarray(dist.measurement[None, sl]),
    )


def replay_schedule(
    table: GainTable,
    x0: np.ndarray,
    xhat0: np.ndarray,
    schedule,
    disturbance: Disturbance | None = None,
    *,
    certificate: str | float | None = None,
    options: EnvOptions | dict | None = None,
    follow_lmi: bool = False,
    with_r: bool = True,
    links_up=None,
) -> Replay:
    """Run ``schedule`` (one link bitmask per period) through `PlatoonCore` exactly as the env does.

    The core starts as the env's reset does (``u = 0``, ``ρ(0) = e(0)ᵀ𝐏e(0)``, every link
    on) and advances one period per mask with `PlatoonCore.advance_one` and the period's
    slice of ``disturbance`` (the whole horizon, as `best_schedule` takes it), under the
    env's divergence rule (``options``). At every decision ``r`` of every topology is
    computed as the env's ``info["r"]`` (`coalenv.episode.certificate_bounds`, ``options.worst_case``),
    and with a ``certificate`` the replay says whether each decision keeps it
    (`certificate_allows`). ``follow_lmi=True`` ignores ``schedule``'s masks and lets the
    LMI switcher choose on the replayed states (its length still sets the periods).
    ``with_r=False`` skips ``r`` when no certificate asks for it (``Replay.r`` is then empty).
    ``links_up`` (one link bitmask per period of the schedule, as
    `coalenv.episode.EpisodeRealization.links_up`; None: every link up) fails links as the env
    does: a request ``m`` applies the certified topology within ``m & links_up[j]`` and is
    charged for ``m``; the certificate compares ``r`` of the request with ``r`` of the topology
    applied before it, as the shield does.
    """
    sched = [int(s) for s in schedule]
    cfg, x, xh, periods, dist, up = check_inputs(
        table, x0, xhat0, max(1, len(sched)) * table.config.period_steps, disturbance, links_up
    )
    opts = make_options(options, {})
    budget = certificate_budget(certificate)
    model = model_of(table)
    rule = model.rule(opts.worst_case)
    core = PlatoonCore(
        table,
        1,
        horizon_steps=periods * cfg.period_steps,
        diverge_bound=opts.diverge_bound,
        diverge_penalty=opts.diverge_penalty,
    )
    core.reset(0, x, xh)
    core.check_masks(np.asarray(sched, dtype=np.int64))
    n_top = 1 << cfg.n_links
    nx, nu = cfg.n_x, cfg.n_u
    jx = je = comm = 0.0
    diverged = False
    keeps = True
    spent = 0.0
    r0 = None
    rs = []
    lmi = []
    applied = []
    for j, mask in enumerate(sched):
        xi = core.xi[0]
        current = int(core.topology[0])
        if follow_lmi:
            mask = rule.choose(core.xhat(0), xi[nx : nx + nu], float(core.rho[0]), current)
            lmi.append(mask)
        if with_r or budget is not None:
            r_all = certificate_bounds(rule, n_top, core.xhat(0), xi[nx : nx + nu], float(core.rho[0]))
            rs.append(r_all[model.masks])
            if j == 0:
                r0 = float(r_all[current])
            if budget is not None:
                ok, spent = certificate_allows(r_all[current], r_all[mask], spent, budget, r0)
                keeps = keeps and ok
        top = mask if up is None else int(model.masks[model.within[mask & up[j]]])
        applied.append(top)
        charged = None if top == mask else mask  # the env charges the links requested
        res = core.advance_one(top, _period_disturbance(dist, j, cfg.period_steps), charged=charged)
        jx += res.J_x
        je += res.J_e
        comm += res.comm
        if res.diverged:
            diverged = True
            break
    return Replay(
        jx + je + comm,
        jx,
        je,
        comm,
        diverged,
        j + 1 if sched else 0,
        np.array(rs).reshape(len(rs), model.K),
        keeps if budget is not None else None,
        tuple(lmi) if follow_lmi else None,
        tuple(applied),
    )


__all__ = ["check_inputs", "replay_schedule"]
