"""The numpy check of a topology's gains: every certificate re-verified, independently of the solver.

A solver's status is not a proof: an inaccurate solve can come back with
gains that are unstable or a certificate that does not hold.  So every gain
set, freshly solved or read from a cache or a file, passes `verify_topology`
before it is used (docs/choices.md, "Verification").
"""

from __future__ import annotations

import numpy as np

from ..closedloop import closed_loop_matrix, masked_plant
from ..config import PlatoonConfig
from ..errors import VerificationError
from ..model import plant
from ..topology import masks as topology_masks
from .problems import controller_matrices, observer_blocks, q_diag
from .result import TopologyGains

#: Relative tolerances of the numpy verification of each LMI.
CONTROLLER_TOL = 1e-7
OBSERVER_TOL = 1e-8


def theorem1_margin(config: PlatoonConfig, k: np.ndarray, pz: np.ndarray) -> tuple[float, np.ndarray]:
    """Relative λ_min of ``𝒫 - A_clᵀ𝒫A_cl - Q`` (Theorem 1 in Lyapunov form) and ``A_cl``."""
    az, bz = controller_matrices(plant(config))
    acl = az + bz @ k
    qz = np.diag(q_diag(config, with_e=False))
    return rel_min_eig(pz - acl.T @ pz @ acl - qz), acl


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


def observer_lmi(pbold, a_lam, ybold, c, e_omega, beta, sigma) -> list[np.ndarray]:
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
        for m in observer_lmi(b.pbold, b.a_lam, yb, b.c, w, beta, sig_c):
            margin = min(margin, rel_min_eig(m))
    return float(margin)


def rel_min_eig(m: np.ndarray) -> float:
    """``λ_min(m) / max(1, ‖m‖₂)`` of a symmetric matrix."""
    ev = np.linalg.eigvalsh(0.5 * (m + m.T))
    return float(ev[0] / max(1.0, np.abs(ev).max()))
