"""One episode as quadratic forms: the per-table period maps, the episode's disturbance terms, and
the lower bounds on the cost to go that the search prunes with (derived in the package's docstring
and in ``docs/choices.md``, "Perfect-information bounds")."""

from __future__ import annotations

import math

import numpy as np

from ..core import Disturbance
from ..gains import GainTable
from ..links import certified_within
from ..simulation import EnvModel
from ..switching import SwitchingRule
from .results import ROUNDOFF

#: ``θ``: the share of the quadratic part a disturbed lower bound gives up to absorb its linear part.
_THETA = 0.05


class BoundsModel:
    """Per gain table: the period maps, Gramians, link costs, the topology applied within the links
    that are up, and the undisturbed bounds."""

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
        self.n_links = cfg.n_links
        index = np.full(1 << cfg.n_links, -1, dtype=np.int64)
        index[self.masks] = np.arange(K)
        within = certified_within(em.valid)
        self.within = np.where(within >= 0, index[np.maximum(within, 0)], -1)
        """Per link bitmask: the index (in `masks`) of the certified topology applied when only
        those links are up (`coalenv.links.certified_within`), -1 when there is none."""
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


_MODELS: dict[int, tuple[EnvModel, BoundsModel]] = {}


def model_of(table: GainTable) -> BoundsModel:
    em = EnvModel.for_table(table)
    hit = _MODELS.get(id(em))
    if hit is not None and hit[0] is em:
        return hit[1]
    if len(_MODELS) >= 8:
        _MODELS.pop(next(iter(_MODELS)))
    m = BoundsModel(table)
    _MODELS[id(em)] = (em, m)
    return m


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def _common_lower(model: BoundsModel, s_next, l_next, k_next, d, lin, const, disturbed: bool, sub=None):
    """One backward step of the state-cost lower bound: ``(S, l, k)`` below every topology's form
    (every topology in ``sub``, indices into ``model.masks``, when given: those the period can apply).

    Every topology's state-cost form over one period followed by the next bound
    ``(s_next, l_next, k_next)`` is ``(S_σ, l_σ, k_σ)`` on ``[1; ξ]``. The bound's
    quadratic part is ``λ R`` with ``R`` the parallel sum ``(Σ S_σ⁻¹)⁻¹`` (``⪯`` every
    ``S_σ``) and ``λ`` the largest scale that keeps ``λ R ⪯ S_σ`` for all ``σ``
    (``(1 - θ) λ`` when disturbed, so that a common linear part ``l̄`` and the constant
    ``k = min_σ k_σ - (l_σ - l̄)ᵀ(S_σ - λR)⁻¹(l_σ - l̄)`` complete it by a Schur complement).
    Every topology's homogeneous form minus the bound is then checked by its least
    eigenvalue and the bound shifted down by any deficit (round-off).
    """
    pt, gram = model.phi_t, model.gram  # (K, n, n): Φᵀ and G
    if sub is not None:
        pt, gram = pt[sub], gram[sub]
        if disturbed:
            d, lin, const = d[sub], lin[sub], const[sub]
    phi = np.swapaxes(pt, 1, 2)
    s = _sym(gram + pt @ s_next @ phi)  # G + Φᵀ S' Φ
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
    h = np.empty((pt.shape[0], n + 1, n + 1))
    h[:, 0, 0] = kv - k_low
    h[:, 0, 1:] = dl
    h[:, 1:, 0] = dl
    h[:, 1:, 1:] = s - low
    gap = float(np.linalg.eigvalsh(h)[:, 0].min())
    shift = max(0.0, -gap) + ROUNDOFF * 1e-3 * float(np.abs(h).max())
    return _sym(low - shift * np.eye(n)), lbar, k_low - shift


class Episode:
    """Per episode: the period maps' disturbance terms, what each request applies within the links
    that are up, and the tail bounds of every period.

    With ``links_up`` (one bitmask per period, None: every link up) a request ``k`` (an index into
    ``model.masks``) applies ``applied[j][k]`` in period ``j`` and is charged its own links; the
    topologies a period can apply are those whose links are all up (``through[j]``, a mask over the
    requests, and ``sub[j]``, their indices), and the lower bounds of the period are taken over
    those only. All three are None for a period whose links are all up (every request applies itself).
    """

    def __init__(
        self, model: BoundsModel, periods: int, dist: Disturbance | None, links_up: tuple[int, ...] | None = None
    ) -> None:
        self.H = H = periods
        n = model.n
        self.disturbed = dist is not None
        self.touching: np.ndarray | None = None  # (C, H + 1, n + 1, n + 1): `touching_chain`s
        every = (1 << model.n_links) - 1
        self.applied: list[np.ndarray | None] = [None] * H
        self.through: list[np.ndarray | None] = [None] * H
        self.sub: list[np.ndarray | None] = [None] * H
        for j, up in enumerate(links_up or ()):
            if up != every:
                self.applied[j] = model.within[model.masks & up]
                self.through[j] = (model.masks & ~up) == 0  # requests that apply themselves
                self.sub[j] = np.flatnonzero(self.through[j])
        self.lossy = any(a is not None for a in self.applied)
        if dist is None:
            forms = model.undisturbed_forms(H)
            # per period j: the tail of H - j periods
            self.v0 = [(forms[H - j][0], None, 0.0) for j in range(H + 1)]
            self.lb = [(forms[H - j][1], None, 0.0) for j in range(H + 1)]
            if self.lossy:  # the state-cost chain over the topologies each period can apply
                zero = np.zeros(n)
                lb = [self.lb[H]]
                for j in range(H - 1, -1, -1):
                    s, _, _ = _common_lower(model, lb[-1][0], zero, 0.0, None, None, None, False, self.sub[j])
                    lb.append((s, None, 0.0))
                self.lb = lb[::-1]
            self.d = self.lin = self.const = None
            return
        self.d, self.lin, self.const = _disturbance_terms(model, dist, H)
        zero = np.zeros(n)
        v0 = [(np.zeros((n, n)), zero, 0.0)]
        lb = [(np.zeros((n, n)), zero, 0.0)]
        i0 = model.i0
        for j in range(H - 1, -1, -1):
            s_n, l_n, k_n = lb[-1]
            lb.append(_common_lower(model, s_n, l_n, k_n, self.d[j], self.lin[j], self.const[j], True, self.sub[j]))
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

    def applies(self, j: int, k: int) -> int:
        """The topology (index into ``model.masks``) that request ``k`` applies in period ``j``."""
        a = self.applied[j]
        return k if a is None else int(a[k])


def _disturbance_terms(model: BoundsModel, dist: Disturbance, H: int):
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


def _period_maps(model: BoundsModel, ep: Episode, j: int) -> tuple[np.ndarray, np.ndarray]:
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


def touching_chain(model: BoundsModel, ep: Episode, states: np.ndarray, slack: float) -> np.ndarray:
    """Lower bounds ``T_j`` on the whole cost to go (links included), each tight near ``states[j]``.

    Built backwards: ``T_H = 0``, ``T_j ⪯ Q_σ + F_σᵀ T_{j+1} F_σ`` for every topology the period
    can apply (`_touching_lower` at ``[1; states[j]]``; a request whose links are partly down pays at
    least the links of the topology it applies), so ``[1; ξ]ᵀT_j[1; ξ]`` bounds the cost to go of
    every tail schedule from every state, however far from ``states[j]`` (there it is loose).
    A chain of touching forms can compound their looseness away from their points; where
    ``T_j`` falls below the state-cost chain of `Episode` at ``states[j]``, that chain (also a
    valid bound) takes its place. Shape ``(H + 1, n + 1, n + 1)``.
    """
    H, n = ep.H, model.n
    out = np.zeros((H + 1, n + 1, n + 1))
    for j in range(H - 1, -1, -1):
        q, f = _period_maps(model, ep, j)
        if ep.sub[j] is not None:
            q, f = q[ep.sub[j]], f[ep.sub[j]]
        z = np.concatenate([[1.0], states[j]])
        out[j] = _touching_lower(_sym(q + np.swapaxes(f, 1, 2) @ out[j + 1] @ f), z, slack)
        fallback = _homogeneous(ep.lb[j], n)
        if z @ out[j] @ z < z @ fallback @ z:
            out[j] = fallback
    return out


def form_value(form, x: np.ndarray) -> np.ndarray:
    s, lin, k = form
    v = np.einsum("bi,ij,bj->b", x, s, x)
    if lin is not None:
        v = v + 2.0 * (x @ lin) + k
    return v


# ------------------------------------------------------------ paths through the model
def model_cost(model: BoundsModel, ep: Episode, xi0: np.ndarray, path: list[int]) -> float:
    """The cost of the requests ``path`` (indices into ``model.masks``) in the model's arithmetic."""
    x = xi0.copy()
    total = 0.0
    for j, k in enumerate(path):
        a = ep.applies(j, k)
        total += float(x @ model.gram[a] @ x) + model.comm[k]
        y = model.phi_t[a].T @ x
        if ep.disturbed:
            total += float(2.0 * ep.lin[j, a] @ x + ep.const[j, a])
            y = y + ep.d[j, a]
        x = y
    return total


def path_states(model: BoundsModel, ep: Episode, xi0: np.ndarray, path: list[int]) -> np.ndarray:
    """``ξ`` at the start of every period along the requests ``path``, ``(H, n)``."""
    out = np.empty((len(path), model.n))
    x = xi0.copy()
    for j, k in enumerate(path):
        a = ep.applies(j, k)
        out[j] = x
        x = model.phi_t[a].T @ x + (ep.d[j, a] if ep.disturbed else 0.0)
    return out


def lmi_path(model: BoundsModel, ep: Episode, xi0: np.ndarray, rho0: float, rule: SwitchingRule) -> list[int]:
    """The LMI switcher's requests on the model's states (certified for every certificate: a request
    never has a larger ``r`` than the topology applied before it)."""
    nx, nu = model.config.n_x, model.config.n_u
    x, rho, cur = xi0.copy(), rho0, model.i_full
    path = []
    for j in range(ep.H):
        r = rule.costs(x[:nx] + x[nx + nu :], x[nx : nx + nu], rho)
        b = int(np.argmin(r))
        k = cur if r[cur] <= r[b] else b
        path.append(k)
        a = ep.applies(j, k)
        y = model.phi_t[a].T @ x
        x = y + ep.d[j, a] if ep.disturbed else y
        rho = model.rho_a[a] * rho + model.rho_b[a]
        cur = a
    return path


__all__ = [
    "BoundsModel",
    "Episode",
    "form_value",
    "lmi_path",
    "model_cost",
    "model_of",
    "path_states",
    "touching_chain",
]
