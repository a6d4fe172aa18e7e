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
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .core import Disturbance, PlatoonCore
from .episode import EnvOptions, certificate_bounds, episode_realization, make_options
from .errors import ConfigError, ConfigTypeError
from .gains import GainTable
from .simulation import EnvModel
from .switching import SwitchingRule, budget_allows, budget_allows_batch

#: Named certificates of `best_schedule`: ``"paper"`` is the budget 0 (``r_new <= r_current``).
CERTIFICATES = ("paper",)
#: Relative round-off margin: comparisons of ``r`` across two arithmetic paths, and the lower bound.
ROUNDOFF = 1e-9
#: Rows of one batched expansion (children = rows x topologies), to bound memory.
_CHUNK_CHILDREN = 1 << 16
#: ``θ``: the share of the quadratic part a disturbed lower bound gives up to absorb its linear part.
_THETA = 0.05
#: Slack of the bounds made tight near the incumbent's states (relative to the cost to go there).
_TOUCH_SLACK = 1e-3
#: Most such bounds per search.
_MAX_TOUCHING = 4


# ----------------------------------------------------------------- certificate
def certificate_allows(r_now, r_new, spent, budget, r0):
    """Whether the certificate allows switching from ``r_now`` to ``r_new``, and the budget spent after.

    The budgeted certificate: a decision may raise the certificate value ``r``
    (`coalenv.switching.SwitchingRule.costs`: the worst case over the ellipsoid's box,
    or the ellipsoid, plus ``κ c |Λ|``) as long as the total of the increases over the
    episode stays within ``budget · r0``; once the budget is spent, the strict rule
    ``r_new <= r_now`` holds. ``budget = 0`` is the paper's rule; ``budget = inf``
    allows every certified topology.

    Parameters
    ----------
    r_now :
        ``r`` of the topology active at the decision (the env's current topology).
    r_new :
        ``r`` of the requested topology at the same decision (a number or an array);
        ``inf`` (a dropped topology) is never allowed.
    spent :
        Total of the increases of ``r`` allowed so far in the episode (0 at the start).
    budget :
        ``B >= 0`` (``math.inf`` allowed).
    r0 :
        ``r(0)``: ``r`` of the topology active at the episode's first decision (every
        link on), evaluated at that decision; ``>= 0``.

    Returns
    -------
    (allowed, spent_after) :
        ``allowed`` when ``r_new <= r_now``, or when ``spent + (r_new - r_now) <= budget · r0``;
        ``spent_after = spent + max(0, r_new - r_now)`` when allowed, else ``spent``.
        Decreases of ``r`` do not refund the budget. Scalars give a bool and a float.
    """
    b = _nonneg_number("budget", budget)
    r0v = _nonneg_number("r0", r0)
    if not math.isfinite(r0v):
        raise ConfigError(f"r0: expected a finite value >= 0 but found {r0!r}")
    if np.ndim(r_now) == 0 and np.ndim(r_new) == 0 and np.ndim(spent) == 0:
        return budget_allows(float(r_now), float(r_new), float(spent), b, r0v)  # the shield's rule itself
    cap = math.inf if math.isinf(b) else b * r0v
    return budget_allows_batch(np.asarray(r_now, float), r_new, spent, cap)


def _nonneg_number(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ConfigTypeError(f"{name}: expected a number but found {v!r}")
    f = float(v)
    if not f >= 0:  # NaN too
        raise ConfigError(f"{name}: expected a value >= 0 but found {v!r}")
    return f


def certificate_budget(certificate: Any) -> float | None:
    """The budget ``B`` of a certificate argument: None (free), ``"paper"`` (0.0) or a number ``B >= 0``."""
    if certificate is None:
        return None
    if isinstance(certificate, str):
        if certificate not in CERTIFICATES:
            raise ConfigError(
                f"certificate: expected None, one of {CERTIFICATES} or a budget >= 0 but found {certificate!r}"
            )
        return 0.0
    if isinstance(certificate, bool) or not isinstance(certificate, (int, float, np.integer, np.floating)):
        raise ConfigTypeError(
            f"certificate: expected None, one of {CERTIFICATES} or a budget >= 0 but found {certificate!r}"
        )
    return _nonneg_number("certificate", certificate)


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class ScheduleBound:
    """The cheapest schedule found for one episode, its simulated cost and a certified lower bound."""

    schedule: tuple[int, ...]
    """Link bitmask of every period, in order."""
    cost: float
    """What the schedule costs: ``J_x + J_e + comm`` summed over the episode, simulated through
    `coalenv.core.PlatoonCore` as the env charges it (``Σ info["cost_total"]``)."""
    lower_bound: float
    """No schedule (that the certificate allows) costs less on this episode."""
    gap: float
    """``(cost - lower_bound) / cost``; at round-off (``~ROUNDOFF``) when `exact`."""
    J_x: float
    J_e: float
    comm: float
    certificate: str | float | None
    """The certificate argument: None (free), ``"paper"`` or a budget ``B``."""
    exact: bool
    """The search closed: no node was dropped without proof (the gap is round-off only)."""
    keeps_certificate: bool
    """The schedule keeps the certificate when replayed through the core (True when free)."""
    diverged: bool
    """The schedule's replay diverged (only if every schedule examined did)."""
    nodes: int
    """Nodes expanded by the branch and bound (both passes)."""
    seconds: float
    """Wall time of the call."""
    incumbent: str
    """Where the schedule came from: ``"lmi"``, ``"beam"`` or ``"search"``."""


class Replay(NamedTuple):
    """A schedule run through the simulation core, as the env runs it."""

    total: float
    J_x: float
    J_e: float
    comm: float
    diverged: bool
    periods: int
    """Periods run (fewer than the schedule's when it diverged)."""
    r: np.ndarray
    """``r`` of every certified topology (columns in ``table.masks`` order) at every decision run."""
    keeps_certificate: bool | None
    """Every decision keeps the certificate (None without one)."""
    lmi_schedule: tuple[int, ...] | None
    """With ``follow_lmi=True``: the LMI switcher's choices made on the replayed states."""


# -------------------------------------------------------------- the problem
class _Model:
    """Per gain table: the period maps, Gramians, link costs and the undisturbed bounds."""

    def __init__(self, table: GainTable) -> None:
        em = EnvModel.for_table(table)
        cfg = table.config
        self.env_model = em
        self.config = cfg
        self.masks = np.array(table.masks, dtype=np.int64)
        K = self.masks.size
        self.K = K
        self.n = em.n_xi
        self.phi_t = np.ascontiguousarray(em.phi_t[self.masks])  # ξ' = ξ @ phi_t (row form)
        self.gram = np.ascontiguousarray(em.gram[self.masks, 0] + em.gram[self.masks, 1])
        self.comm = em.link_cost_period[self.masks].astype(float)
        self.rho_a = em.rho_a[self.masks]
        self.rho_b = em.rho_b[self.masks]
        n = self.n
        # ξ @ cat = [ξ Φ_σᵀ for σ] and [ξ G_σ for σ], one product each
        self.phi_cat = np.ascontiguousarray(self.phi_t.transpose(1, 0, 2).reshape(n, K * n))
        self.gram_cat = np.ascontiguousarray(self.gram.transpose(1, 0, 2).reshape(n, K * n))
        self.i0 = int(np.flatnonzero(self.masks == 0)[0]) if 0 in table else None
        self.i_full = int(np.flatnonzero(self.masks == (1 << cfg.n_links) - 1)[0])
        others = self.comm[np.arange(K) != self.i0] if self.i0 is not None else self.comm
        self.c_link = float(others.min()) if others.size else math.inf
        self.c_min = float(self.comm.min())
        self.amat = np.ascontiguousarray(em.amat[self.masks])
        self.gain_l = em.gains_l[self.masks]
        self.b0 = em.b0
        self.weights = em.stage_weights
        self._undisturbed: list[tuple[np.ndarray, np.ndarray]] = [(np.zeros((n, n)), np.zeros((n, n)))]
        self.rules: dict[str, SwitchingRule] = {}

    def rule(self, method: str) -> SwitchingRule:
        if method not in self.rules:
            self.rules[method] = SwitchingRule(self.env_model.table, method)
        return self.rules[method]

    def undisturbed_forms(self, h: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(V0, L)`` quadratic forms of the tail of ``0..h`` periods (cached, grown as needed)."""
        forms = self._undisturbed
        while len(forms) <= h:
            v0, lb = forms[-1]
            zero = np.zeros(self.n)
            s, _, _ = _common_lower(self, lb, zero, 0.0, None, None, None, disturbed=False)
            i0 = self.i0
            v0n = self.gram[i0] + self.phi_t[i0] @ v0 @ self.phi_t[i0].T if i0 is not None else v0
            forms.append((v0n, s))
        return forms


_MODELS: dict[int, tuple[EnvModel, _Model]] = {}


def _model_of(table: GainTable) -> _Model:
    em = EnvModel.for_table(table)
    hit = _MODELS.get(id(em))
    if hit is not None and hit[0] is em:
        return hit[1]
    if len(_MODELS) >= 8:
        _MODELS.pop(next(iter(_MODELS)))
    m = _Model(table)
    _MODELS[id(em)] = (em, m)
    return m


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def _common_lower(model: _Model, s_next, l_next, k_next, d, lin, const, disturbed: bool):
    """One backward step of the state-cost lower bound: ``(S, l, k)`` below every topology's form.

    Every topology's state-cost form over one period followed by the next bound
    ``(s_next, l_next, k_next)`` is ``(S_σ, l_σ, k_σ)`` on ``[1; ξ]``. The bound's
    quadratic part is ``λ R`` with ``R`` the parallel sum ``(Σ S_σ⁻¹)⁻¹`` (``⪯`` every
    ``S_σ``) and ``λ`` the largest scale that keeps ``λ R ⪯ S_σ`` for all ``σ``
    (``(1 - θ) λ`` when disturbed, so that a common linear part ``l̄`` and the constant
    ``k = min_σ k_σ - (l_σ - l̄)ᵀ(S_σ - λR)⁻¹(l_σ - l̄)`` complete it by a Schur complement).
    Every topology's homogeneous form minus the bound is then checked by its least
    eigenvalue and the bound shifted down by any deficit (round-off).
    """
    pt = model.phi_t  # (K, n, n), Φᵀ
    phi = np.swapaxes(pt, 1, 2)
    s = _sym(model.gram + pt @ s_next @ phi)  # G + Φᵀ S' Φ
    if disturbed:
        sd = np.einsum("ij,kj->ki", s_next, d) + l_next  # S' d + l'
        lv = lin + np.einsum("kij,kj->ki", pt, sd)  # l + Φᵀ(S' d + l')
        kv = const + np.einsum("ki,ij,kj->k", d, s_next, d) + 2.0 * d @ l_next + k_next
    n = model.n
    inv = np.linalg.inv(s)
    ref = _sym(np.linalg.inv(_sym(inv.sum(axis=0))))
    chol = np.linalg.cholesky(ref)
    ci = np.linalg.inv(chol)
    lam = float(np.linalg.eigvalsh(_sym(ci @ s @ ci.T))[:, 0].min())
    lam = max(lam, 0.0)
    if not disturbed:
        low = lam * ref
        gap = np.linalg.eigvalsh(s - low)[:, 0].min()
        shift = max(0.0, -gap) + ROUNDOFF * 1e-3 * float(np.abs(s).max())
        return _sym(low - shift * np.eye(n)), np.zeros(n), 0.0
    low = (1.0 - _THETA) * lam * ref
    dinv = np.linalg.inv(_sym(s - low))  # (K, n, n), S_σ - λR ≻ 0
    lbar = np.linalg.solve(dinv.sum(axis=0), np.einsum("kij,kj->i", dinv, lv))
    dl = lv - lbar
    k_low = float((kv - np.einsum("ki,kij,kj->k", dl, dinv, dl)).min())
    # check [[k_σ - k, (l_σ - l̄)ᵀ], [l_σ - l̄, S_σ - S]] ⪰ 0 for every σ, shift by any deficit
    h = np.empty((model.K, n + 1, n + 1))
    h[:, 0, 0] = kv - k_low
    h[:, 0, 1:] = dl
    h[:, 1:, 0] = dl
    h[:, 1:, 1:] = s - low
    gap = float(np.linalg.eigvalsh(h)[:, 0].min())
    shift = max(0.0, -gap) + ROUNDOFF * 1e-3 * float(np.abs(h).max())
    return _sym(low - shift * np.eye(n)), lbar, k_low - shift


class _Episode:
    """Per episode: the period maps' disturbance terms and the tail bounds of every period."""

    def __init__(self, model: _Model, periods: int, dist: Disturbance | None) -> None:
        self.H = H = periods
        n = model.n
        self.disturbed = dist is not None
        self.touching: np.ndarray | None = None  # (C, H + 1, n + 1, n + 1): `_touching_chain`s
        if dist is None:
            forms = model.undisturbed_forms(H)
            # per period j: the tail of H - j periods
            self.v0 = [(forms[H - j][0], None, 0.0) for j in range(H + 1)]
            self.lb = [(forms[H - j][1], None, 0.0) for j in range(H + 1)]
            self.d = self.lin = self.const = None
            return
        self.d, self.lin, self.const = _disturbance_terms(model, dist, H)
        zero = np.zeros(n)
        v0 = [(np.zeros((n, n)), zero, 0.0)]
        lb = [(np.zeros((n, n)), zero, 0.0)]
        i0 = model.i0
        for j in range(H - 1, -1, -1):
            s_n, l_n, k_n = lb[-1]
            lb.append(_common_lower(model, s_n, l_n, k_n, self.d[j], self.lin[j], self.const[j], disturbed=True))
            if i0 is not None:
                s_n, l_n, k_n = v0[-1]
                pt, d = model.phi_t[i0], self.d[j, i0]
                sd = s_n @ d + l_n
                v0.append(
                    (
                        _sym(model.gram[i0] + pt @ s_n @ pt.T),
                        self.lin[j, i0] + pt @ sd,
                        float(self.const[j, i0] + d @ s_n @ d + 2.0 * d @ l_n + k_n),
                    )
                )
            else:
                v0.append(v0[-1])
        self.v0 = v0[::-1]
        self.lb = lb[::-1]


def _disturbance_terms(model: _Model, dist: Disturbance, H: int):
    """``d, l, k`` of every period and topology, ``(H, K, n)``, ``(H, K, n)``, ``(H, K)``.

    The zero-state response to the period's disturbance, step by step as
    `PlatoonCore` simulates it: ``z(s+1) = 𝔸 z(s) + [δ; 0; L v - δ]`` with
    ``δ = a_0 b0 + w``; ``l = Σ_s (𝔸^s)ᵀ W z(s)`` by the adjoint recursion.
    """
    cfg = model.config
    T = cfg.period_steps
    nx, nxu, n, K = cfg.n_x, cfg.n_x + cfg.n_u, model.n, model.K
    lead = np.asarray(dist.leader, dtype=float).reshape(H, T)
    proc = None if dist.process is None else np.asarray(dist.process, dtype=float).reshape(H, T, nx)
    meas = None if dist.measurement is None else np.asarray(dist.measurement, dtype=float).reshape(H, T, cfg.n_y)
    w = model.weights
    amat_t = np.swapaxes(model.amat, 1, 2)  # (K, n, n)
    gl_t = np.swapaxes(model.gain_l, 1, 2)  # (K, ny, nx)
    z = np.zeros((K, H, n))
    zs = np.empty((T, K, H, n))
    const = np.zeros((K, H))
    for s in range(T):
        zs[s] = z
        const += np.einsum("khi,i,khi->kh", z, w, z)
        nxt = z @ amat_t
        dd = lead[:, s, None] * model.b0[None, :]
        if proc is not None:
            dd = dd + proc[:, s]
        nxt[:, :, :nx] += dd[None]
        nxt[:, :, nxu:] -= dd[None]
        if meas is not None:
            nxt[:, :, nxu:] += meas[None, :, s] @ gl_t
        z = nxt
    lam = np.zeros((K, H, n))
    amat = model.amat
    for s in range(T - 1, -1, -1):
        lam = w * zs[s] + lam @ amat  # W z(s) + 𝔸ᵀ λ(s+1), rows
    return np.swapaxes(z, 0, 1).copy(), np.swapaxes(lam, 0, 1).copy(), const.T.copy()


def _period_maps(model: _Model, ep: _Episode, j: int) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous maps of period ``j`` on ``z = [1; ξ]``: ``z' = F_σ z``, cost ``zᵀ Q_σ z`` (with links)."""
    n, K = model.n, model.K
    q = np.zeros((K, n + 1, n + 1))
    f = np.zeros((K, n + 1, n + 1))
    q[:, 0, 0] = model.comm
    q[:, 1:, 1:] = model.gram
    f[:, 0, 0] = 1.0
    f[:, 1:, 1:] = np.swapaxes(model.phi_t, 1, 2)
    if ep.disturbed:
        q[:, 0, 0] += ep.const[j]
        q[:, 0, 1:] = q[:, 1:, 0] = ep.lin[j]
        f[:, 1:, 0] = ep.d[j]
    return q, f


def _touching_lower(forms: np.ndarray, z: np.ndarray, slack: float) -> np.ndarray:
    """One form ``P ⪯`` every ``forms[σ]`` (homogeneous, ``(K, m, m)``) that is tight at ``z`` up to ``slack``.

    With ``s`` the form least at ``z``, ``D_σ = M_σ - M_s`` (``zᵀD_σz >= 0``) and ``Π``
    the projection orthogonal to ``z``: ``P = M_s - δ zzᵀ/(zᵀz)² - ΠBΠ`` with
    ``δ = slack · zᵀM_sz`` and ``B = Σ_σ (ΠD_σz zᵀD_σΠ / (zᵀD_σz + δ) - ΠD_σΠ)_+``. In the
    basis ``(z, Π)`` the Schur complement of ``M_σ - P`` is then ``⪰ 0`` for every ``σ``,
    so ``P ⪯ M_σ``; ``P(z) = min_σ M_σ(z) - δ``. (Any quadratic lower bound of the
    forms is at most their minimum at ``z``, and an indefinite one can reach it.)
    Checked by eigenvalues afterwards and shifted down by any deficit (round-off).
    """
    vals = np.einsum("i,kij,j->k", z, forms, z)
    s = int(np.argmin(vals))
    zz = float(z @ z)
    delta = slack * max(float(vals[s]), 0.0) + 1e-12 * max(1.0, float(vals[s]))
    dm = forms - forms[s]
    dz = dm @ z  # (K, m)
    pdz = dz - np.outer(dz @ z, z) / zz  # Π D z
    pi = np.eye(z.size) - np.outer(z, z) / zz
    need = _sym(np.einsum("ki,kj->kij", pdz, pdz) / (dz @ z + delta)[:, None, None] - pi @ dm @ pi)
    w, v = np.linalg.eigh(need)
    b = np.einsum("kij,kj,klj->il", v, np.maximum(w, 0.0), v)
    low = _sym(forms[s] - delta * np.outer(z, z) / zz**2 - pi @ b @ pi)
    gap = float(np.linalg.eigvalsh(forms - low)[:, 0].min())
    shift = max(0.0, -gap) + ROUNDOFF * 1e-3 * float(np.abs(forms).max())
    return low - shift * np.eye(z.size)


def _homogeneous(form, n: int) -> np.ndarray:
    """A ``(S, l, k)`` form as the matrix of ``[1; ξ]``."""
    s, lin, k = form
    out = np.zeros((n + 1, n + 1))
    out[1:, 1:] = s
    out[0, 0] = k
    if lin is not None:
        out[0, 1:] = out[1:, 0] = lin
    return out


def _touching_chain(model: _Model, ep: _Episode, states: np.ndarray, slack: float) -> np.ndarray:
    """Lower bounds ``T_j`` on the whole cost to go (links included), each tight near ``states[j]``.

    Built backwards: ``T_H = 0``, ``T_j ⪯ Q_σ + F_σᵀ T_{j+1} F_σ`` for every topology
    (`_touching_lower` at ``[1; states[j]]``), so ``[1; ξ]ᵀT_j[1; ξ]`` bounds the cost to go of
    every tail schedule from every state, however far from ``states[j]`` (there it is loose).
    A chain of touching forms can compound their looseness away from their points; where
    ``T_j`` falls below the state-cost chain of `_Episode` at ``states[j]``, that chain (also a
    valid bound) takes its place. Shape ``(H + 1, n + 1, n + 1)``.
    """
    H, n = ep.H, model.n
    out = np.zeros((H + 1, n + 1, n + 1))
    for j in range(H - 1, -1, -1):
        q, f = _period_maps(model, ep, j)
        z = np.concatenate([[1.0], states[j]])
        out[j] = _touching_lower(_sym(q + np.swapaxes(f, 1, 2) @ out[j + 1] @ f), z, slack)
        fallback = _homogeneous(ep.lb[j], n)
        if z @ out[j] @ z < z @ fallback @ z:
            out[j] = fallback
    return out


def _form_value(form, x: np.ndarray) -> np.ndarray:
    s, lin, k = form
    v = np.einsum("bi,ij,bj->b", x, s, x)
    if lin is not None:
        v = v + 2.0 * (x @ lin) + k
    return v


# ------------------------------------------------------------------ search
def _split(lb: np.ndarray, best: float, shrink: float) -> tuple[np.ndarray, float]:
    """Nodes to keep (``lb · shrink < best``) and the least bound of those dropped without proof."""
    keep = lb * shrink < best
    drop = ~keep & (lb < best)
    return keep, (float(lb[drop].min()) if np.any(drop) else math.inf)


class _Search:
    """The level-by-level branch and bound of one episode (see the module docstring)."""

    def __init__(self, model, ep, xi0, rho0, budget, rule, r_tol_sign: float) -> None:
        self.m = model
        self.ep = ep
        self.xi0 = xi0
        self.rho0 = rho0
        self.budget = budget
        self.rule = rule
        self.sign = r_tol_sign  # -1: loose (a superset, for the bound); +1: strict (feasible for sure)
        cfg = model.config
        self.nx, self.nu = cfg.n_x, cfg.n_u
        self._r_cache: dict[tuple[bytes, float], np.ndarray] = {}
        self.r0 = None
        self.cap = None
        if budget is not None:
            r = self._r(xi0[None], np.array([rho0]))[0]
            self.r0 = float(r[model.i_full])
            if math.isinf(budget):
                self.cap = math.inf
            else:
                self.cap = budget * self.r0 + self.sign * -ROUNDOFF * max(self.r0, 1.0)

    def _r(self, x: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """``r`` of every topology at each state (kept per exact state: the widening passes meet
        the same nodes again)."""
        nx, nu = self.nx, self.nu
        out = np.empty((x.shape[0], self.m.K))
        cache = self._r_cache
        for i in range(x.shape[0]):
            xi = x[i]
            key = (xi.tobytes(), float(rho[i]))
            r = cache.get(key)
            if r is None:
                r = cache[key] = self.rule.costs(xi[:nx] + xi[nx + nu :], xi[nx : nx + nu], float(rho[i]))
            out[i] = r
        return out

    def tail_bound(self, j: int, x: np.ndarray):
        """``(bound, v0, link)`` of the cost to go from period ``j`` at states ``x``: ``v0`` the
        cost of ``Λ0`` to the end, ``link`` a bound on the tails with a link (None without ``Λ0``)."""
        m, ep = self.m, self.ep
        lp = np.maximum(_form_value(ep.lb[j], x), 0.0)
        if m.i0 is None:
            v0, link = None, None
            tb = lp + (ep.H - j) * m.c_min
        else:
            v0 = _form_value(ep.v0[j], x)
            link = m.c_link + lp
            tb = np.minimum(v0, link)
        if ep.touching is not None:
            forms = ep.touching[:, j]  # (C, n + 1, n + 1)
            t = np.einsum("ci,bi->bc", forms[:, 0, 1:], x)
            vals = forms[:, 0, 0][None] + 2.0 * t + np.einsum("bi,cij,bj->bc", x, forms[:, 1:, 1:], x)
            tb = np.maximum(tb, vals.max(axis=1))
        return tb, v0, link

    def allowed(self, x, rho, cur, spent):
        """``(allowed (B, K), spent after (B, K))`` at the nodes' decisions."""
        B, K = x.shape[0], self.m.K
        if self.budget is None:
            return np.ones((B, K), dtype=bool), np.broadcast_to(spent[:, None], (B, K))
        r = self._r(x, rho)
        r_now = r[np.arange(B), cur][:, None]
        tol = ROUNDOFF * np.maximum(np.abs(r_now), 1.0)
        ok, after = budget_allows_batch(r_now, r + self.sign * tol, spent[:, None], self.cap)
        stay = np.arange(K)[None, :] == cur[:, None]
        ok = ok | stay
        after = np.where(stay, spent[:, None], after)
        return ok, after

    def run(self, best: float, best_path: list[int] | None, rel_gap: float, max_frontier: int):
        m, ep = self.m, self.ep
        H, K, n = ep.H, m.K, m.n
        x = self.xi0[None].copy()
        g = np.zeros(1)
        rho = np.array([self.rho0])
        cur = np.array([m.i_full])
        spent = np.zeros(1)
        parents: list[np.ndarray] = [np.array([-1])]
        acts: list[np.ndarray] = [np.array([-1])]
        bound_lb = math.inf  # least bound of a node dropped without proof (inf: the search is exact)
        nodes = 0
        best_at: tuple[str, int, int] | None = None
        shrink = 1.0 + rel_gap
        tb, v0, link = self.tail_bound(0, x)
        for j in range(H):
            keep, dropped = _split(g + tb, best, shrink)
            bound_lb = min(bound_lb, dropped)
            idx = np.flatnonzero(keep)
            if idx.size == 0:
                break
            x, g, rho, cur, spent = x[idx], g[idx], rho[idx], cur[idx], spent[idx]
            v0 = None if v0 is None else v0[idx]
            link = None if link is None else link[idx]
            ok, after = self.allowed(x, rho, cur, spent)
            if m.i0 is not None:
                closed = ok[:, m.i0] & (v0 <= link)
                if np.any(closed):
                    vals = np.where(closed, g + v0, np.inf)
                    i = int(np.argmin(vals))
                    if vals[i] < best:
                        best, best_at = float(vals[i]), ("close", j, int(idx[i]))
                    open_ = ~closed
                    x, g, rho, cur, spent = x[open_], g[open_], rho[open_], cur[open_], spent[open_]
                    ok, after, idx = ok[open_], after[open_], idx[open_]
            nodes += x.shape[0]
            if x.shape[0] == 0:
                break
            # children, in chunks; each is pruned by its own bound before it is kept
            keep_parts = []
            for a in range(0, x.shape[0], max(1, _CHUNK_CHILDREN // K)):
                sl = slice(a, a + max(1, _CHUNK_CHILDREN // K))
                xs = x[sl]
                bsz = xs.shape[0]
                y = (xs @ m.phi_cat).reshape(bsz, K, n)
                q = np.einsum("bkj,bj->bk", (xs @ m.gram_cat).reshape(bsz, K, n), xs) + m.comm
                if ep.disturbed:
                    y += ep.d[j][None]
                    q += 2.0 * xs @ ep.lin[j].T + ep.const[j]
                gc = g[sl][:, None] + q
                bi, ki = np.nonzero(ok[sl])
                cx, cg = y[bi, ki], gc[bi, ki]
                if j + 1 == H:
                    ctb, cv0, clink = np.zeros(bi.size), None, None
                else:
                    ctb, cv0, clink = self.tail_bound(j + 1, cx)
                ck, dropped = _split(cg + ctb, best, shrink)
                bound_lb = min(bound_lb, dropped)
                sel = np.flatnonzero(ck)
                bi_s, ki_s = bi[sel], ki[sel]
                keep_parts.append(
                    (
                        cx[sel],
                        cg[sel],
                        m.rho_a[ki_s] * rho[sl][bi_s] + m.rho_b[ki_s],
                        ki_s,
                        after[sl][bi_s, ki_s],
                        a + bi_s,  # position among this level's open rows
                        ctb[sel],
                        None if cv0 is None else cv0[sel],
                        None if clink is None else clink[sel],
                    )
                )
            cols = list(zip(*keep_parts))
            x, g, rho, cur, spent, par = (np.concatenate(c) for c in cols[:6])
            tb = np.concatenate(cols[6])
            v0 = None if cols[7][0] is None else np.concatenate(cols[7])
            link = None if cols[8][0] is None else np.concatenate(cols[8])
            # parents index this level's open rows; map them to the level's kept rows
            parents.append(idx[par])
            acts.append(cur.copy())
            if x.shape[0] > max_frontier:
                order = np.argsort(g + tb, kind="stable")
                cut = order[max_frontier:]
                bound_lb = min(bound_lb, float((g + tb)[cut].min()))
                order = np.sort(order[:max_frontier])
                x, g, rho, cur, spent, tb = (a_[order] for a_ in (x, g, rho, cur, spent, tb))
                v0 = None if v0 is None else v0[order]
                link = None if link is None else link[order]
                parents[-1], acts[-1] = parents[-1][order], acts[-1][order]
            if j + 1 == H and x.shape[0]:
                i = int(np.argmin(g))
                if g[i] < best:
                    best, best_at = float(g[i]), ("leaf", H, i)
        path = best_path
        if best_at is not None:
            kind, j, i = best_at
            acts_rev = []
            lvl = j
            while lvl > 0:
                acts_rev.append(int(acts[lvl][i]))
                i = int(parents[lvl][i])
                lvl -= 1
            path = acts_rev[::-1]
            if kind == "close":
                path += [m.i0] * (H - j)
        return best, path, min(bound_lb, best), bound_lb == math.inf, nodes


# --------------------------------------------------------------- the model cost
def _model_cost(model: _Model, ep: _Episode, xi0: np.ndarray, path: list[int]) -> float:
    x = xi0.copy()
    total = 0.0
    for j, a in enumerate(path):
        total += float(x @ model.gram[a] @ x) + model.comm[a]
        y = model.phi_t[a].T @ x
        if ep.disturbed:
            total += float(2.0 * ep.lin[j, a] @ x + ep.const[j, a])
            y = y + ep.d[j, a]
        x = y
    return total


def _path_states(model: _Model, ep: _Episode, xi0: np.ndarray, path: list[int]) -> np.ndarray:
    """``ξ`` at the start of every period along ``path``, ``(H, n)``."""
    out = np.empty((len(path), model.n))
    x = xi0.copy()
    for j, a in enumerate(path):
        out[j] = x
        x = model.phi_t[a].T @ x + (ep.d[j, a] if ep.disturbed else 0.0)
    return out


def _lmi_path(model: _Model, ep: _Episode, xi0: np.ndarray, rho0: float, rule: SwitchingRule) -> list[int]:
    """The LMI switcher on the model's states (certified for every certificate: it never raises ``r``)."""
    nx, nu = model.config.n_x, model.config.n_u
    x, rho, cur = xi0.copy(), rho0, model.i_full
    path = []
    for j in range(ep.H):
        r = rule.costs(x[:nx] + x[nx + nu :], x[nx : nx + nu], rho)
        b = int(np.argmin(r))
        a = cur if r[cur] <= r[b] else b
        path.append(a)
        y = model.phi_t[a].T @ x
        x = y + ep.d[j, a] if ep.disturbed else y
        rho = model.rho_a[a] * rho + model.rho_b[a]
        cur = a
    return path


# ------------------------------------------------------------------ replay
def _check_inputs(table, x0, xhat0, horizon_steps, disturbance):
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
    return cfg, x, xh, periods, dist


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
    """
    sched = [int(s) for s in schedule]
    cfg, x, xh, periods, dist = _check_inputs(
        table, x0, xhat0, max(1, len(sched)) * table.config.period_steps, disturbance
    )
    opts = make_options(options, {})
    budget = certificate_budget(certificate)
    model = _model_of(table)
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
        res = core.advance_one(mask, _period_disturbance(dist, j, cfg.period_steps))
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
    )


# ------------------------------------------------------------------- entry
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
        seed, reset_options)``: it returns ``(x0, xhat0, disturbance)`` exactly as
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

    Returns
    -------
    ScheduleBound
        ``.schedule``, ``.cost`` (simulated through `PlatoonCore`, what
        ``Σ info["cost_total"]`` of the env gives), ``.lower_bound``, ``.gap`` and diagnostics.
        The bound holds for every schedule the certificate allows: for every non-anticipative
        policy on this episode (behind the shield for a certificate).
    """
    t_start = time.perf_counter()
    cfg, x, xh, periods, dist = _check_inputs(table, x0, xhat0, horizon_steps, disturbance)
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
    model = _model_of(table)
    ep = _Episode(model, periods, dist)
    rule = model.rule(opts.worst_case)
    probe = PlatoonCore(table, 1, horizon_steps=periods * cfg.period_steps)
    probe.reset(0, x, xh)  # the env's start: ξ = [x; 0; x̂ - x], ρ(0) = e(0)ᵀ𝐏e(0)
    xi0, rho0 = probe.xi[0].copy(), float(probe.rho[0])
    if beam_width is None:  # a certified node costs one evaluation of r per node (the slow part)
        beam_width = 4 * model.K if budget is None else 8
    if budget is None and not beam_width:
        beam_width = 1  # the free search needs an incumbent: a greedy dive by the bound

    def search(sign: float):
        s = _Search(model, ep, xi0, rho0, budget, rule, sign)
        if budget is None:  # free: the beam seeds the incumbent
            path, best, source = None, math.inf, "beam"
        else:  # the LMI switcher never raises r: certified for every budget
            path = _lmi_path(model, ep, xi0, rho0, rule)
            best = _model_cost(model, ep, xi0, path) * (1.0 + ROUNDOFF)  # the LMI path stays a candidate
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
                states = _path_states(model, ep, xi0, path)
                chain = _touching_chain(model, ep, states, _TOUCH_SLACK)[None]
                ep.touching = chain if ep.touching is None else np.concatenate([ep.touching, chain])

    best, path, lower, exact, nodes, source = search(-1.0)
    schedule = tuple(int(model.masks[a]) for a in path)
    rep = replay_schedule(table, x, xh, schedule, dist, certificate=certificate, options=opts, with_r=False)
    if budget is not None and not rep.keeps_certificate:
        # a near tie of r decided the other way in the env's arithmetic: search again, strictly
        _, p2, _, _, n2, source = search(+1.0)
        nodes += n2
        schedule = tuple(int(model.masks[a]) for a in p2)
        rep = replay_schedule(table, x, xh, schedule, dist, certificate=certificate, options=opts)
        if not rep.keeps_certificate:  # the LMI switcher on the env's own states keeps it by construction
            lmi = replay_schedule(table, x, xh, schedule, dist, options=opts, follow_lmi=True).lmi_schedule
            schedule = tuple(int(s) for s in lmi)
            rep = replay_schedule(table, x, xh, schedule, dist, certificate=certificate, options=opts)
            source = "lmi"
    lower = min(lower * (1.0 - ROUNDOFF), rep.total, opts.diverge_penalty)
    cost = rep.total
    gap = (cost - lower) / cost if cost > 0 else 0.0
    return ScheduleBound(
        schedule=schedule,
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
    its initial condition and disturbance come from `coalenv.episode.episode_realization`;
    ``kwargs`` go to `best_schedule`.
    """
    from .episode import horizon_steps_of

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
