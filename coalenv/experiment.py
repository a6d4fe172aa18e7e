"""The paper's experiment (section 6): coalitional, centralized, decentralized.

`run_closed_loop` simulates the exact output-feedback loop step by step for
a horizon, asking a chooser for a topology every ``T`` steps, and keeps the
agents' ellipsoid bound ``ρ`` with the *active* topology's ``β, σ``
(``ρ ← β ρ + σ`` every plant step).  The paper's pseudo-code updates one
``ρ_Λ`` per candidate; we keep the single bound that is valid for the error
that really occurred (docs/choices.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .config import PlatoonConfig
from .core import PlatoonCore
from .episode import paper_initial_condition
from .errors import ConfigError, GainTableError
from .gains import GainTable
from .model import observer_matrix
from .switching import SwitchingRule
from .topology import check_mask, n_links_on, n_topologies
from .validate import MAX_HORIZON_STEPS, is_real

#: The paper's table (section 6) and the settling time it reports.
PAPER_RESULTS = {
    "coalitional": {"J_x": 1.48e4, "J_e": 200.6},
    "centralized": {"J_x": 1.46e4, "J_e": 200.6},
    "decentralized": {"J_x": 2.27e4, "J_e": 211.63},
}
#: Default horizon of the reproduction [s]; the paper does not state one.
PAPER_HORIZON_S = 20.0

Chooser = Callable[[int, np.ndarray, np.ndarray, float, int], int]


@dataclass
class Trajectory:
    """A closed-loop run: stage-by-stage records and the summed costs."""

    t: np.ndarray
    X: np.ndarray
    U: np.ndarray
    E: np.ndarray
    rho: np.ndarray
    topologies: list[int]
    J_x: float
    J_e: float
    comm: float
    period_steps: int
    decisions: list[np.ndarray] = field(default_factory=list)

    @property
    def links_mean(self) -> float:
        """Mean number of links on, weighted by plant steps."""
        steps = [min(self.period_steps, len(self.t) - i * self.period_steps) for i in range(len(self.topologies))]
        return float(np.average([n_links_on(m) for m in self.topologies], weights=steps))

    def omega_peak(self) -> tuple[float, float]:
        """Peak ``|a_i|`` and ``|u_i|`` along the run (the ω entries that enter ``E ω``)."""
        return float(np.abs(self.X[:, 2::3]).max()), float(np.abs(self.U).max())

    def summary(self) -> dict:
        return {
            "J_x": self.J_x,
            "J_e": self.J_e,
            "comm": self.comm,
            "links_mean": self.links_mean,
            "topologies": [int(m) for m in self.topologies],
        }


def _initial_state(cfg: PlatoonConfig, x0, xhat0, u0, rho0, initial_topology):
    """Validated ``(x, xhat, u, rho, topology)`` at the start of a run."""
    x = np.array(x0, dtype=float)
    xhat = np.array(xhat0, dtype=float)
    u = np.zeros(cfg.n_u) if u0 is None else np.array(u0, dtype=float)
    for name, v, n in (("x0", x, cfg.n_x), ("xhat0", xhat, cfg.n_x), ("u0", u, cfg.n_u)):
        if v.shape != (n,) or not np.all(np.isfinite(v)):
            raise ConfigError(f"{name}: expected a finite array of shape ({n},) but found {v.shape}")
    e0 = xhat - x
    rho = float(e0 @ observer_matrix(cfg) @ e0) if rho0 is None else float(rho0)
    if not (np.isfinite(rho) and rho >= 0):
        raise ConfigError(f"rho0: expected a finite value >= 0 but found {rho0!r}")
    top = n_topologies(cfg) - 1 if initial_topology is None else check_mask(initial_topology, cfg)
    return x, xhat, u, rho, top


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigError(f"{name}: expected an integer >= 1 but found {value!r}")
    return int(value)


def _core_at(table: GainTable, horizon_steps: int, x0, xhat0, u0, rho0, initial_topology) -> PlatoonCore:
    """A one-row core at the run's start: no divergence rule (the paper's runs are finite)."""
    x, xhat, u, rho, top = _initial_state(table.config, x0, xhat0, u0, rho0, initial_topology)
    core = PlatoonCore(table, 1, horizon_steps=horizon_steps)
    core.reset(0, x, xhat, u0=u, rho0=rho, topology=top)
    return core


def _choose(chooser: Chooser, core: PlatoonCore, table: GainTable) -> int:
    """Ask the chooser for a topology from what the agents know; it must be certified."""
    cfg = table.config
    nx, nu = cfg.n_x, cfg.n_u
    mask = int(
        chooser(
            int(core.k[0]),
            core.xhat(0).copy(),
            core.xi[0, nx : nx + nu].copy(),
            float(core.rho[0]),
            int(core.topology[0]),
        )
    )
    table[mask]  # a dropped topology raises with the reason
    return mask


def run_closed_loop(
    table: GainTable,
    chooser: Chooser,
    x0: np.ndarray,
    xhat0: np.ndarray,
    horizon_steps: int,
    u0: np.ndarray | None = None,
    rho0: float | None = None,
    initial_topology: int | None = None,
) -> Trajectory:
    """Simulate ``horizon_steps`` plant steps, choosing a topology every ``T``.

    ``chooser(k, xhat, u, rho, current) -> mask`` sees only what the agents
    know.  ``rho0`` defaults to ``(x̂0 - x0)ᵀ 𝐏 (x̂0 - x0)``: the agents are
    told the size of the initial error, not its value. The loop runs plant
    step by plant step on the simulation core (`coalenv.core`), recording the
    trajectory.
    """
    cfg = table.config
    horizon_steps = _positive_int("horizon_steps", horizon_steps)
    core = _core_at(table, horizon_steps, x0, xhat0, u0, rho0, initial_topology)
    T = cfg.period_steps
    nx, nu = cfg.n_x, cfg.n_u
    trajs, rhos, tops = [], [], []
    jx = je = comm = 0.0
    while core.k[0] < horizon_steps:
        current = _choose(chooser, core, table)
        steps = min(T, horizon_steps - int(core.k[0]))
        res = core.advance(current, steps=steps, record=True)
        trajs.append(res.trajectory[0])
        rhos.append(res.rho_steps[0])
        jx += float(res.J_x[0])
        je += float(res.J_e[0])
        comm += float(res.comm[0])
        tops.append(current)
    xi = np.vstack(trajs)
    return Trajectory(
        t=np.arange(horizon_steps) * cfg.ts,
        X=xi[:, :nx],
        U=xi[:, nx : nx + nu],
        E=xi[:, nx + nu :],
        rho=np.concatenate(rhos),
        topologies=tops,
        J_x=jx,
        J_e=je,
        comm=comm,
        period_steps=T,
    )


def run_periods(
    table: GainTable,
    chooser: Chooser,
    x0: np.ndarray,
    xhat0: np.ndarray,
    n_periods: int,
    u0: np.ndarray | None = None,
    rho0: float | None = None,
    initial_topology: int | None = None,
) -> dict:
    """The same run as `run_closed_loop`, one closed-form jump per period.

    Returns ``{"J_x", "J_e", "comm", "topologies", "xi"}`` (``xi`` the final
    ``[x; u; e]``); no per-step trajectory.  Tests check it against the step
    loop.
    """
    cfg = table.config
    n_periods = _positive_int("n_periods", n_periods)
    core = _core_at(table, n_periods * cfg.period_steps, x0, xhat0, u0, rho0, initial_topology)
    jx = je = comm = 0.0
    tops = []
    for _ in range(n_periods):
        current = _choose(chooser, core, table)
        res = core.advance_one(current)
        jx += res.J_x
        je += res.J_e
        comm += res.comm
        tops.append(current)
    return {"J_x": jx, "J_e": je, "comm": comm, "topologies": tops, "xi": core.xi[0].copy()}


def fixed_chooser(mask: int) -> Chooser:
    def choose(k, xhat, u, rho, current):  # noqa: ARG001
        return mask

    return choose


RHO_MODES = ("active", "per_candidate")


def lmi_chooser(table: GainTable, rho_mode: str = "active", worst_case: str = "auto") -> Chooser:
    """The paper's switching rule as a chooser.

    ``rho_mode="active"`` (default) scores every candidate with the one bound
    ``ρ`` that the loop keeps for the active topology.  ``"per_candidate"``
    follows the paper's pseudo-code literally: each candidate keeps its own
    ``ρ_Λ``, advanced by ``ρ_Λ ← β_Λ^T ρ_Λ + Σ_i β_Λ^i σ_Λ`` at every
    decision (including the first) before it is scored.  ``worst_case``
    picks the box or the ellipsoid maximum (`coalenv.switching`).
    """
    if rho_mode not in RHO_MODES:
        raise ConfigError(f"rho_mode: expected one of {RHO_MODES} but found {rho_mode!r}")
    rule = SwitchingRule(table, worst_case)
    if rho_mode == "active":

        def choose(k, xhat, u, rho, current):  # noqa: ARG001
            return rule.choose(xhat, u, rho, current)

        return choose
    T = table.config.period_steps
    betas = np.array([table[m].beta for m in rule.masks])
    sigmas = np.array([table[m].sigma for m in rule.masks])
    state: dict[str, np.ndarray] = {}

    def choose_pc(k, xhat, u, rho, current):
        if k == 0:  # a new run: every candidate starts from the run's ρ(0)
            state.pop("rho", None)
        r = state.get("rho", np.full(len(rule.masks), rho))
        r = betas**T * r + sigmas * (1 - betas**T) / (1 - betas)
        state["rho"] = r
        return rule.choose(xhat, u, r, current)

    return choose_pc


def reproduce(
    table: GainTable, horizon_s: float = PAPER_HORIZON_S, rho_mode: str = "active", worst_case: str = "auto"
) -> dict[str, Trajectory]:
    """Run the three schemes of the paper from its initial condition (``worst_case``: see `lmi_chooser`)."""
    cfg = table.config
    x0, xhat0 = paper_initial_condition(cfg)
    h = float(horizon_s) if is_real(horizon_s) else math.nan  # a number, not a bool or a string
    if not (np.isfinite(h) and h >= cfg.ts and h / cfg.ts <= MAX_HORIZON_STEPS):
        raise ConfigError(
            f"horizon: expected a finite value >= Ts = {cfg.ts:g} s and at most {MAX_HORIZON_STEPS:.0e} Ts "
            f"but found {horizon_s!r}"
        )
    steps = int(round(h / cfg.ts))
    full = n_topologies(cfg) - 1
    for scheme, mask in (("centralized", full), ("decentralized", 0)):
        if mask not in table:
            raise GainTableError(
                f"the {scheme} scheme needs topology {mask}, which the design dropped: "
                f"{table.dropped.get(mask, 'not designed')}"
            )
    return {
        "coalitional": run_closed_loop(table, lmi_chooser(table, rho_mode, worst_case), x0, xhat0, steps),
        "centralized": run_closed_loop(table, fixed_chooser(full), x0, xhat0, steps),
        "decentralized": run_closed_loop(table, fixed_chooser(0), x0, xhat0, steps),
    }


def omega_box_report(results: dict[str, Trajectory], config: PlatoonConfig) -> tuple[bool, str]:
    """Whether every run stayed inside ``V_o`` (the observer certificate's assumption)."""
    a_max = max(tr.omega_peak()[0] for tr in results.values())
    u_max = max(tr.omega_peak()[1] for tr in results.values())
    a_b, u_b = config.omega_bound_state[2], config.omega_bound_input
    ok = a_max <= a_b and u_max <= u_b
    return ok, f"peak |a| {a_max:.2f} vs bound {a_b:g}, peak |u| {u_max:.2f} vs bound {u_b:g}"


def check_paper_targets(summary: dict) -> dict[str, tuple[bool, str]]:
    """The issue's paper-match targets, evaluated on a reproduce JSON summary."""
    s = summary["schemes"]
    co, ce, de = s["coalitional"], s["centralized"], s["decentralized"]
    r_dec = de["J_x"] / ce["J_x"]
    r_co = co["J_x"] / ce["J_x"]
    # with free links (c = 0) there is no communication cost to compare
    comm_ratio = co["comm"] / ce["comm"] if ce["comm"] > 0 else float("nan")
    return {
        "ordering J_x: centralized <= coalitional < decentralized": (
            ce["J_x"] <= co["J_x"] < de["J_x"],
            f"{ce['J_x']:.4g} <= {co['J_x']:.4g} < {de['J_x']:.4g}",
        ),
        "J_x(dec)/J_x(cen) in [1.40, 1.70] (paper 1.555)": (1.40 <= r_dec <= 1.70, f"{r_dec:.4f}"),
        "J_x(coal)/J_x(cen) <= 1.03 (paper 1.014)": (r_co <= 1.03, f"{r_co:.4f}"),
        "J_x(cen) within 15% of 1.46e4": (abs(ce["J_x"] / 1.46e4 - 1) <= 0.15, f"{ce['J_x']:.4g}"),
        "comm(coal) < 25% of comm(cen)": (comm_ratio < 0.25, f"{comm_ratio:.4f}"),
        "J_e(coal) <= J_e(dec)": (co["J_e"] <= de["J_e"], f"{co['J_e']:.4g} <= {de['J_e']:.4g}"),
    }
