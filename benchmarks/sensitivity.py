"""How each choice the paper leaves open moves the reproduced numbers.

Usage: python benchmarks/sensitivity.py

Re-designs the gain table for each variant (one change from the default at
a time), runs the paper's experiment and writes
benchmarks/results/sensitivity.md.  docs/choices.md discusses the table.
"""

from __future__ import annotations

import sys
import time
from itertools import groupby
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coalenv import DesignOptions, PlatoonConfig  # noqa: E402
from coalenv.atomic import write_text  # noqa: E402
from coalenv.cli import reproduce_summary  # noqa: E402
from coalenv.experiment import check_paper_targets, reproduce  # noqa: E402
from coalenv.gains import design_table  # noqa: E402
from coalenv.topology import paper_name  # noqa: E402

BASE = PlatoonConfig.paper()


def kalman_block(q_a: float) -> tuple[tuple[float, ...], ...]:
    """𝐏 block from one car's steady Kalman observer: the Lyapunov matrix of A - L C."""
    import numpy as np
    import scipy.linalg as sl

    from coalenv.model import plant

    p1 = plant(PlatoonConfig(n_cars=1))
    s = sl.solve_discrete_are(p1.A.T, p1.C.T, np.diag([1.0, 1.0, q_a]), np.eye(2))
    gain = p1.A @ s @ p1.C.T @ np.linalg.inv(p1.C @ s @ p1.C.T + np.eye(2))
    acl = p1.A - gain @ p1.C
    blk = sl.solve_discrete_lyapunov(acl.T, np.eye(3))
    blk = 0.5 * (blk + blk.T) / np.abs(blk).max()
    return tuple(tuple(float(v) for v in r) for r in blk)


VARIANTS: list[tuple[str, PlatoonConfig, DesignOptions, dict]] = [
    ("default (𝐏 = I, V_o ±15 on a / ±70 on u, 20 s, active ρ, scale 1000)", BASE, DesignOptions(), {}),
    ("ρ per candidate (paper pseudo-code)", BASE, DesignOptions(), {"rho_mode": "per_candidate"}),
    ("horizon 10 s", BASE, DesignOptions(), {"horizon_s": 10.0}),
    ("horizon 30 s", BASE, DesignOptions(), {"horizon_s": 30.0}),
    (
        "𝐏 block diag(1, 1, 0.1)",
        BASE.replace(observer_p_block=((1, 0, 0), (0, 1, 0), (0, 0, 0.1))),
        DesignOptions(),
        {},
    ),
    (
        "𝐏 block diag(1, 1, 10)",
        BASE.replace(observer_p_block=((1, 0, 0), (0, 1, 0), (0, 0, 10))),
        DesignOptions(),
        {},
    ),
    (
        "𝐏 block from a per-car Kalman observer (q_a = 100)",
        BASE.replace(observer_p_block=kalman_block(100.0)),
        DesignOptions(),
        {},
    ),
    (
        "V_o halved (±7.5 on a, ±35 on u)",
        BASE.replace(omega_bound_state=(5, 5, 7.5), omega_bound_input=35),
        DesignOptions(),
        {},
    ),
    (
        "V_o doubled (±30 on a, ±140 on u)",
        BASE.replace(omega_bound_state=(20, 20, 30), omega_bound_input=140),
        DesignOptions(),
        {},
    ),
    ("no weight scaling (scale 1)", BASE, DesignOptions(scale=1.0), {}),
    ("weight scaling 100", BASE, DesignOptions(scale=100.0), {}),
    ("analysis margin 1e-6 (tighter P)", BASE, DesignOptions(analysis_margin=1e-6), {}),
]


def compress(seq: list[int], cfg: PlatoonConfig) -> str:
    return " ".join(f"{paper_name(m, cfg)}×{len(list(g))}" for m, g in groupby(seq))


def main() -> None:
    """Run every variant (guarded: the design spawns worker processes)."""
    rows = []
    for name, cfg, opt, kw in VARIANTS:
        t0 = time.perf_counter()
        try:
            table = design_table(cfg, opt)
        except Exception as exc:  # a variant may break Assumption 1: report it
            rows.append(f"| {name} | design failed: {exc} | | | | | | | |")
            print(f"{name}: design failed: {exc}")
            continue
        dropped = ", ".join(f"{paper_name(m, cfg)}: {r}" for m, r in table.dropped.items()) or "none"
        try:
            res = reproduce(table, **kw)
        except ValueError as exc:
            rows.append(f"| {name} | not run: {exc} | | | | | | | {dropped} |")
            print(f"{name}: not run: {exc}")
            continue
        summ = reproduce_summary(res, len(res["coalitional"].t))
        s = summ["schemes"]
        co, ce, de = s["coalitional"], s["centralized"], s["decentralized"]
        targets = check_paper_targets(summ)
        met = sum(ok for ok, _ in targets.values())
        rows.append(
            f"| {name} | {ce['J_x']:.4g} | {de['J_x'] / ce['J_x']:.3f} | {co['J_x'] / ce['J_x']:.4f} "
            f"| {co['J_e']:.2f} / {ce['J_e']:.2f} / {de['J_e']:.2f} | {co['comm'] / ce['comm']:.3f} "
            f"| {compress(co['topologies'], cfg)} | {met}/6 | {dropped} |"
        )
        print(f"{name}: {met}/6 targets, {time.perf_counter() - t0:.1f} s")
    out = ROOT / "benchmarks" / "results" / "sensitivity.md"
    header = [
        "# Sensitivity of the reproduction to the choices the paper leaves open",
        "",
        "Command: `python benchmarks/sensitivity.py`. One change from the default per row; "
        "paper: J_x(cen) 1.46e4, dec/cen 1.555, coal/cen 1.014, J_e 200.6 / ≈200.6 / 211.63.",
        "",
        "| variant | J_x(cen) | J_x dec/cen | J_x coal/cen | J_e coal / cen / dec | comm coal/cen "
        "| coalitional topologies (1 s each) | targets met | dropped |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    write_text(out, "\n".join(header + rows) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
