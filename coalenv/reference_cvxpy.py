"""The same three LMI problems written plainly in cvxpy (a slow reference).

`coalenv.design` builds the problems for Clarabel directly; this module
states them the obvious way so that tests can cross-check the optima and
`benchmarks/design_speed.py` can measure what the direct path saves.  It
returns the optimal objective values and the solutions, unverified: use
`coalenv.design` for gains.
"""

from __future__ import annotations

import numpy as np

from .closedloop import closed_loop_matrix, masked_plant
from .config import DesignOptions, PlatoonConfig
from .design import controller_matrices, observer_data, q_diag
from .lmi import DEFAULT_SETTINGS
from .model import plant
from .topology import masks as topology_masks


def _sym_psd(m, margin: float):
    """``sym(m) ⪰ margin I``: cvxpy's ``>>`` only constrains the symmetric part anyway."""
    return (m + m.T) / 2 >> margin * np.eye(m.shape[0])


def _solve(prob) -> str:
    import cvxpy as cp

    prob.solve(solver=cp.CLARABEL, **DEFAULT_SETTINGS)
    return prob.status


def controller_cvxpy(config: PlatoonConfig, mask: int, options: DesignOptions) -> dict:
    import cvxpy as cp

    p = plant(config)
    mk = topology_masks(mask, config)
    az, bz = controller_matrices(p)
    nz, nu = az.shape[0], config.n_u
    qh = np.diag(np.sqrt(q_diag(config, with_e=False) / options.scale))
    w = cp.Variable((nz, nz), symmetric=True)
    y = cp.Variable((nu, nz))
    acl = az @ w + bz @ y
    lmi = cp.bmat(
        [
            [w, acl.T, (qh @ w).T],
            [acl, w, np.zeros((nz, nz))],
            [qh @ w, np.zeros((nz, nz)), np.eye(nz)],
        ]
    )
    cons = [
        _sym_psd(lmi, options.controller_margin),
        cp.multiply(~mk["W"], w) == 0,
        cp.multiply(~mk["Y"], y) == 0,
    ]
    prob = cp.Problem(cp.Maximize(cp.trace(w)), cons)
    status = _solve(prob)
    return {"status": status, "trace_W": float(np.trace(w.value)), "W": w.value, "Y": y.value}


def observer_cvxpy(config: PlatoonConfig, mask: int, options: DesignOptions) -> dict:
    import cvxpy as cp

    p = plant(config)
    od = observer_data(config, mask)
    a_lam, e_omega, pb = od.a_lam, od.e_omega, od.pbold
    nx, ny = config.n_x, config.n_y
    yb = cp.Variable((nx, ny))
    beta = cp.Variable()
    sigma = cp.Variable()
    top = pb @ a_lam - yb @ p.C
    cons = [cp.multiply(~od.mask, yb) == 0, beta <= 1 - options.observer_margin]
    for w in e_omega:
        col = (pb @ w).reshape(-1, 1)
        lmi = cp.bmat(
            [
                [beta * pb, np.zeros((nx, 1)), top.T],
                [np.zeros((1, nx)), cp.reshape(sigma, (1, 1), order="C"), col.T],
                [top, col, pb],
            ]
        )
        cons.append(_sym_psd(lmi, options.observer_margin))
    prob = cp.Problem(cp.Minimize(sigma + options.epsilon * beta), cons)
    status = _solve(prob)
    return {
        "status": status,
        "objective": float(sigma.value + options.epsilon * beta.value),
        "beta": float(beta.value),
        "sigma": float(sigma.value),
        "Y": yb.value,
    }


def analysis_cvxpy(config: PlatoonConfig, mask: int, kx, ku, gain_l, options: DesignOptions) -> dict:
    import cvxpy as cp

    p = plant(config)
    mk = topology_masks(mask, config)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    amat = closed_loop_matrix(p, a_lam, b_lam, kx, ku, gain_l)
    n = amat.shape[0]
    qs = np.diag(q_diag(config, with_e=True)) / options.scale
    pv = cp.Variable((n, n), symmetric=True)
    lmi = -(amat.T @ pv @ amat - pv) - (1 + options.analysis_margin) * qs
    cons = [_sym_psd(lmi, 0.0), cp.multiply(~mk["P"], pv) == 0]
    prob = cp.Problem(cp.Minimize(cp.trace(pv)), cons)
    status = _solve(prob)
    return {
        "status": status,
        "trace_P": float(np.trace(pv.value)) * options.scale,
        "P": pv.value * options.scale,
    }


__all__ = ["analysis_cvxpy", "controller_cvxpy", "observer_cvxpy"]
