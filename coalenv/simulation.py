"""Precomputed per-topology data and the batched period simulation behind the envs.

`EnvModel` holds, for every certified topology, the closed-loop matrix 𝔸,
its period power ``𝔸^T`` (transposed, for row-vector batches), the J_x / J_e
Gramians, the per-car Gramians for local rewards, the affine ``ρ`` update
over one period and the link cost.  `EnvModel.jump` moves one state a
period in closed form; `steps_weighted` (one env) and `steps_batch` (many)
move it step by step with the leader acceleration, process noise and
measurement noise drawn by the caller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .closedloop import PeriodJump, closed_loop_matrix, cost_weights, masked_plant
from .config import PlatoonConfig
from .gains import GainTable
from .model import continuous_matrices, plant
from .topology import coalitions, masks, n_links_on, n_topologies


def leader_input_column(config: PlatoonConfig) -> np.ndarray:
    """ZOH column ``b0`` of the leader acceleration ``a_0`` (it enters car 1's Δv), shape ``(3N,)``."""
    from scipy.linalg import expm

    ac, _ = continuous_matrices(config)
    nx = config.n_x
    b0c = np.zeros(nx)
    b0c[1] = 1.0  # dΔv_1/dt = a_0 - a_1
    m = np.zeros((nx + 1, nx + 1))
    m[:nx, :nx] = ac
    m[:nx, nx] = b0c
    return expm(m * config.ts)[:nx, nx].copy()


_MODELS: dict[tuple, EnvModel] = {}


@dataclass
class EnvModel:
    """Everything an env needs per topology; arrays indexed by link bitmask.

    Masks whose topology was dropped have ``valid[mask] = False``.
    """

    config: PlatoonConfig
    table: GainTable
    valid: np.ndarray  # (M,) bool
    amat: np.ndarray  # (M, nξ, nξ)
    phi_t: np.ndarray  # (M, nξ, nξ): (𝔸^T)ᵀ
    gram: np.ndarray  # (M, 2, nξ, nξ): [Gx, Ge]
    gram_car: np.ndarray  # (M, N, nξ, nξ): per-car stage-cost Gramians
    rho_a: np.ndarray  # (M,): ρ_T = rho_a ρ + rho_b
    rho_b: np.ndarray
    beta: np.ndarray
    sigma: np.ndarray
    link_cost_period: np.ndarray  # (M,): c |Λ| T
    n_on: np.ndarray  # (M,) links on
    bits: np.ndarray  # (M, L) link bits
    coalitions: list  # per mask: tuple of tuples
    gains_l: np.ndarray  # (M, nx, ny)
    b0: np.ndarray  # (nx,)
    stage_weights: np.ndarray  # (nξ,): diag of Q_Λ = diag(Q_x, R, Q_e)
    owner: np.ndarray  # (nξ,): the car (0-based) that owns each variable of ξ

    @classmethod
    def for_table(cls, table: GainTable) -> EnvModel:
        """`build`, cached per (gains, config): every env of a batch shares one model.

        The model is read-only after it is built, so sharing it is safe.
        """
        import hashlib

        h = hashlib.sha256()
        for mask, g in table.items():  # the gains themselves: a tampered table is another model
            h.update(mask.to_bytes(4, "little"))
            for arr in (g.Kx, g.Ku, g.L):
                h.update(np.ascontiguousarray(arr).tobytes())
            h.update(np.array([g.beta, g.sigma]).tobytes())
        key = (h.hexdigest(), table.config)
        model = _MODELS.get(key)
        if model is None:
            if len(_MODELS) >= 16:
                _MODELS.pop(next(iter(_MODELS)))
            model = _MODELS[key] = cls.build(table)
        return model

    @classmethod
    def build(cls, table: GainTable) -> EnvModel:
        cfg = table.config
        p = plant(cfg)
        m_all = n_topologies(cfg)
        nx, nu, ny, n = cfg.n_x, cfg.n_u, cfg.n_y, cfg.n_cars
        nxi = 2 * nx + nu
        wx, we = cost_weights(cfg)
        T = cfg.period_steps
        valid = np.zeros(m_all, dtype=bool)
        amat = np.zeros((m_all, nxi, nxi))
        phi_t = np.zeros((m_all, nxi, nxi))
        gram = np.zeros((m_all, 2, nxi, nxi))
        gram_car = np.zeros((m_all, n, nxi, nxi))
        rho_a = np.ones(m_all)
        rho_b = np.zeros(m_all)
        beta = np.ones(m_all)
        sigma = np.zeros(m_all)
        gains_l = np.zeros((m_all, nx, ny))
        owner = np.concatenate([np.repeat(np.arange(n), 3), np.arange(n), np.repeat(np.arange(n), 3)])
        w_all = wx + we
        for mask, g in table.items():
            mk = masks(mask, cfg)
            a_l, b_l = masked_plant(p, mk["A"], mk["B"])
            a = closed_loop_matrix(p, a_l, b_l, g.Kx, g.Ku, g.L)
            jump = PeriodJump.build(a, T, wx, we)
            valid[mask] = True
            amat[mask] = a
            phi_t[mask] = jump.Phi.T
            gram[mask, 0] = jump.Gx
            gram[mask, 1] = jump.Ge
            for car in range(n):
                wc = np.where(owner == car, w_all, 0.0)
                gram_car[mask, car] = PeriodJump.build(a, T, wc, np.zeros(nxi)).Gx
            r_a, r_b = 1.0, 0.0
            for _ in range(T):
                r_a, r_b = g.beta * r_a, g.beta * r_b + g.sigma
            rho_a[mask], rho_b[mask] = r_a, r_b
            beta[mask], sigma[mask] = g.beta, g.sigma
            gains_l[mask] = g.L
        n_on = np.array([n_links_on(m) for m in range(m_all)])
        bits = ((np.arange(m_all)[:, None] >> np.arange(cfg.n_links)) & 1).astype(np.float64)
        return cls(
            config=cfg,
            table=table,
            valid=valid,
            amat=amat,
            phi_t=phi_t,
            gram=gram,
            gram_car=gram_car,
            rho_a=rho_a,
            rho_b=rho_b,
            beta=beta,
            sigma=sigma,
            link_cost_period=cfg.link_cost * n_on * T,
            n_on=n_on,
            bits=bits,
            coalitions=[tuple(coalitions(m, cfg)) for m in range(m_all)],
            gains_l=gains_l,
            b0=leader_input_column(cfg),
            stage_weights=w_all,
            owner=owner,
        )

    @property
    def n_xi(self) -> int:
        return self.amat.shape[1]

    # -------------------------------------------------------------- one env
    def jump(self, xi: np.ndarray, mask: int) -> tuple[np.ndarray, float, float]:
        """Closed-form period of one env: ``(ξ_T, J_x, J_e)``."""
        g = self.gram[mask]
        gx = g @ xi  # (2, nξ)
        costs = gx @ xi
        return xi @ self.phi_t[mask], float(costs[0]), float(costs[1])

    def steps_weighted(
        self,
        xi: np.ndarray,
        mask: int,
        a0: np.ndarray,
        w: np.ndarray | None,
        v: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One period step by step with leader input ``a0 (T,)``, process noise ``w (T, nx)``
        and measurement noise ``v (T, ny)`` (None = off).

        Returns the final ``ξ`` and the stage cost summed per variable of ``ξ``
        (shape ``(nξ,)``: its parts give J_x, J_e and every car's own cost).
        """
        cfg = self.config
        nx, nu = cfg.n_x, cfg.n_u
        a = self.amat[mask]
        gl = self.gains_l[mask]
        wvec = self.stage_weights
        acc = np.zeros_like(xi)
        xi = xi.copy()
        for k in range(cfg.period_steps):
            acc += wvec * xi * xi
            nxt = a @ xi
            if a0[k] != 0.0:
                d = self.b0 * a0[k]
                nxt[:nx] += d
                nxt[nx + nu :] -= d
            if w is not None:
                nxt[:nx] += w[k]
                nxt[nx + nu :] -= w[k]
            if v is not None:
                nxt[nx + nu :] += gl @ v[k]  # x̂ gets L v; u reacts one step later
            xi = nxt
        return xi, acc

    # ------------------------------------------------------------- batches
    def steps_batch(
        self,
        xis: np.ndarray,
        masks_: np.ndarray,
        a0: np.ndarray,
        w: np.ndarray | None,
        v: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step-by-step period for a batch: ``a0 (K, T)``, ``w (K, T, nx)``, ``v (K, T, ny)``."""
        cfg = self.config
        nx, nu = cfg.n_x, cfg.n_u
        k_env = len(xis)
        xis = xis.copy()
        jx = np.zeros(k_env)
        je = np.zeros(k_env)
        groups = [(int(m), np.flatnonzero(masks_ == m)) for m in np.unique(masks_)]
        for k in range(cfg.period_steps):
            x = xis[:, :nx]
            u = xis[:, nx : nx + nu]
            e = xis[:, nx + nu :]
            jx += cfg.q_x * np.einsum("ki,ki->k", x, x) + cfg.r * np.einsum("ki,ki->k", u, u)
            je += cfg.q_e * np.einsum("ki,ki->k", e, e)
            nxt = np.empty_like(xis)
            for m, idx in groups:
                nxt[idx] = xis[idx] @ self.amat[m].T
                if v is not None:
                    nxt[idx, nx + nu :] += v[idx, k] @ self.gains_l[m].T
            d = a0[:, k, None] * self.b0[None, :]
            if w is not None:
                d = d + w[:, k]
            nxt[:, :nx] += d
            nxt[:, nx + nu :] -= d
            xis = nxt
        return xis, jx, je
