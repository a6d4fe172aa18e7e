"""How the budgeted certificate shield behaves, and how much of its guarantee is used.

Usage: python benchmarks/certificate_budget.py [--episodes 100] [--budgets 0,0.01,0.02,0.05,0.1,1,inf]

For every budget B, ``coalenv/PlatoonShielded-v0`` with ``shield_budget=B`` is run on
``--episodes`` initial conditions from the env's distribution (seeds 0, 1, ...) with
uniformly random requested topologies, and for B = 0 also with the paper's LMI
switcher (which keeps the rule by construction). It prints and writes
benchmarks/results/certificate_budget.md: how often the shield replaces a request,
the budget spent, the two sides of the cost bound of docs/certificate_budget.md
(both in units of r(0)), the slack Γ, how often the paper's between-switch decrease
of r fails, and the decay of ‖ξ‖ over 60 s; then the constants of the boundedness
lemma.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402

from coalenv import PlatoonConfig  # noqa: E402
from coalenv.closedloop import period_jumps  # noqa: E402
from coalenv.gains import design_gains  # noqa: E402
from coalenv.switching import SwitchingRule  # noqa: E402
from coalenv.topology import n_links_on  # noqa: E402


def xi_of(state: dict) -> np.ndarray:
    return np.concatenate([state["x"], state["u"], state["xhat"] - state["x"]])


def episode(env, seed: int, chooser, comm: dict, tails: dict, pmat: dict) -> dict:
    """One episode; the bound's terms, Γ, the failures of the between-switch decrease, the shield's work."""
    base = env.unwrapped
    _, info = env.reset(seed=seed)
    r0 = info["shield_r0"]
    r = base.certificate_bounds()
    j = gamma = total = 0.0
    fails = replaced = n = 0
    done = False
    while not done:
        state = base.state
        cur = state["topology"]
        xi = xi_of(state)
        _, _, te, tr, info = env.step(chooser(r, cur))
        lam = info["topology"]
        if lam != cur and n > 0:
            gamma += r[cur] - comm[cur] - xi @ pmat[cur] @ xi
        period = info["cost_J_x"] + info["cost_J_e"]
        j += period
        total += info["cost_total"]
        r_next = base.certificate_bounds()
        fails += r_next[lam] > r[lam] - period  # the paper's "r decreases between switches" (by the cost)
        replaced += info["shielded"]
        r, n, done = r_next, n + 1, te or tr
    xi = xi_of(base.state)
    lhs = j + xi @ tails[lam] @ xi + comm[lam]
    rhs = r0 + info["shield_budget_spent"] + gamma
    return {
        "r0": r0,
        "lhs": lhs / r0,
        "rhs": rhs / r0,
        "gamma": gamma / r0,
        "spent": info["shield_budget_spent"] / r0,
        "fails": fails / n,
        "replaced": replaced / n,
        "r0_cost": r0 / total,
    }


def decay(env, seed: int, chooser) -> float:
    """‖ξ(60 s)‖ / ‖ξ(0)‖ of one episode."""
    base = env.unwrapped
    env.reset(seed=seed)
    n0 = np.linalg.norm(xi_of(base.state))
    done = False
    while not done:
        _, _, te, tr, _ = env.step(chooser(base.certificate_bounds(), base.state["topology"]))
        done = te or tr
    return float(np.linalg.norm(xi_of(base.state)) / n0)


def make_chooser(kind: str, n_top: int, seed: int):
    """``chooser(r, current) -> requested topology``: uniformly random, or the paper's LMI switcher
    (the smallest ``r``, ties keep the current one)."""
    if kind == "random":
        rng = np.random.default_rng(seed)
        return lambda r, cur: int(rng.integers(0, n_top))

    def lmi(r, cur):
        best = int(np.argmin(r))
        return cur if r[cur] <= r[best] else best

    return lmi


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--budgets", default="0,0.01,0.02,0.05,0.1,1,inf")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "certificate_budget.md"))
    args = ap.parse_args()
    budgets = [float(v) for v in args.budgets.split(",")]
    table = design_gains(PlatoonConfig.paper())
    cfg = table.config
    jumps = period_jumps(table)
    comm = {m: cfg.kappa_steps * cfg.link_cost * n_links_on(m) for m in table.masks}
    tails = {m: scipy.linalg.solve_discrete_lyapunov(jumps[m].Phi.T, jumps[m].Gx + jumps[m].Ge) for m in table.masks}
    pmat = {m: table[m].P for m in table.masks}
    n_top = 1 << cfg.n_links
    lines = [
        "# The budgeted certificate shield (`python benchmarks/certificate_budget.py`)",
        "",
        f"Measured {time.strftime('%Y-%m-%d')}; paper platoon, 20 s episodes, {args.episodes} initial conditions "
        "from the env's distribution (seeds 0, 1, ...). Bound: J_x + J_e over [0, ∞) (the episode, then the "
        "last topology kept; exact tail) + κc|Λ_last| <= r(0) + spent + Γ <= (1 + B) r(0) + Γ "
        "(docs/certificate_budget.md). Columns in units of r(0) unless said; max over episodes.",
        "",
        "| B | requests | replaced | spent (max) | bound's left side (max) | r(0) + spent + Γ (min) | "
        "Γ (max) | between-switch decrease fails | r(0) / realized total cost (mean) | ‖ξ(60 s)‖/‖ξ(0)‖ (max) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for b in budgets:
        rows = [("random", b)] + ([("LMI switcher", b)] if b == 0.0 else [])
        for kind, budget in rows:
            env = gym.make("coalenv/PlatoonShielded-v0", shield_budget=budget, gain_table=table)
            eps = [episode(env, s, make_chooser(kind, n_top, s), comm, tails, pmat) for s in range(args.episodes)]
            long_env = gym.make("coalenv/PlatoonShielded-v0", shield_budget=budget, gain_table=table, horizon_s=60.0)
            dec = max(decay(long_env, s, make_chooser(kind, n_top, s)) for s in range(min(args.episodes, 20)))
            assert all(e["lhs"] <= e["rhs"] * (1 + 1e-9) for e in eps), f"B = {budget}: the bound failed"
            lines.append(
                f"| {budget:g} | {kind} | {np.mean([e['replaced'] for e in eps]):.3f} | "
                f"{max(e['spent'] for e in eps):.2e} | {max(e['lhs'] for e in eps):.4f} | "
                f"{min(e['rhs'] for e in eps):.4f} | {max(e['gamma'] for e in eps):.2e} | "
                f"{np.mean([e['fails'] for e in eps]):.3f} of periods | "
                f"{np.mean([e['r0_cost'] for e in eps]):.1f} | {dec:.1e} |"
            )
            print(lines[-1], flush=True)
    rule = SwitchingRule(table)
    h = rule.worst_case(np.zeros(cfg.n_x), np.zeros(cfg.n_u), 1.0)
    lam = []
    for m in table.masks:
        li = np.linalg.inv(np.linalg.cholesky(pmat[m]))
        lam.append(np.linalg.eigvalsh(li @ jumps[m].Phi.T @ pmat[m] @ jumps[m].Phi @ li.T)[-1])
    lam_bar = max(lam)
    rho_inf = max(table[m].sigma / (1.0 - table[m].beta) for m in table.masks)
    s_inf = 2.0 * math.sqrt(rho_inf * h.max())
    c_bar = max(comm.values())
    w_inf = ((s_inf + math.sqrt(c_bar)) / (1.0 - math.sqrt(lam_bar))) ** 2
    p_min = min(np.linalg.eigvalsh(pmat[m])[0] for m in table.masks)
    lines += [
        "",
        "Constants of the boundedness lemma: "
        f"max_Λ λ_max(P_Λ^-1/2 Φ_Λᵀ P_Λ Φ_Λ P_Λ^-1/2) = {lam_bar:.4f}, max_Λ h_Λ = {h.max():.1f}, "
        f"max_Λ σ_Λ/(1-β_Λ) = {rho_inf:.4f}, max κc|Λ| = {c_bar:.0f}; ultimate bound on W = {w_inf:.3e}, "
        f"on ‖ξ‖ = {math.sqrt(w_inf / p_min):.0f} (min_Λ λ_min(P_Λ) = {p_min:.4f}).",
    ]
    print(lines[-1])
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
