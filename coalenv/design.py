"""Certified gain design per topology (paper section 5, SPEC §3).

For each topology Λ three LMI problems are solved:

1. **controller** (Theorem 1) over ``z = [x; u]``: ``W, Y ∈ M_Λ``,
   maximise ``trace(W)``; ``K = Y W⁻¹`` and ``𝒫 = W⁻¹``;
2. **observer** (Theorem 2) with the common block-diagonal ``𝐏``:
   ``𝐘 ∈ M_Λ``, ``β``, ``σ``, minimise ``σ + ε β`` over the vertices of
   ``V_o`` that matter; ``L = 𝐏⁻¹ 𝐘``;
3. **analysis** (eq. analysisLMI) over ``ξ = [x; u; e]``:
   ``𝔸ᵀ P 𝔸 - P ⪯ -(1 + margin) Q_Λ``, ``P ∈ M_Λ``, minimise ``trace(P)``.

The weights are scaled by ``1/scale`` during the solves and the
certificates multiplied back (SPEC §4).  Gains are projected onto ``M_Λ``
after the solve and everything is then re-verified in numpy
(`verify_topology`); a topology that fails anything is dropped with its
reason.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .closedloop import closed_loop_matrix, masked_plant
from .config import DesignOptions, PlatoonConfig
from .errors import CacheWarning, DesignError, VerificationError  # noqa: F401 (DesignError re-exported)
from .lmi import Problem, stage_settings
from .model import Plant, observer_matrix, plant
from .stagecache import StageCache, digest
from .topology import check_mask, coalition_labels, n_topologies
from .topology import coalitions as _coalitions
from .topology import masks as topology_masks

#: Relative tolerances of the numpy verification of each LMI.
CONTROLLER_TOL = 1e-7
OBSERVER_TOL = 1e-8
#: The controller LMI is solved once more with its margin times this when the
#: first solution fails the numpy check of Theorem 1.
CONTROLLER_RETRY_FACTOR = 10.0
#: A negative σ down to this is solver round-off and is clipped to 0; below it the topology fails.
SIGMA_CLIP_TOL = 1e-8


@dataclass(frozen=True)
class TopologyGains:
    """Certified gains of one topology.

    ``Kx (N, 3N)``, ``Ku (N, N)``, ``L (3N, 2N)``; ``P (7N, 7N)`` is the
    analysis certificate in the units of ``Q_Λ``; ``Pz (4N, 4N)`` the
    controller certificate 𝒫 of Theorem 1; ``beta``, ``sigma`` the observer
    ellipsoid rates.  ``status`` maps each problem to the solver status and
    ``margins`` to its verified margin (positive = holds strictly);
    ``sources`` says per problem whether it was ``"solved"``, read from the
    design ``"cache"`` or ``"shared:<mask>"`` with a topology of the same
    coalitions.
    """

    mask: int
    Kx: np.ndarray
    Ku: np.ndarray
    L: np.ndarray
    P: np.ndarray
    Pz: np.ndarray
    beta: float
    sigma: float
    status: dict[str, str] = field(default_factory=dict)
    margins: dict[str, float] = field(default_factory=dict)
    time: float = 0.0
    sources: dict[str, str] = field(default_factory=dict)


# ------------------------------------------------------------------ helpers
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


def _omega_bounds(config: PlatoonConfig) -> np.ndarray:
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
    bounds = _omega_bounds(config)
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


def _observer_lmi(pbold, a_lam, ybold, c, e_omega, beta, sigma) -> list[np.ndarray]:
    """The observer LMI matrix of Theorem 2 at every vertex, for numeric values."""
    nx = a_lam.shape[0]
    top = pbold @ a_lam - ybold @ c
    base = np.zeros((2 * nx + 1, 2 * nx + 1))
    base[:nx, :nx] = beta * pbold
    base[nx, nx] = sigma
    base[nx + 1 :, :nx] = top
    base[:nx, nx + 1 :] = top.T
    base[nx + 1 :, nx + 1 :] = pbold
    out = []
    for w in e_omega:
        m = base.copy()
        v = pbold @ w
        m[nx + 1 :, nx] = v
        m[nx, nx + 1 :] = v
        out.append(m)
    return out


def observer_margin(config: PlatoonConfig, mask: int, gain_l: np.ndarray, beta: float, sigma: float) -> float:
    """Verified margin of Theorem 2's LMI over all of ``V_o`` (relative λ_min; ≥ 0 holds).

    Block by block (`observer_blocks`): the smallest ``σ_c`` a block needs
    at vertex ``w`` is ``wᵀ𝐏w + gᵀ S⁻¹ g`` with ``S = β𝐏 - A_cᵀ𝐏A_c ≻ 0``,
    ``g = A_cᵀ𝐏w`` (Schur complement); the slack ``σ - Σ σ_c`` is shared
    equally and every block LMI is then checked at every vertex by its
    eigenvalues.  Passing proves the joint LMI (the blocks' quadratic forms
    add up to it), up to the tolerance per block.  Since each ``σ_c`` is set
    to what its block needs, the margin is about 0 when the LMI holds: it is
    a sign test (accepted down to ``-OBSERVER_TOL``), not a measure of
    strictness.
    """
    blocks = observer_blocks(config, mask)
    covered = np.zeros(gain_l.shape, dtype=bool)
    for b in blocks:
        covered[np.ix_(b.rows, b.outs)] = True
    if np.any(gain_l[~covered] != 0.0):
        raise VerificationError("observer_margin: L has entries outside M_Λ (check the structure first)")
    need = []
    for b in blocks:
        if not b.has_disturbance:
            need.append(0.0)  # its 2-block LMI is checked by eigenvalues below
            continue
        ac = b.a_lam - gain_l[np.ix_(b.rows, b.outs)] @ b.c
        s_mat = beta * b.pbold - ac.T @ b.pbold @ ac
        # the least σ_c only chooses how σ is shared; the eigenvalue check below is the proof,
        # so a (nearly) singular S is lifted just enough to be solvable
        lift = max(0.0, -float(np.linalg.eigvalsh(s_mat)[0])) + 1e-12 * max(1.0, float(np.abs(s_mat).max()))
        s_reg = s_mat + lift * np.eye(s_mat.shape[0])
        g = b.e_omega @ b.pbold @ ac  # rows gᵀ = wᵀ𝐏A_c
        quad = np.einsum("vi,ij,vj->v", b.e_omega, b.pbold, b.e_omega)
        need.append(float(np.max(quad + np.einsum("vi,iv->v", g, np.linalg.solve(s_reg, g.T)))))
    slack = sigma - sum(need)
    n_dist = sum(b.has_disturbance for b in blocks) or 1
    margin = np.inf
    for b, nd in zip(blocks, need):
        sig_c = nd + slack / n_dist if b.has_disturbance else 0.0
        w = b.e_omega if b.has_disturbance else np.zeros((1, b.rows.size))
        yb = b.pbold @ gain_l[np.ix_(b.rows, b.outs)]
        for m in _observer_lmi(b.pbold, b.a_lam, yb, b.c, w, beta, sig_c):
            margin = min(margin, _rel_min_eig(m))
    return float(margin)


def _rel_min_eig(m: np.ndarray) -> float:
    """``λ_min(m) / max(1, ‖m‖₂)`` of a symmetric matrix."""
    ev = np.linalg.eigvalsh(0.5 * (m + m.T))
    return float(ev[0] / max(1.0, np.abs(ev).max()))


# ------------------------------------------------------------- the 3 LMIs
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


# ------------------------------------------------------------- verification
def theorem1_margin(config: PlatoonConfig, k: np.ndarray, pz: np.ndarray) -> tuple[float, np.ndarray]:
    """Relative λ_min of ``𝒫 - A_clᵀ𝒫A_cl - Q`` (Theorem 1 in Lyapunov form) and ``A_cl``."""
    az, bz = controller_matrices(plant(config))
    acl = az + bz @ k
    qz = np.diag(q_diag(config, with_e=False))
    return _rel_min_eig(pz - acl.T @ pz @ acl - qz), acl


def verify_topology(config: PlatoonConfig, g: TopologyGains, structured_p: bool = True) -> dict[str, float]:
    """Check a gain set in numpy; raise `VerificationError` naming what failed.

    Checks: shapes, finiteness, structure masks (exact zeros outside
    ``M_Λ``), controller certificate and closed-loop spectral radius of the
    ideal loop, observer LMI over all of ``V_o`` (`observer_margin`) with
    ``β ∈ (0, 1)``, ``σ ≥ 0``,
    and the analysis certificate ``𝔸ᵀP𝔸 - P + Q_Λ ≺ 0`` with ``P ≻ 0`` and
    ``ρ(𝔸) < 1``.  Returns the margins: the analysis margin and both radius
    margins are > 0 when it passes; the controller and observer margins are
    relative minimum eigenvalues, accepted down to ``-CONTROLLER_TOL`` and
    ``-OBSERVER_TOL`` (solver round-off on LMIs that are not the online
    certificate).
    """
    p = plant(config)
    mk = topology_masks(g.mask, config)
    n, nx = config.n_cars, config.n_x
    expect = {"Kx": (n, nx), "Ku": (n, n), "L": (nx, 2 * n), "P": (7 * n, 7 * n), "Pz": (4 * n, 4 * n)}
    for name, shape in expect.items():
        arr = getattr(g, name)
        if arr.shape != shape:
            raise VerificationError(f"{name}: expected shape {shape} but found {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise VerificationError(f"{name}: not finite")
    checked = (("Kx", "Kx"), ("Ku", "Ku"), ("L", "L"), ("Pz", "W")) + ((("P", "P"),) if structured_p else ())
    for name, mname in checked:
        outside = np.abs(np.where(mk[mname], 0.0, getattr(g, name))).max(initial=0.0)
        if outside != 0.0:
            raise VerificationError(f"{name}: entries outside M_Λ are not zero (max {outside:.3g})")
    if not (0.0 < g.beta < 1.0):
        raise VerificationError(f"beta: expected a value in (0, 1) but found {g.beta}")
    if not (g.sigma >= 0.0 and np.isfinite(g.sigma)):
        raise VerificationError(f"sigma: expected a value >= 0 but found {g.sigma}")
    margins: dict[str, float] = {}
    # controller (Theorem 1, Lyapunov form on the projected gain)
    margins["controller"], acl = theorem1_margin(config, np.hstack([g.Kx, g.Ku]), g.Pz)
    if margins["controller"] < -CONTROLLER_TOL:
        raise VerificationError(
            f"controller: Theorem 1 certificate violated (relative λ_min {margins['controller']:.3g})"
        )
    rad_ctrl = float(np.abs(np.linalg.eigvals(acl)).max())
    margins["controller_radius"] = 1.0 - rad_ctrl
    if rad_ctrl >= 1.0:
        raise VerificationError(f"controller: ideal closed loop unstable (spectral radius {rad_ctrl:.6f})")
    # observer (Theorem 2 over all of V_o, block by block)
    obs = observer_margin(config, g.mask, g.L, g.beta, g.sigma)
    margins["observer"] = obs
    if obs < -OBSERVER_TOL:
        raise VerificationError(f"observer: Theorem 2 LMI violated (relative λ_min {obs:.3g})")
    # analysis (the certificate used online)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    amat = closed_loop_matrix(p, a_lam, b_lam, g.Kx, g.Ku, g.L)
    qd = q_diag(config, with_e=True)
    lyap = amat.T @ g.P @ amat - g.P + np.diag(qd)
    lmax = float(np.linalg.eigvalsh(0.5 * (lyap + lyap.T))[-1])
    margins["analysis"] = -lmax / float(qd.min())
    if lmax >= 0.0:
        raise VerificationError(f"analysis: 𝔸ᵀP𝔸 - P + Q_Λ is not negative definite (λ_max {lmax:.3g})")
    pmin = float(np.linalg.eigvalsh(g.P)[0])
    if pmin <= 0.0:
        raise VerificationError(f"analysis: P is not positive definite (λ_min {pmin:.3g})")
    rad = float(np.abs(np.linalg.eigvals(amat)).max())
    margins["radius"] = 1.0 - rad
    if rad >= 1.0:
        raise VerificationError(f"analysis: closed loop unstable (spectral radius {rad:.6f})")
    return margins


# ------------------------------------------------------------ cache keys
def _solver_fingerprint(stage: str) -> dict:
    import clarabel

    from .lmi import DEFAULT_SETTINGS, FALLBACK_SETTINGS

    return {
        "default": DEFAULT_SETTINGS,
        "stage": stage_settings(stage),
        "fallbacks": list(FALLBACK_SETTINGS),
        "clarabel": getattr(clarabel, "__version__", "?"),
    }


def controller_key(config: PlatoonConfig, mask: int, options: DesignOptions) -> str:
    """Hash of everything Theorem 1's problem for ``mask`` is built from."""
    from .config import DESIGN_VERSION

    p = plant(config)
    mk = topology_masks(mask, config)
    az, bz = controller_matrices(p)
    # the retry policy decides which solution is kept, so it is part of the key
    opts = [
        options.scale,
        options.controller_margin,
        options.tol,
        options.max_iter,
        CONTROLLER_RETRY_FACTOR,
        CONTROLLER_TOL,
    ]
    return digest("controller", DESIGN_VERSION, az, bz, q_diag(config, False), mk["W"], mk["Y"], opts,
                  _solver_fingerprint("controller"))  # fmt: skip


def observer_key(config: PlatoonConfig, mask: int, options: DesignOptions) -> str:
    """Hash of everything Theorem 2's problem for ``mask`` is built from."""
    from .config import DESIGN_VERSION

    p = plant(config)
    mk = topology_masks(mask, config)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    e_mat = np.hstack([p.A - a_lam, p.B - b_lam])
    used = np.where(np.any(e_mat != 0.0, axis=0), _omega_bounds(config), 0.0)  # the V_o bounds E ω sees
    opts = [options.epsilon, options.observer_margin, options.tol, options.max_iter, options.observer]
    return digest("observer", DESIGN_VERSION, a_lam, p.C, observer_matrix(config), e_mat, used,
                  mk["L"], opts, _solver_fingerprint("observer"))  # fmt: skip


def analysis_key(config: PlatoonConfig, mask: int, amat: np.ndarray, options: DesignOptions) -> str:
    """Hash of everything the analysis problem for ``mask`` with closed loop ``amat`` is built from."""
    from .config import DESIGN_VERSION

    mk = topology_masks(mask, config)
    opts = [options.scale, options.analysis_margin, options.tol, options.max_iter, options.analysis]
    return digest("analysis", DESIGN_VERSION, amat, q_diag(config, True), mk["P"], opts,
                  _solver_fingerprint("analysis"))  # fmt: skip


# --------------------------------------------------------------- one topology
#: Marks a reason for a dropped topology that comes from an exception (a crashed or
#: missing solver), not from the problem itself: a table with such a drop is not cached.
SOLVER_ERROR = "solver error"


def transient_reason(reason: str) -> bool:
    """True when a topology was dropped because a solver raised, not because its problem failed."""
    return f": {SOLVER_ERROR} " in reason


def stage_entry_problem(config: PlatoonConfig, stage: str, arrays: dict[str, np.ndarray], meta: dict) -> str | None:
    """What makes a cached result of ``stage`` unusable for ``config`` (None: it has what the design reads).

    Checks the arrays' names, shapes and finiteness and the metadata fields
    (``status``; ``beta`` and ``sigma`` for the observer).  Whether the
    numbers certify anything is `verify_topology`'s question.
    """
    n, nx = config.n_cars, config.n_x
    shapes = {
        "controller": {"K": (n, nx + n), "Pz": (nx + n, nx + n)},
        "observer": {"L": (nx, config.n_y)},
        "analysis": {"P": (2 * nx + n, 2 * nx + n)},
    }[stage]
    for name, shape in shapes.items():
        if name not in arrays:
            return f"has no array {name}"
        a = arrays[name]
        if a.dtype.kind != "f" or a.shape != shape:
            return f"has {name} of shape {a.shape} and dtype {a.dtype} but expected float {shape}"
        if not np.all(np.isfinite(a)):
            return f"has {name} with entries that are not finite"
    if not isinstance(meta.get("status"), str):
        return "has no solver status"
    if stage == "observer":
        for name in ("beta", "sigma"):
            v = meta.get(name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                return f"has {name} = {v!r} but expected a finite number"
    return None


def design_topology(
    config: PlatoonConfig, mask: int, options: DesignOptions, cache: StageCache | None = None
) -> TopologyGains | str:
    """Design and verify one topology; return its gains or the reason it failed.

    With a `StageCache`, each of the three problems is looked up by its key
    (`controller_key`, ...) and only solved when missing; ``sources`` of the
    result records ``"solved"`` or ``"cache"`` per problem.  Cached results
    go through the same numpy verification as fresh ones.  A cached entry
    that lacks what the design reads (`stage_entry_problem`) is discarded
    and solved again.  When a topology fails with any cached result, the
    entries it read are deleted and every problem is solved afresh: if the
    fresh design passes, the cache was bad, and a `coalenv.errors.CacheWarning`
    names its files; if it fails too, that failure is the reason returned.
    """
    cache = cache or StageCache(None)
    result, read, _ = _design_topology_once(config, mask, options, cache, read_cache=True)
    if isinstance(result, TopologyGains) or not read:
        return result
    for stage, key, _, _ in read:
        cache.remove(stage, key)
    fresh, _, solved = _design_topology_once(config, mask, options, cache, read_cache=False)
    if isinstance(fresh, TopologyGains):
        # the entries a fresh solve does not reproduce are the bad ones (all read, if none differs)
        bad = [(st, key) for st, key, arrays, meta in read if not _same_result(solved.get((st, key)), arrays, meta)]
        files = ", ".join(str(cache.path(st, key)) for st, key in bad or [e[:2] for e in read])
        warnings.warn(
            f"discarding the design cache entry {files}: it gave topology {mask} gains that fail "
            f"({result}); solved again and rewritten",
            CacheWarning,
            stacklevel=2,
        )
    return fresh


def _same_result(fresh: tuple[dict, dict] | None, arrays: dict[str, np.ndarray], meta: dict) -> bool:
    """Whether a cached result equals a fresh solve's ``(arrays, meta)`` of the same key."""
    if fresh is None:
        return False
    f_arrays, f_meta = fresh
    return (
        set(f_arrays) == set(arrays)
        and all(np.array_equal(f_arrays[k], arrays[k]) for k in arrays)
        and all(meta.get(k) == v for k, v in f_meta.items())
    )


def _design_topology_once(
    config: PlatoonConfig, mask: int, options: DesignOptions, cache: StageCache, read_cache: bool
) -> tuple[TopologyGains | str, list[tuple[str, str, dict, dict]], dict[tuple[str, str], tuple[dict, dict]]]:
    """`design_topology` in one pass.

    Returns the result, every cached entry it read as ``(stage, key, arrays,
    meta)`` and every problem it solved as ``{(stage, key): (arrays, meta)}``.
    """
    t0 = time.perf_counter()
    mk = topology_masks(mask, config)
    status: dict[str, str] = {}
    sources: dict[str, str] = {}
    read: list[tuple[str, str, dict, dict]] = []
    solved: dict[tuple[str, str], tuple[dict, dict]] = {}

    def stage(name: str, key: str, solve):
        """``(arrays | None, meta)`` of one problem, from the cache or ``solve() -> (status, arrays, meta)``."""
        hit = cache.get(name, key) if read_cache else None
        if hit is not None:
            problem = stage_entry_problem(config, name, *hit)
            if problem is not None:
                cache.discard(name, key, f"it {problem}")
                hit = None
        if hit is not None:
            arrays, meta = hit
            sources[name] = "cache"
            read.append((name, key, arrays, meta))
        else:
            st, arrays, meta = solve()
            meta = {"status": st, **meta}
            sources[name] = "solved"
            if arrays is not None:
                solved[(name, key)] = (arrays, meta)
                cache.put(name, key, arrays, meta)
        status[name] = meta["status"]
        return arrays, meta

    def solve_controller():
        st, k, pz, _ = design_controller(config, mask, options)
        if k is None or theorem1_margin(config, _project_k(config, mk, k), pz)[0] < -CONTROLLER_TOL:
            # measured: near the boundary Clarabel's chordal solve can come back inaccurate
            # (AlmostSolved, Theorem 1 violated by ~1e-3); a stricter LMI margin cures it
            stricter = CONTROLLER_RETRY_FACTOR * options.controller_margin
            retry = dataclasses.replace(options, controller_margin=stricter)
            st2, k, pz, _ = design_controller(config, mask, retry)
            st = f"{st} (retry with margin {retry.controller_margin:g}: {st2})"
        return st, None if k is None else {"K": k, "Pz": pz}, {}

    def solve_observer():
        st, gain_l, beta, sigma, _ = design_observer(config, mask, options)
        return st, None if gain_l is None else {"L": gain_l}, {"beta": beta, "sigma": sigma}

    try:
        arr, meta = stage("controller", controller_key(config, mask, options), solve_controller)
    except Exception as exc:  # solver missing or crashed
        return f"controller: {SOLVER_ERROR} {type(exc).__name__}: {exc}", read, solved
    if arr is None:
        return f"controller: solver status {meta['status']}", read, solved
    k = _project_k(config, mk, arr["K"])
    kx, ku, pz = k[:, : config.n_x], k[:, config.n_x :], arr["Pz"]
    try:
        arr, meta = stage("observer", observer_key(config, mask, options), solve_observer)
    except Exception as exc:
        return f"observer: {SOLVER_ERROR} {type(exc).__name__}: {exc}", read, solved
    if arr is None:
        return f"observer: solver status {meta['status']}", read, solved
    gain_l = np.where(mk["L"], arr["L"], 0.0)
    beta, sigma = float(meta["beta"]), float(meta["sigma"])
    if sigma < -SIGMA_CLIP_TOL:
        return f"observer: σ = {sigma:.3g} < 0 beyond round-off", read, solved
    sigma = max(sigma, 0.0)  # σ ≈ -1e-10 when E = 0 (SPEC §4); raising σ only relaxes the LMI
    p = plant(config)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    key = analysis_key(config, mask, closed_loop_matrix(p, a_lam, b_lam, kx, ku, gain_l), options)

    def solve_analysis():
        st, pmat, _ = design_analysis(config, mask, kx, ku, gain_l, options)
        return st, None if pmat is None else {"P": pmat}, {}

    try:
        arr, meta = stage("analysis", key, solve_analysis)
    except Exception as exc:
        return f"analysis: {SOLVER_ERROR} {type(exc).__name__}: {exc}", read, solved
    if arr is None:
        return f"analysis: solver status {meta['status']}", read, solved
    pmat = arr["P"]
    structured = options.analysis != "lyapunov"
    pmat = 0.5 * (pmat + pmat.T)
    if structured:
        pmat = np.where(mk["P"], pmat, 0.0)
    g = TopologyGains(mask, kx, ku, gain_l, pmat, pz, beta, sigma, status, {}, 0.0)
    try:
        margins = verify_topology(config, g, structured_p=structured)
    except VerificationError as exc:
        return f"verification: {exc}", read, solved
    gains = TopologyGains(
        mask, kx, ku, gain_l, pmat, pz, beta, sigma, status, margins, time.perf_counter() - t0, sources
    )
    return gains, read, solved


def _project_k(config: PlatoonConfig, mk: dict[str, np.ndarray], k: np.ndarray) -> np.ndarray:
    """``K = [Kx, Ku]`` with the entries outside ``M_Λ`` set to exact zeros."""
    return np.hstack([np.where(mk["Kx"], k[:, : config.n_x], 0.0), np.where(mk["Ku"], k[:, config.n_x :], 0.0)])


def _worker(args: tuple[dict, dict, int, str | None]):
    cfg, opt, mask, cache_root = args
    cache = StageCache(cache_root)
    return mask, design_topology(PlatoonConfig.from_dict(cfg), mask, DesignOptions.from_dict(opt), cache)


def _recording_worker(args: tuple[dict, dict, int, str | None]):
    """`_worker` in a spawned process: its warnings (a healed cache entry, ...) go back to the parent."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mask, res = _worker(args)
    return mask, res, [(w.category, str(w.message)) for w in caught]


def partition_groups(config: PlatoonConfig, topologies: Iterable[int]) -> dict[int, list[int]]:
    """Topologies grouped by their coalition partition: ``{representative: [masks...]}``.

    The design of a topology depends on its links only through the
    coalitions they make (`coalenv.topology.masks`), so one design serves
    the whole group.  Representatives are the smallest masks.
    """
    groups: dict[tuple[int, ...], list[int]] = {}
    for m in sorted(int(t) for t in topologies):
        groups.setdefault(tuple(coalition_labels(m, config).tolist()), []).append(int(m))
    return {ms[0]: ms for ms in groups.values()}


def _work_estimate(config: PlatoonConfig, mask: int) -> int:
    """Relative cost of a topology for scheduling: the largest problems (big coalitions) first."""
    return sum(len(c) ** 3 for c in _coalitions(mask, config))


def design_all(
    config: PlatoonConfig,
    options: DesignOptions,
    topologies: Iterable[int] | None = None,
    progress: bool = False,
    cache: str | Path | None = None,
) -> tuple[dict[int, TopologyGains], dict[int, str]]:
    """Design every topology (in ``options.processes`` spawned processes).

    One design is made per coalition partition (`partition_groups`) and
    shared by every topology with that partition (``sources`` then says
    ``"shared:<mask>"``).  ``cache`` is a directory for the per-problem
    `StageCache` (None = no caching).
    """
    todo = list(range(n_topologies(config))) if topologies is None else [int(m) for m in topologies]
    for m in todo:
        check_mask(m, config)
    groups = partition_groups(config, todo)
    gains: dict[int, TopologyGains] = {}
    dropped: dict[int, str] = {}
    reps = sorted(groups, key=lambda m: -_work_estimate(config, m))
    bar = _progress(len(reps), progress)
    opt = options.solver_dict()
    cache_root = None if cache is None else str(cache)
    jobs = [(config.to_dict(), opt, m, cache_root) for m in reps]
    results = None
    if options.processes > 1 and len(jobs) > 1 and _importing_main_in_a_worker():
        # a spawned worker re-runs an unguarded script: leave quietly, the parent designs serially
        raise SystemExit(1)
    if options.processes > 1 and len(jobs) > 1:
        from concurrent.futures.process import BrokenProcessPool

        try:
            results = _run_parallel(jobs, min(options.processes, len(jobs)), bar)
        except BrokenProcessPool:
            warnings.warn(
                "parallel design failed to start its worker processes (a script that designs "
                "at import time needs the `if __name__ == '__main__':` guard); designing in "
                "this process instead",
                RuntimeWarning,
                stacklevel=2,
            )
            bar.close()
            bar = _progress(len(reps), progress)
    if results is None:
        results = []
        for job in jobs:
            results.append(_worker(job))
            bar.update(1)
    bar.close()
    for rep, res in results:
        for m in groups[rep]:
            if isinstance(res, str):
                dropped[m] = res if m == rep else f"{res} (shared design of mask {rep})"
            elif m == rep:
                gains[m] = res
            else:
                gains[m] = dataclasses.replace(
                    res,
                    mask=m,
                    status=dict(res.status),
                    margins=dict(res.margins),
                    sources={k: f"shared:{rep}" for k in res.sources},
                )
    return dict(sorted(gains.items())), dict(sorted(dropped.items()))


def _importing_main_in_a_worker() -> bool:
    """True inside a spawned process that is still importing the parent's main module."""
    import multiprocessing as mp

    # set by multiprocessing's spawn while the child unpickles its preparation data
    return bool(getattr(mp.current_process(), "_inheriting", False))


def _run_parallel(jobs, processes: int, bar):
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor, as_completed

    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in keys}
    for k in keys:
        os.environ[k] = "1"
    try:
        ctx = mp.get_context("spawn")
        out = []
        with ProcessPoolExecutor(max_workers=processes, mp_context=ctx) as ex:
            futs = [ex.submit(_recording_worker, j) for j in jobs]  # already ordered: largest first
            for f in as_completed(futs):
                mask, res, caught = f.result()
                for category, message in caught:  # shown here, where the caller can see or filter them
                    warnings.warn(message, category, stacklevel=4)
                out.append((mask, res))
                bar.update(1)
        return out
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a core dependency
        return _NoBar()
    return tqdm(total=total, desc="designing topologies", unit="topology")
