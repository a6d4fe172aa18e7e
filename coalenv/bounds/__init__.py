"""Perfect-information bounds: the cheapest switching schedule of one known episode.

An episode is a known true initial state and a known disturbance realization
(leader profile, process and measurement noise). Its cheapest switching
schedule costs no more than any non-anticipative policy run on the same
episode, so it bounds every switcher from below. `best_schedule` finds it by
branch and bound over the periods and returns the schedule, its cost
(simulated through `coalenv.core.PlatoonCore`, exactly as the env charges
it), and a certified lower bound: the gap between the two is zero up to
round-off when the search closes, and bounded otherwise.

The problem
-----------
Write ``ξ = [x; u; e]`` at a period start, ``σ_j`` the topology of period
``j`` and ``H`` the number of periods. Over one period of topology ``σ``
the closed loop is affine in ``ξ``,

    ξ' = Φ_σ ξ + d_{jσ},    cost_j = ξᵀG_σξ + 2 l_{jσ}ᵀξ + k_{jσ} + c_σ,

with ``Φ_σ = 𝔸_σ^T`` and ``G_σ`` the period's Gramian (`coalenv.simulation.EnvModel`),
``c_σ = c |σ| T`` the link cost, and ``d, l, k`` the disturbance's response:
``d`` its zero-state end point, ``l = Σ_s (𝔸_σ^s)ᵀ W z_s`` and ``k = Σ_s z_sᵀ W z_s``
for its zero-state trajectory ``z_s`` (all zero when undisturbed). The cost of a
schedule is the sum over its periods (the env's ``J_x + J_e + comm``).

Lower bounds on the cost to go (proved in ``docs/choices.md``, "Perfect-information bounds")
------------------------------------------------------------------------------------------
Every bound is a chain of forms on ``z = [1; ξ]`` built backwards from ``P_H = 0`` with
``P_j ⪯`` every topology's one period followed by ``P_{j+1}`` (checked by eigenvalues and
shifted down by any deficit): then ``zᵀP_jz`` is below the cost to go of every tail schedule
from every state. At a node (period ``j``, state ``ξ``) every tail schedule either keeps
``Λ0`` (no link) to the end, which costs exactly ``V0_j(ξ)`` (one quadratic form per period),
or turns on a link in at least one period, which costs at least ``c_link`` (the cheapest
topology with a link) plus its state cost, itself at least ``L_j(ξ)`` (a chain on the state
cost alone). Hence

    cost to go >= max(min(V0_j(ξ), c_link + max(0, L_j(ξ))), T_j(ξ)),

with ``T_j`` a chain on the whole cost made tight near the incumbent schedule's states (built
after a search pass that did not close). If ``V0_j(ξ) <= c_link + L_j(ξ)`` keeping ``Λ0`` to
the end is optimal from that node: the branch is closed with its exact value. Without ``Λ0``
the first bound is ``L_j(ξ) + (H - j) min_σ c_σ``.

With a certificate, a node's children are only the topologies that the
certificate allows (`certificate_allows`), evaluated from what the agents
know at that node (``x̂``, ``u``, ``ρ``) with the env's worst-case method. The
free bounds above hold for every schedule, so they hold for the certified
ones; the closure needs ``Λ0`` to be allowed at the node (staying is always
allowed, so ``Λ0`` to the end is then certified).

Failing links
-------------
With the links that are up in every period (``links_up``, `coalenv.episode.episode_realization`),
a request ``m`` in period ``j`` applies the certified topology within ``m & links_up[j]`` and pays
for ``m``'s links, as the env charges it. Every period then costs at least the reliable cost of
the topology it applies, a certified topology within the links up, so the bounds above hold
with every topology replaced by those (and are built over those only); requesting ``Λ0`` applies
``Λ0`` whatever is up, so ``V0`` and the closure stand. Free, requesting a link that is down
only adds its cost: the search expands the requests within the links up. A certificate compares
``r`` of the request with ``r`` of the topology applied before it, as the shield does; among the
allowed requests that apply the same topology, one beaten on both the link cost and the budget
spent is dropped with proof.

The search
----------
Level by level (one period per level, all nodes of a level as numpy rows):
a node survives when ``g + bound < incumbent / (1 + rel_gap)`` (``g`` the cost so
far). With a certificate the incumbent starts as the LMI switcher's schedule
(it never raises ``r``, so every certificate allows it). The first pass is a
bound-guided beam; each later pass is four times wider, seeded with the best
schedule so far, until one drops no node without proof (exact) or reaches
``max_frontier``. The lower bound returned is the minimum of the final incumbent
and of the bounds of every node dropped without being proved worse (by
``rel_gap`` or by ``max_frontier``), and is never above ``diverge_penalty`` (a
schedule that diverges costs at least that).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from ..core import Disturbance, PlatoonCore
from ..episode import EnvOptions, episode_realization, horizon_steps_of, make_options
from ..errors import ConfigError
from ..gains import GainTable
from .certificate import CERTIFICATES, certificate_allows, certificate_budget
from .model import Episode, lmi_path, model_cost, model_of, path_states, touching_chain
from .replay import check_inputs, replay_schedule
from .results import ROUNDOFF, Replay, ScheduleBound
from .search import Search

#: Slack of the bounds made tight near the incumbent's states (relative to the cost to go there).
_TOUCH_SLACK = 1e-3
#: Most such bounds per search.
_MAX_TOUCHING = 4


def best_schedule(
    table: GainTable,
    x0: np.ndarray,
    xhat0: np.ndarray,
    horizon_steps: int,
    disturbance: Disturbance | None = None,
    *,
    certificate: str | float | None = None,
    options: EnvOptions | dict | None = None,
    rel_gap: float = 0.0,
    max_frontier: int = 50_000,
    beam_width: int | None = None,
    links_up=None,
) -> ScheduleBound:
    """The cheapest switching schedule of one known episode, with a certified lower bound.

    Parameters
    ----------
    table :
        The certified gains (`coalenv.design_gains`).
    x0, xhat0 :
        True initial state and initial estimate, ``(3N,)`` each; the episode starts as the
        env's reset does (``u = 0``, ``ρ(0) = e(0)ᵀ𝐏e(0)``, every link on at the first decision).
    horizon_steps :
        Plant steps; the episode runs ``ceil(horizon_steps / T)`` full periods, as the env does.
    disturbance :
        The whole horizon's realization, a `coalenv.core.Disturbance` with ``leader`` of shape
        ``(S,)``, ``process`` ``(S, 3N)`` and ``measurement`` ``(S, 2N)`` (None when off) for
        ``S`` = periods x ``T`` plant steps (a leading axis of 1 is accepted); None = undisturbed.
        An env episode's realization is `coalenv.episode.episode_realization` ``(config, options,
        seed, reset_options)``: it returns ``x0, xhat0, disturbance, links_up`` exactly as
        ``env.reset(seed=seed, options=reset_options)`` and the env's steps draw them
        (`hindsight_bound` does both).
    certificate :
        None: every certified topology at every decision. ``"paper"``: only schedules that keep
        the paper's condition ``r_new <= r_current`` at every decision, ``r`` computed from what
        the agents know (``x̂``, ``u``, ``ρ``) with ``options.worst_case``. A number ``B >= 0``: the
        budgeted certificate (`certificate_allows`); ``B = 0`` is ``"paper"``.
    options :
        The env's options (`coalenv.episode.EnvOptions` or a dict): ``worst_case`` and the
        divergence rule used by the replay.
    rel_gap :
        Prune nodes within this relative distance of the incumbent (0: exact up to round-off);
        the returned lower bound stays valid and `ScheduleBound.gap` says what was given up.
    max_frontier :
        Most nodes kept per period; the best by their bound are kept and the rest lower the
        returned bound (the search stays certified, its gap may grow).
    beam_width :
        Width of the first, bound-guided beam (default ``4 x`` topologies free, 8 with a
        certificate, where every node costs one evaluation of ``r``); the search then widens
        4x at a time up to ``max_frontier``, each pass seeded by the last one's best
        schedule, and stops at the first that closes. 0: the exact search at once.
    links_up :
        The links that are up in every period: ``periods`` link bitmasks (the realization's
        ``links_up``), or None for reliable links. As in the env with ``link_loss > 0``, a
        request ``m`` in period ``j`` applies the certified topology within ``m & links_up[j]``
        (`coalenv.links.certified_within`) and is charged the link cost of ``m``; a certificate
        compares ``r`` of the request with ``r`` of the topology applied before it, as the
        shield does. ``.schedule`` is what to request, ``.topologies`` what the env applies.

    Returns
    -------
    ScheduleBound
        ``.schedule``, ``.cost`` (simulated through `PlatoonCore`, what
        ``Σ info["cost_total"]`` of the env gives), ``.lower_bound``, ``.gap`` and diagnostics.
        The bound holds for every schedule the certificate allows: for every non-anticipative
        policy on this episode (behind the shield for a certificate).
    """
    t_start = time.perf_counter()
    cfg, x, xh, periods, dist, up = check_inputs(table, x0, xhat0, horizon_steps, disturbance, links_up)
    opts = make_options(options, {})
    budget = certificate_budget(certificate)
    if isinstance(rel_gap, bool) or not isinstance(rel_gap, (int, float)) or not 0 <= rel_gap < 1:
        raise ConfigError(f"rel_gap: expected a number in [0, 1) but found {rel_gap!r}")
    if isinstance(max_frontier, bool) or not isinstance(max_frontier, (int, np.integer)) or max_frontier < 1:
        raise ConfigError(f"max_frontier: expected an integer >= 1 but found {max_frontier!r}")
    if beam_width is not None and (
        isinstance(beam_width, bool) or not isinstance(beam_width, (int, np.integer)) or beam_width < 0
    ):
        raise ConfigError(f"beam_width: expected an integer >= 0 or None but found {beam_width!r}")
    model = model_of(table)
    ep = Episode(model, periods, dist, up)
    rule = model.rule(opts.worst_case)
    probe = PlatoonCore(table, 1, horizon_steps=periods * cfg.period_steps)
    probe.reset(0, x, xh)  # the env's start: ξ = [x; 0; x̂ - x], ρ(0) = e(0)ᵀ𝐏e(0)
    xi0, rho0 = probe.xi[0].copy(), float(probe.rho[0])
    if beam_width is None:  # a certified node costs one evaluation of r per node (the slow part)
        beam_width = 4 * model.K if budget is None else 8
    if budget is None and not beam_width:
        beam_width = 1  # the free search needs an incumbent: a greedy dive by the bound

    def search(sign: float):
        s = Search(model, ep, xi0, rho0, budget, rule, sign)
        if budget is None:  # free: the beam seeds the incumbent
            path, best, source = None, math.inf, "beam"
        else:  # the LMI switcher never raises r: certified for every budget
            path = lmi_path(model, ep, xi0, rho0, rule)
            best = model_cost(model, ep, xi0, path) * (1.0 + ROUNDOFF)  # the LMI path stays a candidate
            source = "lmi"
        nodes = 0
        lower = -math.inf
        chained: set[tuple[int, ...]] = set()
        # widening searches: each seeds the next with its incumbent, each gives a valid bound
        width = min(int(beam_width), int(max_frontier)) if beam_width else int(max_frontier)
        while True:
            b, p, lb, ex, nd = s.run(best, path, float(rel_gap), width)
            nodes += nd
            lower = max(lower, lb)
            if p is not path:
                best, path = b, p
                source = "beam" if width < max_frontier else "search"
            if ex or width >= max_frontier:
                return best, path, lower, ex, nodes, source
            width = min(int(max_frontier), 4 * width)
            key = tuple(path)
            if key not in chained and len(chained) < _MAX_TOUCHING:
                # a lower bound that is tight near the incumbent's states helps the next pass prune
                chained.add(key)
                states = path_states(model, ep, xi0, path)
                chain = touching_chain(model, ep, states, _TOUCH_SLACK)[None]
                ep.touching = chain if ep.touching is None else np.concatenate([ep.touching, chain])

    best, path, lower, exact, nodes, source = search(-1.0)
    schedule = tuple(int(model.masks[a]) for a in path)

    def replay(sched, **kw) -> Replay:
        return replay_schedule(table, x, xh, sched, dist, options=opts, links_up=up, **kw)

    rep = replay(schedule, certificate=certificate, with_r=False)
    if budget is not None and not rep.keeps_certificate:
        # a near tie of r decided the other way in the env's arithmetic: search again, strictly
        _, p2, _, _, n2, source = search(+1.0)
        nodes += n2
        schedule = tuple(int(model.masks[a]) for a in p2)
        rep = replay(schedule, certificate=certificate)
        if not rep.keeps_certificate:  # the LMI switcher on the env's own states keeps it by construction
            schedule = tuple(int(s) for s in replay(schedule, follow_lmi=True).lmi_schedule)
            rep = replay(schedule, certificate=certificate)
            source = "lmi"
    lower = min(lower * (1.0 - ROUNDOFF), rep.total, opts.diverge_penalty)
    cost = rep.total
    gap = (cost - lower) / cost if cost > 0 else 0.0
    return ScheduleBound(
        schedule=schedule,
        topologies=rep.topologies,
        cost=float(cost),
        lower_bound=float(lower),
        gap=float(gap),
        J_x=float(rep.J_x),
        J_e=float(rep.J_e),
        comm=float(rep.comm),
        certificate=certificate,
        exact=bool(exact),
        keeps_certificate=bool(rep.keeps_certificate) if budget is not None else True,
        diverged=bool(rep.diverged),
        nodes=int(nodes),
        seconds=time.perf_counter() - t_start,
        incumbent=source,
    )


def hindsight_bound(
    table: GainTable,
    options: EnvOptions | dict | None,
    seed: int,
    reset_options: dict | None = None,
    *,
    certificate: str | float | None = None,
    **kwargs: Any,
) -> ScheduleBound:
    """`best_schedule` of the env episode ``env.reset(seed=seed, options=reset_options)``.

    The episode of ``gym.make("coalenv/Platoon-v0", config=table.config, options=options)``:
    its initial condition, disturbance and link failures come from
    `coalenv.episode.episode_realization`; ``kwargs`` go to `best_schedule`.
    """

    opts = make_options(options, {})
    real = episode_realization(table.config, opts, seed, reset_options)
    return best_schedule(
        table,
        real.x0,
        real.xhat0,
        horizon_steps_of(table.config, opts),
        real.disturbance,
        certificate=certificate,
        options=opts,
        links_up=real.links_up,
        **kwargs,
    )


__all__ = [
    "CERTIFICATES",
    "ROUNDOFF",
    "Replay",
    "ScheduleBound",
    "best_schedule",
    "certificate_allows",
    "certificate_budget",
    "hindsight_bound",
    "replay_schedule",
]
