"""Design-cache keys: a hash of exactly the numbers each problem of a topology is built from.

The design cache (`coalenv.stagecache`) stores one entry per problem under
these keys, so a change of a config field or design option re-solves only
the problems it enters.  `stage_entry_problem` says whether an entry holds
what the design reads.
"""

from __future__ import annotations

import numpy as np

from ..closedloop import masked_plant
from ..config import DESIGN_VERSION, DesignOptions, PlatoonConfig
from ..lmi import DEFAULT_SETTINGS, FALLBACK_SETTINGS, stage_settings
from ..model import observer_matrix, plant
from ..stagecache import digest
from ..topology import masks as topology_masks
from .problems import CONTROLLER_RETRY_FACTOR, controller_matrices, omega_bounds, q_diag
from .verify import CONTROLLER_TOL


def _solver_fingerprint(stage: str) -> dict:
    import clarabel

    return {
        "default": DEFAULT_SETTINGS,
        "stage": stage_settings(stage),
        "fallbacks": list(FALLBACK_SETTINGS),
        "clarabel": getattr(clarabel, "__version__", "?"),
    }


def controller_key(config: PlatoonConfig, mask: int, options: DesignOptions) -> str:
    """Hash of everything Theorem 1's problem for ``mask`` is built from."""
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
    p = plant(config)
    mk = topology_masks(mask, config)
    a_lam, b_lam = masked_plant(p, mk["A"], mk["B"])
    e_mat = np.hstack([p.A - a_lam, p.B - b_lam])
    used = np.where(np.any(e_mat != 0.0, axis=0), omega_bounds(config), 0.0)  # the V_o bounds E ω sees
    opts = [options.epsilon, options.observer_margin, options.tol, options.max_iter, options.observer]
    return digest("observer", DESIGN_VERSION, a_lam, p.C, observer_matrix(config), e_mat, used,
                  mk["L"], opts, _solver_fingerprint("observer"))  # fmt: skip


def analysis_key(config: PlatoonConfig, mask: int, amat: np.ndarray, options: DesignOptions) -> str:
    """Hash of everything the analysis problem for ``mask`` with closed loop ``amat`` is built from."""
    mk = topology_masks(mask, config)
    opts = [options.scale, options.analysis_margin, options.tol, options.max_iter, options.analysis]
    return digest("analysis", DESIGN_VERSION, amat, q_diag(config, True), mk["P"], opts,
                  _solver_fingerprint("analysis"))  # fmt: skip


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
