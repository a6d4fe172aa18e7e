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
`PeriodStack` builds the jumps of many topologies at once (the env's
model of a table, `coalenv.simulation.EnvModel`), with every car's own
Gramian from the same powers; docs/choices.md ("Building the env model")
says how and what it rounds differently.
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


POWERS_BYTES = 8 * 2**20
"""`PeriodStack.build` keeps the ``T`` powers of at most this many bytes of topologies at once."""


@dataclass(frozen=True)
class PeriodStack:
    """`PeriodJump` of ``M`` topologies at once, and optionally every car's own-cost Gramian.

    ``Phi`` has shape ``(M, n, n)``; ``gramians`` ``(M, 2 + N, n, n)`` holds ``Gx``, ``Ge`` and
    the car Gramians ``Gcar`` ``(M, N, n, n)`` (N = 0 when no owners were given), with
    ``Σ_{j<T} ξ_jᵀ diag(w_c) ξ_j = ξ_0ᵀ Gcar[:, c] ξ_0``, ``w_c`` the car weights on the
    variables car ``c`` owns.
    """

    Phi: np.ndarray
    gramians: np.ndarray

    @property
    def Gx(self) -> np.ndarray:
        return self.gramians[:, 0]

    @property
    def Ge(self) -> np.ndarray:
        return self.gramians[:, 1]

    @property
    def Gcar(self) -> np.ndarray:
        return self.gramians[:, 2:]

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

        The loop runs over the plant steps, one batched product ``𝔸^{j+1} = 𝔸 𝔸^j`` over the
        topologies each (at most `POWERS_BYTES` of powers kept: a group of topologies, or blocks
        of the steps of one), so ``Phi`` is the product the single-topology loop makes.
        Every Gramian is a sum of ``w Σ_j (𝔸^j)_Rᵀ (𝔸^j)_R`` over runs ``R`` of rows of ξ that
        carry the same weights (in ``wx``, ``we`` and, with owners, ``car_weights`` and the
        owner): one symmetric product of the run's rows of all the powers stacked,
        ``(T |R|, n)``, serves ``Gx``, ``Ge`` and its car's Gramian alike.
        """
        amat = np.asarray(amat, dtype=float)
        M, n, _ = amat.shape
        n_cars = 0 if owner is None else n_cars
        phi = np.empty((M, n, n))
        gramians = np.zeros((M, 2 + n_cars, n, n))
        if steps == 0 or M == 0:
            phi[:] = np.eye(n)
            return cls(Phi=phi, gramians=gramians)
        groups, weights = _weight_groups(wx, we, car_weights, owner, n_cars)
        per_step = n * n * 8  # bytes of one power
        chunk = max(1, min(M, POWERS_BYTES // (steps * per_step)))  # topologies at once
        block = max(1, min(steps, POWERS_BYTES // (chunk * per_step)))  # and their powers kept at once
        # the powers with the row outermost: row r of 𝔸^j is powers[:, r, j], so that the rows R
        # of a block of powers are one matrix (|R| block, n) and 𝔸^j one of row stride block n
        powers = np.empty((chunk, n, block, n))
        sym = np.empty((chunk, len(groups), n, n))  # Σ_j (𝔸^j)_Rᵀ (𝔸^j)_R of every group R
        part = np.empty((chunk, n, n))
        for start in range(0, M, chunk):
            stop = min(M, start + chunk)
            c = stop - start
            a, p = amat[start:stop], powers[:c]
            p[:, :, 0] = np.eye(n)
            for b0 in range(0, steps, block):
                b = min(block, steps - b0)
                for j in range(1, b):
                    np.matmul(a, p[:, :, j - 1], out=p[:, :, j])
                for i, rows in enumerate(groups):
                    y = p[:, rows, :b].reshape(c, -1, n)  # (c, |R| b, n)
                    # symmetric: y's own product; the first block's written, the later ones added
                    np.matmul(y.transpose(0, 2, 1), y, out=sym[:c, i] if b0 == 0 else part[:c])
                    if b0:
                        sym[:c, i] += part[:c]
                last = b0 + b == steps  # the next block's first power, or 𝔸^T
                np.matmul(a, p[:, :, b - 1], out=phi[start:stop] if last else p[:, :, 0])
            # every Gramian as its weighted sum of the groups' products, made symmetric again
            # (the product rounds the two triangles apart)
            g = gramians[start:stop]
            np.matmul(weights, sym[:c].reshape(c, len(groups), n * n), out=g.reshape(c, -1, n * n))
            g[:] = 0.5 * (g + g.transpose(0, 1, 3, 2))
        return cls(Phi=phi, gramians=gramians)


def _weight_groups(wx, we, car_weights, owner, n_cars: int) -> tuple[list[slice], np.ndarray]:
    """The runs of rows of ξ that share their weights and owner, and each Gramian's weight on each.

    Returns ``(groups, weights)``: every group a slice of consecutive rows with equal ``wx``,
    ``we``, car weight and owner, rows of zero weight left out; ``weights`` of shape
    ``(2 + N, groups)`` holds the ``wx``, ``we`` and car weights (row ``2 + c`` for car ``c``;
    N = 0 without owners) of each group. The groups do not depend on which Gramians are asked
    for, so a car's Gramian comes out the same with or without ``wx`` and ``we`` (N >= 2).
    """
    n = len(wx)
    cw = np.zeros(n) if car_weights is None else np.asarray(car_weights, dtype=float)
    own = np.full(n, -1) if owner is None else np.asarray(owner)
    runs: list[tuple[tuple[float, float, float, int], int, int]] = []  # (key, first row, stop)
    for r in range(n):
        key = (float(wx[r]), float(we[r]), float(cw[r]) if own[r] >= 0 else 0.0, int(own[r]))
        if key[:3] == (0.0, 0.0, 0.0):
            continue
        if runs and runs[-1][0] == key and runs[-1][2] == r:
            runs[-1] = (key, runs[-1][1], r + 1)
        else:
            runs.append((key, r, r + 1))
    weights = np.zeros((2 + n_cars, len(runs)))
    for i, ((w_x, w_e, w_car, car), _, _) in enumerate(runs):
        weights[0, i], weights[1, i] = w_x, w_e
        if car >= 0:
            weights[2 + car, i] = w_car
    return [slice(first, stop) for _, first, stop in runs], weights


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
