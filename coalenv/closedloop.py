"""The exact output-feedback loop: plant, coalitional observer, dynamic controller.

With ``e = x̂ - x`` and ``ξ = [x; u; e]`` (shape ``(7N,)``) one plant step of
topology Λ is ``ξ(k+1) = 𝔸_Λ ξ(k)`` where

    𝔸_Λ = [[A,        B,        0          ],
           [K_x,      K_u,      K_x        ],
           [A_Λ - A,  B_Λ - B,  A_Λ - L_Λ C]]

with the minus sign of the paper's observer LMI ``𝐏A_Λ - 𝐘C`` (its
eq. (ControlledSys) prints ``A_Λ + L_Λ C``).  The stage cost is
``ℓ = xᵀQ_x x + uᵀR u + eᵀQ_e e``; ``J_x`` is its first two terms and
``J_e`` the last.  Two paths are offered: `simulate_steps` runs the
observer and controller step by step as the cars would, and
`PeriodJump` jumps a whole switching period in closed form with the
precomputed ``𝔸^T`` and cost Gramians.  Tests check that they agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import PlatoonConfig
from .model import Plant


def masked_plant(plant: Plant, m_a: np.ndarray, m_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A_Λ, B_Λ)``: ``A`` and ``B`` with entries outside ``M_Λ`` set to zero."""
    return np.where(m_a, plant.A, 0.0), np.where(m_b, plant.B, 0.0)


def closed_loop_matrix(
    plant: Plant,
    a_lam: np.ndarray,
    b_lam: np.ndarray,
    kx: np.ndarray,
    ku: np.ndarray,
    gain_l: np.ndarray,
) -> np.ndarray:
    """``𝔸_Λ`` of shape ``(7N, 7N)`` acting on ``ξ = [x; u; e]``."""
    a, b, c = plant.A, plant.B, plant.C
    nx, nu = b.shape
    zxu = np.zeros((nx, nx))
    return np.block(
        [
            [a, b, zxu],
            [kx, ku, kx],
            [a_lam - a, b_lam - b, a_lam - gain_l @ c],
        ]
    )


def cost_weights(config: PlatoonConfig) -> tuple[np.ndarray, np.ndarray]:
    """Diagonals of the ``J_x`` and ``J_e`` weights on ``ξ``, each of shape ``(7N,)``."""
    nx, nu = config.n_x, config.n_u
    wx = np.concatenate([np.full(nx, config.q_x), np.full(nu, config.r), np.zeros(nx)])
    we = np.concatenate([np.zeros(nx + nu), np.full(nx, config.q_e)])
    return wx, we


@dataclass(frozen=True)
class PeriodJump:
    """Closed-form jump over ``T`` plant steps of one topology.

    ``Phi = 𝔸^T``; ``Gx`` and ``Ge`` are the Gramians with
    ``Σ_{j<T} ξ_jᵀ diag(wx) ξ_j = ξ_0ᵀ Gx ξ_0`` (likewise ``Ge``).
    """

    Phi: np.ndarray
    Gx: np.ndarray
    Ge: np.ndarray

    @classmethod
    def build(cls, amat: np.ndarray, steps: int, wx: np.ndarray, we: np.ndarray) -> PeriodJump:
        n = amat.shape[0]
        gx = np.zeros((n, n))
        ge = np.zeros((n, n))
        m = np.eye(n)
        for _ in range(steps):
            gx += m.T @ (wx[:, None] * m)
            ge += m.T @ (we[:, None] * m)
            m = amat @ m
        gx = 0.5 * (gx + gx.T)
        ge = 0.5 * (ge + ge.T)
        return cls(Phi=m, Gx=gx, Ge=ge)

    def step(self, xi: np.ndarray) -> tuple[np.ndarray, float, float]:
        """``(ξ_T, J_x, J_e)`` over the period starting at ``ξ``."""
        return self.Phi @ xi, float(xi @ self.Gx @ xi), float(xi @ self.Ge @ xi)


def period_jumps(table) -> dict[int, PeriodJump]:
    """`PeriodJump` of every certified topology of a `GainTable` (T = ``period_steps``)."""
    from .model import plant
    from .topology import masks as topology_masks

    cfg = table.config
    p = plant(cfg)
    wx, we = cost_weights(cfg)
    out = {}
    for mask, g in table.items():
        mk = topology_masks(mask, cfg)
        a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
        amat = closed_loop_matrix(p, a_lam, b_lam, g.Kx, g.Ku, g.L)
        out[mask] = PeriodJump.build(amat, cfg.period_steps, wx, we)
    return out


def simulate_steps(
    plant: Plant,
    a_lam: np.ndarray,
    b_lam: np.ndarray,
    kx: np.ndarray,
    ku: np.ndarray,
    gain_l: np.ndarray,
    x: np.ndarray,
    u: np.ndarray,
    xhat: np.ndarray,
    steps: int,
    wx: np.ndarray,
    we: np.ndarray,
    record: bool = False,
) -> dict[str, np.ndarray | float]:
    """Run the loop step by step as the cars do: measure, estimate, actuate.

    Returns the final ``x, u, xhat``, the summed ``J_x`` and ``J_e`` over
    the ``steps`` stage costs ``k = 0..steps-1`` and, with ``record``, the
    trajectories ``X (steps, 3N)``, ``U (steps, N)``, ``E (steps, 3N)`` of
    those stages.
    """
    a, b, c = plant.A, plant.B, plant.C
    nx = a.shape[0]
    qx, r = wx[:nx], wx[nx : nx + b.shape[1]]
    qe = we[nx + b.shape[1] :]
    jx = 0.0
    je = 0.0
    rec_x, rec_u, rec_e = [], [], []
    x = np.array(x, dtype=float)
    u = np.array(u, dtype=float)
    xhat = np.array(xhat, dtype=float)
    for _ in range(steps):
        e = xhat - x
        jx += float(x @ (qx * x) + u @ (r * u))
        je += float(e @ (qe * e))
        if record:
            rec_x.append(x)
            rec_u.append(u)
            rec_e.append(e)
        y = c @ x
        u_next = kx @ xhat + ku @ u
        xhat_next = a_lam @ xhat + b_lam @ u + gain_l @ (y - c @ xhat)
        x = a @ x + b @ u
        u, xhat = u_next, xhat_next
    out: dict[str, np.ndarray | float] = {"x": x, "u": u, "xhat": xhat, "J_x": jx, "J_e": je}
    if record:
        out["X"] = np.array(rec_x).reshape(steps, nx)
        out["U"] = np.array(rec_u).reshape(steps, b.shape[1])
        out["E"] = np.array(rec_e).reshape(steps, nx)
    return out


def rho_after(rho: float, beta: float, sigma: float, steps: int) -> float:
    """``ρ`` after ``steps`` updates ``ρ ← β ρ + σ`` (the ellipsoid bound on ``e``)."""
    for _ in range(steps):
        rho = beta * rho + sigma
    return rho
