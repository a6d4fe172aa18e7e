"""The platoon plant (paper section 6): continuous model, exact ZOH, ownership.

Car i (1..N) has state ``x_i = [Δd_i, Δv_i, a_i]``, input ``u_i`` and output
``y_i = [Δd_i, Δv_i]``; stacked vectors are ordered car by car, so
``x`` has shape ``(3N,)``, ``u`` ``(N,)`` and ``y`` ``(2N,)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.linalg import expm

from .config import PlatoonConfig


def continuous_matrices(config: PlatoonConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(Ac, Bc)`` of ``dx/dt = Ac x + Bc u``; shapes ``(3N, 3N)`` and ``(3N, N)``.

    ``dΔd_i/dt = Δv_i - h a_i``, ``dΔv_i/dt = a_{i-1} - a_i``,
    ``da_i/dt = (u_i - a_i)/τ_i``, with ``a_0 = 0`` for the leader.
    """
    n = config.n_cars
    h = config.headway
    ac = np.zeros((3 * n, 3 * n))
    bc = np.zeros((3 * n, n))
    for i in range(n):
        d, v, a = 3 * i, 3 * i + 1, 3 * i + 2
        tau = config.tau[i]  # type: ignore[index]
        ac[d, v] = 1.0
        ac[d, a] = -h
        ac[v, a] = -1.0
        if i > 0:
            ac[v, 3 * (i - 1) + 2] = 1.0
        ac[a, a] = -1.0 / tau
        bc[a, i] = 1.0 / tau
    return ac, bc


def discretize_zoh(ac: np.ndarray, bc: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order hold: the matrix exponential of ``[[Ac, Bc], [0, 0]] Ts``."""
    nx, nu = bc.shape
    m = np.zeros((nx + nu, nx + nu))
    m[:nx, :nx] = ac
    m[:nx, nx:] = bc
    em = expm(m * ts)
    return em[:nx, :nx].copy(), em[:nx, nx:].copy()


@dataclass(frozen=True)
class Plant:
    """Discrete plant ``x+ = A x + B u``, ``y = C x`` with variable ownership.

    ``state_owner[j]`` is the 0-based car that owns state j (likewise for
    inputs and outputs).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    state_owner: np.ndarray
    input_owner: np.ndarray
    output_owner: np.ndarray

    @property
    def n_x(self) -> int:
        return self.A.shape[0]

    @property
    def n_u(self) -> int:
        return self.B.shape[1]


def output_matrix(n_cars: int) -> np.ndarray:
    """Block-diagonal ``C`` of shape ``(2N, 3N)``: each car measures Δd_i and Δv_i."""
    c = np.zeros((2 * n_cars, 3 * n_cars))
    for i in range(n_cars):
        c[2 * i, 3 * i] = 1.0
        c[2 * i + 1, 3 * i + 1] = 1.0
    return c


@lru_cache(maxsize=64)
def _plant_cached(config: PlatoonConfig) -> Plant:
    ac, bc = continuous_matrices(config)
    a, b = discretize_zoh(ac, bc, config.ts)
    n = config.n_cars
    p = Plant(
        A=a,
        B=b,
        C=output_matrix(n),
        state_owner=np.repeat(np.arange(n), 3),
        input_owner=np.arange(n),
        output_owner=np.repeat(np.arange(n), 2),
    )
    for arr in (p.A, p.B, p.C, p.state_owner, p.input_owner, p.output_owner):
        arr.setflags(write=False)
    return p


def plant(config: PlatoonConfig) -> Plant:
    """The discrete plant of ``config`` (cached; arrays are read-only)."""
    return _plant_cached(config)


def observer_matrix(config: PlatoonConfig) -> np.ndarray:
    """The common observer matrix 𝐏 = blkdiag(block, ..., block), shape ``(3N, 3N)``."""
    blk = np.array(config.observer_p_block)
    return np.kron(np.eye(config.n_cars), blk)
