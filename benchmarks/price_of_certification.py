"""The price of certification: what the shield's budget B gives up against the free bound.

Usage:
    python benchmarks/price_of_certification.py [--budgets 0,0.01,0.02,0.05,0.1,0.2,inf]
        [--seeds 0 1 2] [--timesteps 150000] [--episodes 100] [--skip-train]

For every budget B it computes, on the same held-out initial conditions (seed 0 of the
held-out stream, as `coalenv evaluate`):

- the certified bound ``hindsight:B``: the cheapest schedule of each episode among those the
  budgeted certificate allows (`coalenv.bounds.hindsight_bound`), with its proven lower bound;
- PPO trained behind ``coalenv/PlatoonShielded-v0`` with ``shield_budget=B`` (one run per
  seed, `agents.train.train`, into benchmarks/runs/, not committed);

next to the LMI switcher and the free bound ``hindsight``. Writes
benchmarks/results/price_of_certification.md, .json and .png. Target: some B <= 0.1 lets
shielded PPO reach >= 3 % below the LMI switcher.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.common import SHIELDED_ID, RunConfig  # noqa: E402
from agents.evaluate import evaluate  # noqa: E402
from agents.train import train  # noqa: E402
from coalenv.atomic import save_figure, write_json, write_text  # noqa: E402


def budget_label(b: float) -> str:
    return "inf" if math.isinf(b) else f"{b:g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budgets", default="0,0.01,0.02,0.05,0.1,0.2,inf")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--timesteps", type=int, default=150_000)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--runs", default=str(ROOT / "benchmarks" / "runs" / "price_of_certification"))
    ap.add_argument("--skip-train", action="store_true", help="evaluate the runs already in --runs")
    ap.add_argument("--train-only", action="store_true", help="train, do not evaluate (to train budgets in parallel)")
    ap.add_argument("--no-ppo", action="store_true", help="the certified bounds only (no training)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "price_of_certification.md"))
    args = ap.parse_args()
    budgets = [float(b) for b in args.budgets.split(",")]
    out_default = Path(args.out) == ROOT / "benchmarks" / "results" / "price_of_certification.md"
    runs = Path(args.runs)
    trained: dict[float, list[Path]] = {}
    t_train = time.perf_counter()
    for b in budgets:
        trained[b] = []
        for seed in [] if args.no_ppo else args.seeds:
            out = runs / f"ppo_B{budget_label(b)}_{seed}"
            if not args.skip_train:
                shutil.rmtree(out, ignore_errors=True)
                out.parent.mkdir(parents=True, exist_ok=True)
                cfg = runs / f"config_B{budget_label(b)}.yml"
                write_text(cfg, f"env_id: {SHIELDED_ID}\nshield_budget: {'.inf' if math.isinf(b) else b}\n")
                t0 = time.perf_counter()
                train(
                    "ppo",
                    SHIELDED_ID,
                    args.timesteps,
                    seed,
                    out,
                    config=cfg,
                    progress=False,
                    eval_freq=50_000,
                    checkpoint_freq=100_000,
                    argv=["python", "benchmarks/price_of_certification.py", *sys.argv[1:]],
                )
                print(f"trained B={budget_label(b)} seed {seed} in {time.perf_counter() - t0:.0f} s", flush=True)
            trained[b].append(out)
    train_s = time.perf_counter() - t_train
    if args.train_only:
        return
    # each run's own training time, as `agents.train` recorded it
    run_s = [json.loads((p / "train.json").read_text())["train_s"] for b in budgets for p in trained[b]]
    if args.skip_train and run_s:
        trained_how = (
            f"the {len(run_s)} PPO runs were trained before this command (`--train-only`, two processes in "
            f"parallel), {statistics.median(run_s):.0f} s median and {sum(run_s):.0f} s in all by their "
            "`train.json`, on a machine other jobs shared"
        )
    else:
        trained_how = f"training took {train_s:.0f} s"
    names = ["lmi", "hindsight"] + [f"hindsight:{budget_label(b)}" for b in budgets]
    names += [str(p) for b in budgets for p in trained[b]]
    t0 = time.perf_counter()
    doc = evaluate(names, RunConfig(), episodes=args.episodes, seed=0)
    eval_s = time.perf_counter() - t0
    pol = doc["policies"]
    lmi = pol["lmi"]["total"]["mean"]
    free = pol["hindsight"]
    labels = {b: [f"ppo:{p.name}" for p in trained[b]] for b in budgets}

    def rel(mean: float) -> str:
        return f"{100 * (mean / lmi - 1):+.2f} %"

    lines = [
        "# The price of certification",
        "",
        f"Command: `python benchmarks/price_of_certification.py --budgets {args.budgets} "
        f"--seeds {' '.join(map(str, args.seeds))} --timesteps {args.timesteps} --episodes {args.episodes}"
        + (" --no-ppo" if args.no_ppo else "")
        + ("" if out_default else f" --out {args.out}")
        + "`",
        "",
        f"Machine: {os.cpu_count()} cores, Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}; "
        f"{trained_how}; evaluation (bounds included) took {eval_s:.0f} s. Every row ran on the same "
        f"{doc['episodes']} held-out initial conditions. The LMI switcher's mean total cost is {lmi:.1f}; the free "
        f"bound's schedules cost {free['total']['mean']:.1f} ({rel(free['total']['mean'])}), with a proven lower "
        f"bound within {100 * max(e['gap'] for e in free['per_episode']):.3f} % on every episode.",
        "",
        "| budget B | certified bound: cost vs LMI | its largest gap | shielded PPO vs LMI (mean of seeds) "
        "| per seed | PPO's regret vs the free bound |",
        "|---|---|---|---|---|---|",
    ]
    rows = []
    for b in budgets:
        cert = pol[f"hindsight:{budget_label(b)}"]
        ppo = [pol[lb] for lb in labels[b]]
        ppo_means = [p["total"]["mean"] for p in ppo]
        gap = max(e["gap"] for e in cert["per_episode"])
        if ppo:
            regret = statistics.mean(p["regret_vs_bound"]["relative"] for p in ppo)
            ppo_cells = (
                f"{rel(statistics.mean(ppo_means))} | {', '.join(rel(m) for m in ppo_means)} | {100 * regret:+.2f} %"
            )
        else:
            ppo_cells = "not run | - | -"
        lines.append(f"| {budget_label(b)} | {rel(cert['total']['mean'])} | {100 * gap:.3f} % | {ppo_cells} |")
        rows.append(
            {
                "budget": b,
                "certified_bound_vs_lmi": cert["total"]["mean"] / lmi - 1,
                "certified_bound_max_gap": gap,
                "ppo_vs_lmi": [m / lmi - 1 for m in ppo_means],
                "ppo_regret_vs_free_bound": [p["regret_vs_bound"]["relative"] for p in ppo],
            }
        )
    reach = [
        r["budget"]
        for r in rows
        if r["ppo_vs_lmi"] and r["budget"] <= 0.1 and statistics.mean(r["ppo_vs_lmi"]) <= -0.03
    ]
    cert_reach = [r["budget"] for r in rows if r["certified_bound_vs_lmi"] <= -0.03]
    lines += [
        "",
        (
            f"Smallest B <= 0.1 at which shielded PPO is >= 3 % below the LMI switcher: {budget_label(min(reach))}."
            if reach
            else "No B <= 0.1 let shielded PPO reach 3 % below the LMI switcher in this run"
            + (" (PPO was not trained: --no-ppo)." if args.no_ppo else ".")
        ),
        (
            f"Smallest B whose certified bound is >= 3 % below the LMI switcher: {budget_label(min(cert_reach))}."
            if cert_reach
            else "No budget's certified bound is 3 % below the LMI switcher."
        ),
        "",
    ]
    out = Path(args.out)
    write_text(out, "\n".join(lines) + "\n")
    write_json(out.with_suffix(".json"), {"rows": rows, "lmi_mean": lmi, "free_bound_mean": free["total"]["mean"]})

    from coalenv.plotting import pyplot_module

    plt = pyplot_module()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    xs = list(range(len(budgets)))
    ax.plot(xs, [100 * r["certified_bound_vs_lmi"] for r in rows], "o-", label="certified bound (hindsight:B)")
    if not args.no_ppo:
        ax.plot(xs, [100 * statistics.mean(r["ppo_vs_lmi"]) for r in rows], "s-", label="PPO behind the shield")
    ax.axhline(100 * (free["total"]["mean"] / lmi - 1), color="k", ls="--", lw=1, label="free bound")
    ax.axhline(0, color="gray", lw=0.8)
    ax.set_xticks(xs, [budget_label(b) for b in budgets])
    ax.set_xlabel("shield budget B (increases of r within B r(0))")
    ax.set_ylabel("mean total cost vs LMI switcher [%]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, out.with_suffix(".png"), dpi=110)
    plt.close(fig)
    print("\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
