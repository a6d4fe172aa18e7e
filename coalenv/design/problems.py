"""The three LMI problems of one topology (paper section 5), built for Clarabel (`coalenv.lmi`).

1. **controller** (Theorem 1) over ``z = [x; u]``: ``W, Y ∈ M_Λ``,
   maximise ``trace(W)``; ``K = Y W⁻¹`` and ``𝒫 = W⁻¹``;
2. **observer** (Theorem 2) with the common block-diagonal ``𝐏``:
   ``𝐘 ∈ M_Λ``, ``β``, ``σ``, minimise ``σ + ε β`` over the vertices of
   ``V_o`` that matter; ``L = 𝐏⁻¹ 𝐘``;
3. **analysis** (eq. analysisLMI) over ``ξ = [x; u; e]``:
   ``𝔸ᵀ P 𝔸 - P ⪯ -(1 + margin) Q_Λ``, ``P ∈ M_Λ``, minimise ``trace(P)``.

The weights are divided by ``options.scale`` during the solves and the
certificates multiplied back: with a sampling time of 0.01 s, ``A ≈ I`` and
the certificates reach ~1e3, which Clarabel solves inaccurately unscaled
(docs/choices.md, "Solver and scaling").  Each builder returns the solver's
status with its solution, or with None where the status is not accepted;
`coalenv.design.verify` checks what they return.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from ..closedloop import closed_loop_matrix, masked_plant
from ..config import DesignOptions, PlatoonConfig
from ..lmi import Problem, stage_settings
from ..model import Plant, observer_matrix, plant
from ..topology import coalition_labels
from ..topology import masks as topology_masks

#: The controller LMI is solved once more with its margin times this when the
#: first solution fails the numpy check of Theorem 1.
CONTROLLER_RETRY_FACTOR = 10.0


def controller_matrices(p: Plant) -> tuple[np.ndarray, np.ndarray]:
    nx, nu = p.B.shape
    az = np.zeros((nx + nu, nx + nu))
    az[:nx, :nx] = p.A
    az[:nx, nx:] = p.B
    bz = np.zeros((nx + nu, nu))
    bz[nx:, :] = np.eye(nu)
    return az, bz


def q_diag(config: PlatoonConfig, with_e: bool) -> np.ndarray:
    parts = [np.full(config.n_x, config.q_x), np.full(config.n_u, config.r)]
    if with_e:
        parts.append(np.full(config.n_x, config.q_e))
    return np.concatenate(parts)


def omega_bounds(config: PlatoonConfig) -> np.ndarray:
    """Half-widths of the box V_o on ``ω = [x; u]``, shape ``(4N,)``."""
    return np.concatenate(
        [np.tile(np.array(config.omega_bound_state), config.n_cars), np.full(config.n_u, config.omega_bound_input)]
    )


def observer_vertices(config: PlatoonConfig, e_mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices of ``V_o`` that matter for ``E ω``, and ``E ω`` at each.

    Only the nonzero columns of ``E = [A_R, B_R]`` enter, and ``ω`` and
    ``-ω`` give congruent LMIs, so the first sign is fixed: ``2^(m-1)``
    vertices for ``m`` nonzero columns (one vertex ``ω = 0`` if ``E = 0``).
    Returns ``(omega (V, 4N), e_omega (V, 3N))``.
    """
    bounds = omega_bounds(config)
    cols = np.flatnonzero(np.any(e_mat != 0.0, axis=0))
    if cols.size == 0:
        omega = np.zeros((1, bounds.size))
    else:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=cols.size - 1)))
        signs = np.hstack([np.ones((signs.shape[0], 1)), signs]) if cols.size > 1 else np.ones((1, 1))
        omega = np.zeros((signs.shape[0], bounds.size))
        omega[:, cols] = signs * bounds[cols]
    return omega, omega @ e_mat.T


@dataclass(frozen=True)
class ObserverData:
    """What Theorem 2 needs for one topology: ``A_Λ``, ``E ω`` at each vertex, 𝐏."""

    mask: np.ndarray
    a_lam: np.ndarray
    e_omega: np.ndarray
    pbold: np.ndarray


def observer_data(config: PlatoonConfig, mask: int) -> ObserverData:
    p = plant(config)
    mk = topology_masks(mask, config)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    _, e_omega = observer_vertices(config, np.hstack([p.A - a_lam, p.B - b_lam]))
    return ObserverData(mk["L"], a_lam, e_omega, observer_matrix(config))


@dataclass(frozen=True)
class ObserverBlock:
    """One independent part of Theorem 2's LMI (see `observer_blocks`).

    ``rows`` index ``x`` (the block's states), ``outs`` index ``y``;
    ``a_lam``, ``pbold``, ``c`` and ``mask`` are restricted to them and
    ``e_omega (V, len(rows))`` holds ``E ω`` at the block's own vertices.
    """

    rows: np.ndarray
    outs: np.ndarray
    a_lam: np.ndarray
    c: np.ndarray
    pbold: np.ndarray
    mask: np.ndarray
    e_omega: np.ndarray

    @property
    def has_disturbance(self) -> bool:
        return bool(np.any(self.e_omega != 0.0))


def observer_blocks(config: PlatoonConfig, mask: int) -> list[ObserverBlock]:
    """Theorem 2's LMI split into independent blocks, exactly.

    ``𝐏`` is block diagonal per car and ``A_Λ``, ``L_Λ`` lie in ``M_Λ``, so
    the error dynamics are block diagonal by coalition; only ``E ω`` couples
    them through shared columns of ``E``.  Coalitions whose rows of ``E``
    share a nonzero column are merged; the remaining blocks see disjoint
    columns, so ``V_o`` is a product of per-block boxes and the LMI holds
    for all ``ω ∈ V_o`` with ``σ`` iff every block's LMI holds with some
    ``σ_c``, ``Σ σ_c ≤ σ``, for all of its own vertices.  For the platoon a
    car's ``a`` and ``u`` drive only the next car, so every block is one
    coalition with at most 2 columns: ``2^(m_c-1) ≤ 2`` vertices each
    instead of ``2^(m-1)`` for the joint LMI.
    """
    p = plant(config)
    mk = topology_masks(mask, config)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    e_mat = np.hstack([p.A - a_lam, p.B - b_lam])
    pbold = observer_matrix(config)
    lab = coalition_labels(mask, config)
    groups = sorted({int(v) for v in lab})
    parent = {g: g for g in groups}

    def find(g: int) -> int:
        while parent[g] != g:
            g = parent[g]
        return g

    owner_x = p.state_owner
    cols_of = {g: set(np.flatnonzero(np.any(e_mat[lab[owner_x] == g] != 0.0, axis=0)).tolist()) for g in groups}
    for i, gi in enumerate(groups):
        for gj in groups[i + 1 :]:
            if cols_of[gi] & cols_of[gj]:
                ri, rj = find(gi), find(gj)
                if ri != rj:
                    parent[max(ri, rj)] = min(ri, rj)
    root_of_car = np.array([find(int(g)) for g in lab])
    blocks = []
    for root in sorted(set(root_of_car.tolist())):
        cars = root_of_car == root
        rows = np.flatnonzero(cars[owner_x])
        outs = np.flatnonzero(cars[p.output_owner])
        sub = np.zeros_like(e_mat)
        sub[rows] = e_mat[rows]
        _, e_omega = observer_vertices(config, sub)
        blocks.append(
            ObserverBlock(
                rows=rows,
                outs=outs,
                a_lam=a_lam[np.ix_(rows, rows)],
                c=p.C[np.ix_(outs, rows)],
                pbold=pbold[np.ix_(rows, rows)],
                mask=mk["L"][np.ix_(rows, outs)],
                e_omega=e_omega[:, rows],
            )
        )
    return blocks


def design_controller(config: PlatoonConfig, mask: int, options: DesignOptions):
    """Theorem 1.  Returns ``(status, K (N, 4N), Pz (4N, 4N), time)``."""
    p = plant(config)
    mk = topology_masks(mask, config)
    az, bz = controller_matrices(p)
    nz = az.shape[0]
    qs = q_diag(config, with_e=False) / options.scale
    qh = np.diag(np.sqrt(qs))
    prob = Problem()
    w_var = prob.symmetric(mk["W"])
    y_var = prob.matrix(mk["Y"])
    w = w_var.expr()
    y = y_var.expr()
    acl = az @ w + bz @ y
    lmi = prob.block(
        [
            [w, acl.T, (qh @ w).T],
            [acl, w, None],
            [qh @ w, prob.zeros(nz, nz), np.eye(nz)],
        ]
    )
    prob.psd(lmi, margin=options.controller_margin)
    prob.minimize(-1.0 * w.trace())
    res = prob.solve(tol=options.tol, max_iter=options.max_iter, **stage_settings("controller"))
    if not res.ok:
        return res.status, None, None, res.time
    wv = w_var.value(res.x)
    yv = y_var.value(res.x)
    winv = np.linalg.inv(wv)
    k = yv @ winv
    pz = options.scale * 0.5 * (winv + winv.T)
    return res.status, k, pz, res.time


def design_observer(config: PlatoonConfig, mask: int, options: DesignOptions):
    """Theorem 2 with a common 𝐏.  Returns ``(status, L, beta, sigma, time)``.

    ``options.observer == "split"`` solves the exact block decomposition of
    `observer_blocks` (one LMI per block and vertex, shared ``β``,
    ``σ = Σ σ_c``); ``"joint"`` solves the paper's LMI at every vertex of
    the whole ``V_o`` (``2^(m-1)`` vertices).  Both have the same optimum.
    """
    if options.observer == "joint":
        od = observer_data(config, mask)
        blocks = [
            ObserverBlock(
                rows=np.arange(config.n_x),
                outs=np.arange(config.n_y),
                a_lam=od.a_lam,
                c=plant(config).C,
                pbold=od.pbold,
                mask=od.mask,
                e_omega=od.e_omega,
            )
        ]
    else:
        blocks = observer_blocks(config, mask)
    prob = Problem()
    y_vars = [prob.matrix(b.mask) for b in blocks]
    beta_v = prob.scalar()
    sigma_vs = [prob.scalar() if b.has_disturbance else None for b in blocks]
    beta = beta_v.expr()
    objective = options.epsilon * beta
    for b, y_var, s_var in zip(blocks, y_vars, sigma_vs):
        nb = b.rows.size
        top = prob.const(b.pbold @ b.a_lam) - y_var.expr() @ b.c
        pb_beta = beta.times(b.pbold)
        if s_var is None:
            prob.psd(prob.block([[pb_beta, top.T], [top, prob.const(b.pbold)]]), margin=options.observer_margin)
            continue
        sigma = s_var.expr()
        objective = objective + sigma
        for w in b.e_omega:
            col = prob.const((b.pbold @ w)[:, None])
            lmi = prob.block(
                [
                    [pb_beta, None, top.T],
                    [prob.zeros(1, nb), sigma, col.T],
                    [top, col, prob.const(b.pbold)],
                ]
            )
            prob.psd(lmi, margin=options.observer_margin)
    prob.nonneg(prob.const(1.0 - options.observer_margin) - beta)
    prob.minimize(objective)
    res = prob.solve(tol=options.tol, max_iter=options.max_iter, **stage_settings("observer"))
    if not res.ok:
        return res.status, None, np.nan, np.nan, res.time
    gain_l = np.zeros((config.n_x, config.n_y))
    for b, y_var in zip(blocks, y_vars):
        gain_l[np.ix_(b.rows, b.outs)] = np.linalg.solve(b.pbold, y_var.value(res.x))
    sigma_val = sum(float(s.value(res.x)[0, 0]) for s in sigma_vs if s is not None)
    return res.status, gain_l, float(beta_v.value(res.x)[0, 0]), sigma_val, res.time


def design_analysis(config: PlatoonConfig, mask: int, kx, ku, gain_l, options: DesignOptions):
    """Analysis LMI.  Returns ``(status, P (7N, 7N) unscaled, time)``.

    ``options.analysis``: ``"sdp"`` solves the LMI with ``P ∈ M_Λ``;
    ``"auto"`` does the same except where ``M_Λ`` puts no zero in ``P`` (one
    coalition), where the minimum-trace solution is exactly the solution of
    the discrete Lyapunov equation ``𝔸ᵀP𝔸 - P = -(1 + margin) Q_Λ`` (it is
    the least solution of the inequality in the PSD order); ``"lyapunov"``
    uses that equation for every topology, so ``P`` is no longer in
    ``M_Λ``: a bound at least as tight, without the structure.
    """
    from scipy.linalg import solve_discrete_lyapunov

    p = plant(config)
    mk = topology_masks(mask, config)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    amat = closed_loop_matrix(p, a_lam, b_lam, kx, ku, gain_l)
    q_full = q_diag(config, with_e=True)
    if options.analysis == "lyapunov" or (options.analysis == "auto" and bool(mk["P"].all())):
        t0 = time.perf_counter()
        pmat = solve_discrete_lyapunov(amat.T, (1.0 + options.analysis_margin) * np.diag(q_full))
        return "Lyapunov", 0.5 * (pmat + pmat.T), time.perf_counter() - t0
    qs = np.diag(q_full) / options.scale
    prob = Problem()
    p_var = prob.symmetric(mk["P"])
    pe = p_var.expr()
    lyap = amat.T @ pe @ amat - pe
    prob.psd(-lyap - (1.0 + options.analysis_margin) * prob.const(qs))
    prob.minimize(pe.trace())
    res = prob.solve(tol=options.tol, max_iter=options.max_iter, **stage_settings("analysis"))
    if not res.ok:
        return res.status, None, res.time
    return res.status, options.scale * p_var.value(res.x), res.time
