"""Precomputed per-topology data of the simulation core (`coalenv.core`).

`EnvModel` holds, for every certified topology, the closed-loop matrix 𝔸,
its period power ``𝔸^T`` (transposed, for row-vector batches), the J_x / J_e
Gramians, the per-car Gramians for local rewards, the affine ``ρ`` update
over one period, the link cost and every car's coalition.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .closedloop import PeriodStack, closed_loops, cost_weights
from .config import PlatoonConfig
from .gains import GainTable
from .model import continuous_matrices
from .topology import coalitions, n_links_on, n_topologies, owners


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
    labels: np.ndarray  # (M, N): every car's coalition, numbered 0.. by the coalition's first car
    gains_l: np.ndarray  # (M, nx, ny)
    b0: np.ndarray  # (nx,)
    stage_weights: np.ndarray  # (nξ,): diag of Q_Λ = diag(Q_x, R, Q_e)
    owner: np.ndarray  # (nξ,): the car (0-based) that owns each variable of ξ

    @classmethod
    def for_table(cls, table: GainTable) -> EnvModel:
        """`build`, cached per (gains, config): every env of a batch shares one model.

        The model is read-only after it is built, so sharing it is safe.
        """
        return _model_for(_TableKey(table))

    @classmethod
    def build(cls, table: GainTable) -> EnvModel:
        cfg = table.config
        m_all = n_topologies(cfg)
        nx, ny, n = cfg.n_x, cfg.n_y, cfg.n_cars
        wx, we = cost_weights(cfg)
        T = cfg.period_steps
        owner = owners(cfg)["xi"]  # the car of each entry of ξ = [x; u; e]
        w_all = wx + we
        # every certified topology at once: the loop runs over the period's plant steps
        mk, a = closed_loops(table)
        s = PeriodStack.build(a, T, wx, we, car_weights=w_all, owner=owner, n_cars=n)
        valid = np.zeros(m_all, dtype=bool)
        valid[mk] = True
        every = np.array_equal(mk, np.arange(m_all))

        def by_mask(x: np.ndarray, fill: float = 0.0) -> np.ndarray:  # per certified topology -> per mask
            if every:
                return x
            out = np.full((m_all, *x.shape[1:]), fill)
            out[mk] = x
            return out

        gains = [g for _, g in table.items()]
        amat = by_mask(a)
        phi_t = by_mask(np.ascontiguousarray(s.Phi.transpose(0, 2, 1)))
        gram = by_mask(s.gramians[:, :2])  # views of one array when every topology is certified
        gram_car = by_mask(s.Gcar)
        gains_l = by_mask(np.array([g.L for g in gains], dtype=float).reshape(len(gains), nx, ny))
        beta = by_mask(np.array([g.beta for g in gains], dtype=float), 1.0)
        sigma = by_mask(np.array([g.sigma for g in gains], dtype=float))
        # ρ_T = a ρ + b: a = β^T, b = rho_after(0) (the loop keeps the per-step rounding)
        rho_a = np.ones(m_all)
        rho_b = np.zeros(m_all)
        for _ in range(T):
            rho_a, rho_b = beta * rho_a, beta * rho_b + sigma
        n_on = np.array([n_links_on(m) for m in range(m_all)])
        groups = [tuple(coalitions(m, cfg)) for m in range(m_all)]
        labels = np.zeros((m_all, n), dtype=np.int64)
        for mask, coal in enumerate(groups):
            for c, members in enumerate(sorted(coal)):
                labels[mask, [car - 1 for car in members]] = c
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
            coalitions=groups,
            labels=labels,
            gains_l=gains_l,
            b0=leader_input_column(cfg),
            stage_weights=w_all,
            owner=owner,
        )

    @property
    def n_xi(self) -> int:
        return self.amat.shape[1]


class _TableKey:
    """A gain table as a cache key: equal for tables with the same gains and config."""

    __slots__ = ("table", "key")

    def __init__(self, table: GainTable) -> None:
        h = hashlib.sha256()
        for mask, g in table.items():  # the gains themselves: a tampered table is another model
            h.update(mask.to_bytes(4, "little"))
            for arr in (g.Kx, g.Ku, g.L):
                h.update(np.ascontiguousarray(arr).tobytes())
            h.update(np.array([g.beta, g.sigma]).tobytes())
        self.table = table
        self.key = (h.hexdigest(), table.config)

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _TableKey) and self.key == other.key


@lru_cache(maxsize=16)
def _model_for(key: _TableKey) -> EnvModel:
    return EnvModel.build(key.table)
