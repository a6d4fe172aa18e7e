"""Speed and gap of the perfect-information bounds (`coalenv.best_schedule`).

Usage: python benchmarks/bounds_speed.py [--episodes 20] [--n6-episodes 3]

For the paper's platoon (N = 4, 20 periods) and env episodes ``seed = 0..episodes-1``
(random initial conditions from the env's distribution, `coalenv.bounds.hindsight_bound`):
per option set (undisturbed, noise, leader profiles with noise, failing links) and certificate
(free, ``"paper"``, budget 0.05), the median and largest time per episode, the largest
certified gap, and the bound against the LMI switcher on the same episodes. Then the
paper's initial condition for several budgets, and N = 6 on a few episodes (box and
ellipsoid worst case). Writes benchmarks/results/bounds.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from coalenv import PlatoonConfig, best_schedule  # noqa: E402
from coalenv.bounds import hindsight_bound, replay_schedule  # noqa: E402
from coalenv.episode import EnvOptions, episode_realization, paper_initial_condition  # noqa: E402
from coalenv.gains import design_gains  # noqa: E402
from coalenv.topology import paper_name  # noqa: E402

NOISE = {"process_noise": 0.02, "measurement_noise": 0.01}
OPTION_SETS = [
    ("undisturbed", {}),
    ("noise 0.02 / 0.01", NOISE),
    ("leader random + noise", {"leader": "random", **NOISE}),
    ("leader brake", {"leader": "brake"}),
    ("leader sine", {"leader": "sine"}),
    ("links lost 0.2", {"link_loss": 0.2}),
    ("links bursty 0.2 / 4 + noise", {"link_loss": 0.2, "link_burst": 4.0, **NOISE}),
]
CERTIFICATES = [None, "paper", 0.05]


def lmi_cost(table, opts: dict, seed: int) -> float:
    """The LMI switcher on the same episode (its links too), through the core (what the env charges)."""
    o = EnvOptions(**opts)
    real = episode_realization(table.config, o, seed)
    periods = int(np.ceil(o.horizon_s / table.config.ts / table.config.period_steps))
    rep = replay_schedule(
        table,
        real.x0,
        real.xhat0,
        [0] * periods,
        real.disturbance,
        options=o,
        follow_lmi=True,
        with_r=False,
        links_up=real.links_up,
    )
    return rep.total


def cert_name(c) -> str:
    return "free" if c is None else ("paper" if c == "paper" else f"B = {c:g}")


def episodes_block(table, episodes: int, lines: list[str]) -> None:
    lines += [
        f"## The paper's platoon: {episodes} env episodes (seeds 0..{episodes - 1}), 20 periods",
        "",
        "| options | certificate | median time | max time | max gap | exact | bound vs LMI (mean) | "
        "bound vs LMI (range) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, opts in OPTION_SETS:
        lmi = [lmi_cost(table, opts, s) for s in range(episodes)]
        for cert in CERTIFICATES:
            times, gaps, rel, exact = [], [], [], 0
            for s in range(episodes):
                b = hindsight_bound(table, opts, s, certificate=cert)
                times.append(b.seconds)
                gaps.append(b.gap)
                rel.append(b.cost / lmi[s] - 1.0)
                exact += b.exact
            row = (
                f"| {label} | {cert_name(cert)} | {np.median(times):.3f} s | {max(times):.2f} s | "
                f"{max(gaps):.1e} | {exact}/{episodes} | {np.mean(rel):+.2%} | "
                f"{min(rel):+.2%} .. {max(rel):+.2%} |"
            )
            lines.append(row)
            print(row, flush=True)
    lines.append("")


def paper_ic_block(table, lines: list[str]) -> None:
    x0, xh = paper_initial_condition(table.config)
    lines += [
        "## The paper's initial condition (undisturbed, 20 periods)",
        "",
        "| certificate | cost | lower bound | gap | time | schedule (first periods; the rest Λ0) |",
        "|---|---|---|---|---|---|",
    ]
    for cert in (None, "paper", 0.01, 0.02, 0.05, 0.1, float("inf")):
        b = best_schedule(table, x0, xh, 2000, certificate=cert)
        last = max((i for i, m in enumerate(b.schedule) if m != 0), default=-1)
        seq = " ".join(paper_name(m, table.config) for m in b.schedule[: last + 2])
        row = f"| {cert_name(cert)} | {b.cost:.2f} | {b.lower_bound:.2f} | {b.gap:.1e} | {b.seconds:.3f} s | {seq} |"
        lines.append(row)
        print(row, flush=True)
    lines.append("")


def n6_block(episodes: int, lines: list[str]) -> None:
    from coalenv import DesignOptions

    t0 = time.perf_counter()
    table = design_gains(PlatoonConfig(n_cars=6), DesignOptions(processes=1))
    lines += [
        f"## N = 6 (32 topologies), {episodes} env episodes, 20 periods "
        f"(table loaded or designed in {time.perf_counter() - t0:.1f} s)",
        "",
        "| options | certificate | worst case | times | max gap | exact | bound vs LMI (mean) |",
        "|---|---|---|---|---|---|---|",
    ]
    # the box at N = 6 costs 88 ms per evaluation of r: certified with the box only undisturbed
    runs = [(OPTION_SETS[0], c, w) for c, w in ((None, "box"), ("paper", "ellipsoid"), ("paper", "box"))]
    runs += [(OPTION_SETS[1], c, w) for c, w in ((None, "box"), ("paper", "ellipsoid"))]
    for (label, opts), cert, wc in runs:
        o = {**opts, "worst_case": wc}
        times, gaps, rel, exact = [], [], [], 0
        for s in range(episodes):
            b = hindsight_bound(table, o, s, certificate=cert)
            times.append(b.seconds)
            gaps.append(b.gap)
            rel.append(b.cost / lmi_cost(table, o, s) - 1.0)
            exact += b.exact
        row = (
            f"| {label} | {cert_name(cert)} | {wc} | {', '.join(f'{t:.2f}' for t in times)} s | "
            f"{max(gaps):.1e} | {exact}/{episodes} | {np.mean(rel):+.2%} |"
        )
        lines.append(row)
        print(row, flush=True)
    lines.append("")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--n6-episodes", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bounds.md"))
    args = ap.parse_args()
    table = design_gains(PlatoonConfig.paper())
    lines = [
        "# Perfect-information bounds (`python benchmarks/bounds_speed.py`)",
        "",
        f"Measured {time.strftime('%Y-%m-%d')} on this project's shared 2-core machine, one BLAS thread. "
        "Time is wall time per episode (`ScheduleBound.seconds`), gap `(cost - lower_bound) / cost` "
        "(1e-9 is the round-off margin of an exact search), 'bound vs LMI' the best schedule's cost "
        "against the LMI switcher's on the same episode (the env's default box worst case).",
        "",
    ]
    paper_ic_block(table, lines)
    episodes_block(table, args.episodes, lines)
    if args.n6_episodes:
        n6_block(args.n6_episodes, lines)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
