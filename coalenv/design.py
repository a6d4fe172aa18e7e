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

import itertools
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from .closedloop import closed_loop_matrix, masked_plant
from .config import DesignOptions, PlatoonConfig
from .lmi import Problem
from .model import Plant, observer_matrix, plant
from .topology import masks as topology_masks
from .topology import n_topologies


class DesignError(RuntimeError):
    """The design cannot produce a usable table (e.g. Assumption 1 fails)."""


class VerificationError(ValueError):
    """A gain set fails its numpy certificate check."""


#: Relative tolerances of the numpy verification of each LMI.
CONTROLLER_TOL = 1e-7
OBSERVER_TOL = 1e-8
#: A negative σ down to this is solver round-off and is clipped to 0; below it the topology fails.
SIGMA_CLIP_TOL = 1e-8


@dataclass(frozen=True)
class TopologyGains:
    """Certified gains of one topology.

    ``Kx (N, 3N)``, ``Ku (N, N)``, ``L (3N, 2N)``; ``P (7N, 7N)`` is the
    analysis certificate in the units of ``Q_Λ``; ``Pz (4N, 4N)`` the
    controller certificate 𝒫 of Theorem 1; ``beta``, ``sigma`` the observer
    ellipsoid rates.  ``status`` maps each problem to the solver status and
    ``margins`` to its verified margin (positive = holds strictly).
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


# ------------------------------------------------------------------ helpers
def _controller_matrices(p: Plant) -> tuple[np.ndarray, np.ndarray]:
    nx, nu = p.B.shape
    az = np.zeros((nx + nu, nx + nu))
    az[:nx, :nx] = p.A
    az[:nx, nx:] = p.B
    bz = np.zeros((nx + nu, nu))
    bz[nx:, :] = np.eye(nu)
    return az, bz


def _q_diag(config: PlatoonConfig, with_e: bool) -> np.ndarray:
    parts = [np.full(config.n_x, config.q_x), np.full(config.n_u, config.r)]
    if with_e:
        parts.append(np.full(config.n_x, config.q_e))
    return np.concatenate(parts)


def observer_vertices(config: PlatoonConfig, e_mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices of ``V_o`` that matter for ``E ω``, and ``E ω`` at each.

    Only the nonzero columns of ``E = [A_R, B_R]`` enter, and ``ω`` and
    ``-ω`` give congruent LMIs, so the first sign is fixed: ``2^(m-1)``
    vertices for ``m`` nonzero columns (one vertex ``ω = 0`` if ``E = 0``).
    Returns ``(omega (V, 4N), e_omega (V, 3N))``.
    """
    bounds = np.concatenate(
        [
            np.tile(np.array(config.omega_bound_state), config.n_cars),
            np.full(config.n_u, config.omega_bound_input),
        ]
    )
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


def _rel_min_eig(m: np.ndarray) -> float:
    """``λ_min(m) / max(1, ‖m‖₂)`` of a symmetric matrix."""
    ev = np.linalg.eigvalsh(0.5 * (m + m.T))
    return float(ev[0] / max(1.0, np.abs(ev).max()))


# ------------------------------------------------------------- the 3 LMIs
def design_controller(config: PlatoonConfig, mask: int, options: DesignOptions):
    """Theorem 1.  Returns ``(status, K (N, 4N), Pz (4N, 4N), time)``."""
    p = plant(config)
    mk = topology_masks(mask, config)
    az, bz = _controller_matrices(p)
    nz = az.shape[0]
    qs = _q_diag(config, with_e=False) / options.scale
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
    res = prob.solve(tol=options.tol, max_iter=options.max_iter)
    if not res.ok:
        return res.status, None, None, res.time
    wv = w_var.value(res.x)
    yv = y_var.value(res.x)
    winv = np.linalg.inv(wv)
    k = yv @ winv
    pz = options.scale * 0.5 * (winv + winv.T)
    return res.status, k, pz, res.time


def design_observer(config: PlatoonConfig, mask: int, options: DesignOptions):
    """Theorem 2 with a common 𝐏.  Returns ``(status, L, beta, sigma, time)``."""
    p = plant(config)
    od = observer_data(config, mask)
    a_lam, e_omega, pbold = od.a_lam, od.e_omega, od.pbold
    nx = p.n_x
    prob = Problem()
    y_var = prob.matrix(od.mask)
    beta_v = prob.scalar()
    sigma_v = prob.scalar()
    ybold = y_var.expr()
    beta = beta_v.expr()
    sigma = sigma_v.expr()
    top = prob.const(pbold @ a_lam) - ybold @ p.C
    pb_beta = beta.times(pbold)
    for w in e_omega:
        col = prob.const((pbold @ w)[:, None])
        lmi = prob.block(
            [
                [pb_beta, None, top.T],
                [prob.zeros(1, nx), sigma, col.T],
                [top, col, prob.const(pbold)],
            ]
        )
        prob.psd(lmi, margin=options.observer_margin)
    prob.nonneg(prob.const(1.0 - options.observer_margin) - beta)
    prob.minimize(sigma + options.epsilon * beta)
    res = prob.solve(tol=options.tol, max_iter=options.max_iter)
    if not res.ok:
        return res.status, None, np.nan, np.nan, res.time
    yv = y_var.value(res.x)
    gain_l = np.linalg.solve(pbold, yv)
    return res.status, gain_l, float(beta_v.value(res.x)[0, 0]), float(sigma_v.value(res.x)[0, 0]), res.time


def design_analysis(config: PlatoonConfig, mask: int, kx, ku, gain_l, options: DesignOptions):
    """Analysis LMI.  Returns ``(status, P (7N, 7N) unscaled, time)``."""
    p = plant(config)
    mk = topology_masks(mask, config)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    amat = closed_loop_matrix(p, a_lam, b_lam, kx, ku, gain_l)
    qs = np.diag(_q_diag(config, with_e=True)) / options.scale
    prob = Problem()
    p_var = prob.symmetric(mk["P"])
    pe = p_var.expr()
    lyap = amat.T @ pe @ amat - pe
    prob.psd(-lyap - (1.0 + options.analysis_margin) * prob.const(qs))
    prob.minimize(pe.trace())
    res = prob.solve(tol=options.tol, max_iter=options.max_iter)
    if not res.ok:
        return res.status, None, res.time
    return res.status, options.scale * p_var.value(res.x), res.time


# ------------------------------------------------------------- verification
def verify_topology(config: PlatoonConfig, g: TopologyGains) -> dict[str, float]:
    """Check a gain set in numpy; raise `VerificationError` naming what failed.

    Checks: shapes, finiteness, structure masks (exact zeros outside
    ``M_Λ``), controller certificate and closed-loop spectral radius of the
    ideal loop, observer LMI at every vertex with ``β ∈ (0, 1)``, ``σ ≥ 0``,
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
    for name, mname in (("Kx", "Kx"), ("Ku", "Ku"), ("L", "L"), ("P", "P"), ("Pz", "W")):
        outside = np.abs(np.where(mk[mname], 0.0, getattr(g, name))).max(initial=0.0)
        if outside != 0.0:
            raise VerificationError(f"{name}: entries outside M_Λ are not zero (max {outside:.3g})")
    if not (0.0 < g.beta < 1.0):
        raise VerificationError(f"beta: expected a value in (0, 1) but found {g.beta}")
    if not (g.sigma >= 0.0 and np.isfinite(g.sigma)):
        raise VerificationError(f"sigma: expected a value >= 0 but found {g.sigma}")
    margins: dict[str, float] = {}
    # controller (Theorem 1, Lyapunov form on the projected gain)
    az, bz = _controller_matrices(p)
    acl = az + bz @ np.hstack([g.Kx, g.Ku])
    qz = np.diag(_q_diag(config, with_e=False))
    ctrl = g.Pz - acl.T @ g.Pz @ acl - qz
    margins["controller"] = _rel_min_eig(ctrl)
    if margins["controller"] < -CONTROLLER_TOL:
        raise VerificationError(
            f"controller: Theorem 1 certificate violated (relative λ_min {margins['controller']:.3g})"
        )
    rad_ctrl = float(np.abs(np.linalg.eigvals(acl)).max())
    margins["controller_radius"] = 1.0 - rad_ctrl
    if rad_ctrl >= 1.0:
        raise VerificationError(f"controller: ideal closed loop unstable (spectral radius {rad_ctrl:.6f})")
    # observer (Theorem 2 at every vertex)
    od = observer_data(config, g.mask)
    a_lam, e_omega, pbold = od.a_lam, od.e_omega, od.pbold
    obs = min(_rel_min_eig(m) for m in _observer_lmi(pbold, a_lam, pbold @ g.L, p.C, e_omega, g.beta, g.sigma))
    margins["observer"] = obs
    if obs < -OBSERVER_TOL:
        raise VerificationError(f"observer: Theorem 2 LMI violated (relative λ_min {obs:.3g})")
    # analysis (the certificate used online)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    amat = closed_loop_matrix(p, a_lam, b_lam, g.Kx, g.Ku, g.L)
    qd = _q_diag(config, with_e=True)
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


# --------------------------------------------------------------- one topology
def design_topology(config: PlatoonConfig, mask: int, options: DesignOptions) -> TopologyGains | str:
    """Design and verify one topology; return its gains or the reason it failed."""
    t0 = time.perf_counter()
    mk = topology_masks(mask, config)
    status: dict[str, str] = {}
    try:
        st, k, pz, _ = design_controller(config, mask, options)
    except Exception as exc:  # solver missing or crashed
        return f"controller: solver error {type(exc).__name__}: {exc}"
    status["controller"] = st
    if k is None:
        return f"controller: solver status {st}"
    kx = np.where(mk["Kx"], k[:, : config.n_x], 0.0)
    ku = np.where(mk["Ku"], k[:, config.n_x :], 0.0)
    try:
        st, gain_l, beta, sigma, _ = design_observer(config, mask, options)
    except Exception as exc:
        return f"observer: solver error {type(exc).__name__}: {exc}"
    status["observer"] = st
    if gain_l is None:
        return f"observer: solver status {st}"
    gain_l = np.where(mk["L"], gain_l, 0.0)
    if sigma < -SIGMA_CLIP_TOL:
        return f"observer: σ = {sigma:.3g} < 0 beyond round-off"
    sigma = max(sigma, 0.0)  # σ ≈ -1e-10 when E = 0 (SPEC §4); raising σ only relaxes the LMI
    try:
        st, pmat, _ = design_analysis(config, mask, kx, ku, gain_l, options)
    except Exception as exc:
        return f"analysis: solver error {type(exc).__name__}: {exc}"
    status["analysis"] = st
    if pmat is None:
        return f"analysis: solver status {st}"
    pmat = np.where(mk["P"], 0.5 * (pmat + pmat.T), 0.0)
    g = TopologyGains(mask, kx, ku, gain_l, pmat, pz, beta, sigma, status, {}, 0.0)
    try:
        margins = verify_topology(config, g)
    except VerificationError as exc:
        return f"verification: {exc}"
    return TopologyGains(mask, kx, ku, gain_l, pmat, pz, beta, sigma, status, margins, time.perf_counter() - t0)


def _worker(args: tuple[dict, dict, int]):
    cfg, opt, mask = args
    return mask, design_topology(PlatoonConfig.from_dict(cfg), mask, DesignOptions.from_dict(opt))


def design_all(
    config: PlatoonConfig,
    options: DesignOptions,
    topologies: Iterable[int] | None = None,
    progress: bool = False,
) -> tuple[dict[int, TopologyGains], dict[int, str]]:
    """Design every topology (in ``options.processes`` spawned processes)."""
    todo = list(range(n_topologies(config))) if topologies is None else list(topologies)
    gains: dict[int, TopologyGains] = {}
    dropped: dict[int, str] = {}
    bar = _progress(len(todo), progress)
    opt = options.solver_dict()
    opt["processes"] = 1
    jobs = [(config.to_dict(), opt, m) for m in todo]
    results = None
    if options.processes > 1 and len(todo) > 1 and _importing_main_in_a_worker():
        # a spawned worker re-runs an unguarded script: leave quietly, the parent designs serially
        raise SystemExit(1)
    if options.processes > 1 and len(todo) > 1:
        from concurrent.futures.process import BrokenProcessPool

        try:
            results = _run_parallel(jobs, min(options.processes, len(todo)), bar)
        except BrokenProcessPool:
            import warnings

            warnings.warn(
                "parallel design failed to start its worker processes (a script that designs "
                "at import time needs the `if __name__ == '__main__':` guard); designing in "
                "this process instead",
                RuntimeWarning,
                stacklevel=2,
            )
            bar.close()
            bar = _progress(len(todo), progress)
    if results is None:
        results = []
        for job in jobs:
            results.append(_worker(job))
            bar.update(1)
    bar.close()
    for mask, res in results:
        if isinstance(res, str):
            dropped[mask] = res
        else:
            gains[mask] = res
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
            # largest problems first: the centralized topology has the most variables
            order = sorted(jobs, key=lambda j: -j[2].bit_count())
            futs = [ex.submit(_worker, j) for j in order]
            for f in as_completed(futs):
                out.append(f.result())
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
