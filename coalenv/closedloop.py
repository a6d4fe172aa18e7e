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
    return closed_loop_matrices(plant, a_lam[None], b_lam[None], kx[None], ku[None], gain_l[None])[0]


def closed_loop_matrices(
    plant: Plant,
    a_lam: np.ndarray,
    b_lam: np.ndarray,
    kx: np.ndarray,
    ku: np.ndarray,
    gain_l: np.ndarray,
) -> np.ndarray:
    """`closed_loop_matrix` of ``M`` topologies at once: every argument but ``plant`` has a
    leading axis of length ``M``; returns ``(M, 7N, 7N)``."""
    a, b, c = plant.A, plant.B, plant.C
    nx, nu = b.shape
    x, u, e = slice(0, nx), slice(nx, nx + nu), slice(nx + nu, 2 * nx + nu)
    out = np.zeros((len(kx), 2 * nx + nu, 2 * nx + nu))
    out[:, x, x] = a
    out[:, x, u] = b
    out[:, u, x] = kx
    out[:, u, u] = ku
    out[:, u, e] = kx
    out[:, e, x] = a_lam - a
    out[:, e, u] = b_lam - b
    out[:, e, e] = a_lam - gain_l @ c
    return out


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
        s = PeriodStack.build(np.asarray(amat, dtype=float)[None], steps, wx, we)
        return cls(Phi=s.Phi[0], Gx=s.Gx[0], Ge=s.Ge[0])

    def step(self, xi: np.ndarray) -> tuple[np.ndarray, float, float]:
        """``(ξ_T, J_x, J_e)`` over the period starting at ``ξ``."""
        return self.Phi @ xi, float(xi @ self.Gx @ xi), float(xi @ self.Ge @ xi)


POWERS_BYTES = 32 * 2**20
"""`PeriodStack.build` keeps the ``T`` powers of at most this many bytes of topologies at once."""


@dataclass(frozen=True)
class PeriodStack:
    """`PeriodJump` of ``M`` topologies at once, and optionally every car's own-cost Gramian.

    ``Phi``, ``Gx``, ``Ge`` have shape ``(M, n, n)``; ``Gcar`` is ``(M, N, n, n)`` with
    ``Σ_{j<T} ξ_jᵀ diag(w_c) ξ_j = ξ_0ᵀ Gcar[:, c] ξ_0``, ``w_c`` the car weights on the
    variables car ``c`` owns, or None when no owners were given.
    """

    Phi: np.ndarray
    Gx: np.ndarray
    Ge: np.ndarray
    Gcar: np.ndarray | None

    @classmethod
    def build(
        cls,
        amat: np.ndarray,
        steps: int,
        wx: np.ndarray,
        we: np.ndarray,
        car_weights: np.ndarray | None = None,
        owner: np.ndarray | None = None,
        n_cars: int = 0,
    ) -> PeriodStack:
        """One pass over the powers ``𝔸^j`` (``j < steps``) of the stack ``amat`` ``(M, n, n)``.

        The loop runs over the plant steps, each a batched product over the topologies
        (in groups of `POWERS_BYTES` of powers when the car Gramians need them all kept).
        Every product is the one the single-topology loop makes, in the same order:
        ``Gx += (𝔸^j)ᵀ diag(wx) 𝔸^j`` step by step over the rows ``wx`` weighs (a row of
        zero weight adds only exact zeros), and each car's Gramian as one product
        ``Yᵀ diag(w) Y`` of its rows of all the powers stacked, ``Y`` of shape ``(T |rows|, n)``.
        """
        amat = np.asarray(amat, dtype=float)
        M, n, _ = amat.shape
        phi = np.empty((M, n, n))
        gram = [np.zeros((M, n, n)), np.zeros((M, n, n))]
        gcar = None if owner is None else np.empty((M, n_cars, n, n))
        if steps == 0 or M == 0:
            phi[:] = np.eye(n)
            if gcar is not None:
                gcar[:] = 0.0
            return cls(Phi=phi, Gx=gram[0], Ge=gram[1], Gcar=gcar)
        keep = steps if gcar is not None else min(steps, 2)  # all the powers for the car Gramians, else two
        chunk = max(1, min(M, POWERS_BYTES // (keep * n * n * 8)))
        powers = np.empty((chunk, keep, n, n))
        weighted = []  # (Gramian, its weights on the rows, those rows) of each nonzero weight
        for g, w in zip(gram, (wx, we)):
            nz = np.flatnonzero(w)
            if nz.size:
                rows = slice(int(nz[0]), int(nz[-1]) + 1)
                weighted.append((g, np.asarray(w[rows], dtype=float)[:, None], rows))
        wbuf = np.empty((chunk, n, n))
        prod = np.empty((chunk, n, n))
        for start in range(0, M, chunk):
            stop = min(M, start + chunk)
            c = stop - start
            a, p = amat[start:stop], powers[:c]
            p[:, 0] = np.eye(n)
            for j in range(steps):
                cur = p[:, j % keep]
                for g, w, rows in weighted:
                    part = cur[:, rows]
                    wp = np.multiply(w, part, out=wbuf[:c, : part.shape[1]])
                    g[start:stop] += np.matmul(part.transpose(0, 2, 1), wp, out=prod[:c])
                np.matmul(a, cur, out=phi[start:stop] if j + 1 == steps else p[:, (j + 1) % keep])
            if gcar is not None:
                _car_gramians(p, steps, car_weights, owner, gcar[start:stop])
        for g in gram:
            g[:] = 0.5 * (g + g.transpose(0, 2, 1))
        return cls(Phi=phi, Gx=gram[0], Ge=gram[1], Gcar=gcar)


def _car_gramians(powers: np.ndarray, steps: int, weights: np.ndarray, owner: np.ndarray, out: np.ndarray) -> None:
    """``out[:, c] = Σ_{j<T} (𝔸^j)ᵀ diag(w_c) 𝔸^j`` from ``powers (M, T, n, n)``: each car reads
    only its own rows of the powers (the other rows carry zero weight)."""
    m, _, n, _ = powers.shape
    for car in range(out.shape[1]):
        rows = np.flatnonzero(owner == car)
        y = powers[:, :, rows, :].reshape(m, -1, n)  # (M, T |rows|, n)
        g = np.matmul(y.transpose(0, 2, 1), np.tile(weights[rows], steps)[:, None] * y)
        out[:, car] = 0.5 * (g + g.transpose(0, 2, 1))


def closed_loops(table) -> tuple[np.ndarray, np.ndarray]:
    """``(masks, 𝔸)`` of every certified topology of a `GainTable`: the masks in the table's
    order, ``(K,)``, and their closed-loop matrices, ``(K, 7N, 7N)``."""
    from .model import plant
    from .topology import coalition_labels, owners

    cfg = table.config
    p = plant(cfg)
    items = list(table.items())
    k, nx, nu, ny = len(items), cfg.n_x, cfg.n_u, cfg.n_y
    masks = np.array([mask for mask, _ in items], dtype=np.int64)
    labels = np.array([coalition_labels(int(mask), cfg) for mask in masks]).reshape(k, cfg.n_cars)
    o = owners(cfg)
    lx, lu = labels[:, o["x"]], labels[:, o["u"]]
    # every topology's structure masks of A and B, as `coalenv.topology.structure_mask` draws them
    a_lam, b_lam = masked_plant(p, lx[:, :, None] == lx[:, None, :], lx[:, :, None] == lu[:, None, :])

    def gains(name: str, shape: tuple[int, int]) -> np.ndarray:
        return np.array([getattr(g, name) for _, g in items], dtype=float).reshape(k, *shape)

    amat = closed_loop_matrices(p, a_lam, b_lam, gains("Kx", (nu, nx)), gains("Ku", (nu, nu)), gains("L", (nx, ny)))
    return masks, amat


def period_jumps(table) -> dict[int, PeriodJump]:
    """`PeriodJump` of every certified topology of a `GainTable` (T = ``period_steps``)."""
    cfg = table.config
    wx, we = cost_weights(cfg)
    masks, amat = closed_loops(table)
    s = PeriodStack.build(amat, cfg.period_steps, wx, we)
    return {int(mask): PeriodJump(Phi=s.Phi[i], Gx=s.Gx[i], Ge=s.Ge[i]) for i, mask in enumerate(masks)}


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
