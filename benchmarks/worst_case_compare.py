"""The LMI switcher's cost with the box-vertex maximum (the paper's) against the ellipsoid maximum.

Usage: python benchmarks/worst_case_compare.py [--sizes 4,5,6] [--episodes 100]

Both rules score every topology by a worst case of ξᵀP_Λξ over what the agents
know (x ∈ E(𝐏, x̂, ρ)); the ellipsoid maximum is exact and never above the box's.
For the paper's initial condition and, for every N, for the same held-out
initial conditions as `coalenv evaluate` (paired), it prints and writes
benchmarks/results/worst_case.md: total cost, J_x, communication and the
paired difference ellipsoid - box with its 95 % CI.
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

from agents.common import RunConfig  # noqa: E402
from agents.evaluate import evaluate, summarize  # noqa: E402
from coalenv import PlatoonConfig  # noqa: E402
from coalenv.atomic import write_text  # noqa: E402
from coalenv.experiment import reproduce  # noqa: E402
from coalenv.gains import design_gains  # noqa: E402
from coalenv.topology import paper_name  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="4,5,6")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "worst_case.md"))
    args = ap.parse_args()
    sizes = [int(v) for v in args.sizes.split(",")]
    lines = [
        "# Box-vertex against ellipsoid worst case (`python benchmarks/worst_case_compare.py`)",
        "",
        f"Measured {time.strftime('%Y-%m-%d')}; chain graph; the ellipsoid rule is `worst_case='ellipsoid'`.",
        "",
        "## The paper's initial condition (N = 4, 20 s)",
        "",
        "| rule | total | J_x | J_e | comm | topology sequence |",
        "|---|---|---|---|---|---|",
    ]
    table = design_gains(PlatoonConfig.paper())
    for method in ("box", "ellipsoid"):
        tr = reproduce(table, worst_case=method)["coalitional"]
        s = tr.summary()
        seq = " ".join(paper_name(m, table.config) for m in s["topologies"])
        total = s["J_x"] + s["J_e"] + s["comm"]
        lines.append(f"| {method} | {total:.1f} | {s['J_x']:.1f} | {s['J_e']:.2f} | {s['comm']:.1f} | {seq} |")
        print(f"paper IC, {method}: total {total:.1f}, J_x {s['J_x']:.1f}, comm {s['comm']:.1f}; {seq}")
    lines += [
        "",
        f"## Held-out initial conditions ({args.episodes} episodes each, paired)",
        "",
        "| N | rule | total (mean ± std) | J_x | comm | links on | ellipsoid - box (95 % CI) |",
        "|---|---|---|---|---|---|---|",
    ]
    for n in sizes:
        run = RunConfig(platoon=PlatoonConfig(n_cars=n))
        doc = evaluate(["lmi:box", "lmi:ellipsoid"], run, episodes=args.episodes, seed=0)
        res = doc["policies"]
        box, ell = res["lmi:box"], res["lmi:ellipsoid"]
        diff = summarize([e["total"] - b["total"] for e, b in zip(ell["per_episode"], box["per_episode"])])
        rel = diff["mean"] / float(np.mean([b["total"] for b in box["per_episode"]]))
        for name, e in (("box", box), ("ellipsoid", ell)):
            d = (
                f"{diff['mean']:+.1f} ({rel:+.2%}) [{diff['ci95'][0]:+.1f}, {diff['ci95'][1]:+.1f}]"
                if name == "ellipsoid"
                else "-"
            )
            lines.append(
                f"| {n} | {name} | {e['total']['mean']:.1f} ± {e['total']['std']:.1f} | {e['J_x']['mean']:.1f} | "
                f"{e['comm']['mean']:.1f} | {e['links_mean']['mean']:.2f} | {d} |"
            )
        print(f"N={n}: box {box['total']['mean']:.1f}, ellipsoid {ell['total']['mean']:.1f}, diff {rel:+.2%}")
    write_text(args.out, "\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
