"""Train learned switchers for several seeds and compare them with the classical policies.

Usage:
    python benchmarks/compare_policies.py [--seeds 0 1 2] [--timesteps 300000] [--episodes 100]
        [--algos ppo,a2c,dqn] [--shielded-timesteps 150000] [--ma-timesteps 300000] [--skip-train]

Every run trains with `agents.train.train` into benchmarks/runs/ (not committed) and every
policy is scored by `agents.evaluate.evaluate` on the same 100 held-out initial conditions
(seed 0 of the held-out stream). Writes benchmarks/results/compare_policies.md and .json.
Targets: PPO trained in <= 10 min beats the LMI switcher's mean total cost by >= 3 % with the
paired 95 % CI excluding zero, for each of 3 seeds; PPO trains at >= 3000 env-steps/s.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shutil
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.common import RunConfig  # noqa: E402
from agents.evaluate import evaluate, markdown_table  # noqa: E402
from agents.train import train  # noqa: E402
from coalenv.atomic import write_json, write_text  # noqa: E402


def _done(out: Path, steps: int) -> bool:
    """A finished run of ``steps`` steps is already in ``out``."""
    import yaml

    try:
        args = yaml.safe_load((out / "args.yml").read_text())
    except OSError:
        return False
    return (out / "model.zip").exists() and (out / "train_time.txt").exists() and args.get("timesteps") == steps


def run_name(algo: str, env_id: str, seed: int) -> str:
    return f"{algo}__{env_id.split('/')[1]}__{seed}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--timesteps", type=int, default=300_000)
    ap.add_argument("--shielded-timesteps", type=int, default=150_000)
    ap.add_argument("--ma-timesteps", type=int, default=1_200_000, help="VecEnv slot-steps: one per car")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--algos", default="ppo,a2c,dqn")
    ap.add_argument("--runs", default=str(ROOT / "benchmarks" / "runs"))
    ap.add_argument("--skip-train", action="store_true", help="evaluate the runs already in --runs")
    ap.add_argument("--retrain", action="store_true", help="retrain runs that already have a model for these steps")
    args = ap.parse_args()
    runs = Path(args.runs)
    plan = [(a, "coalenv/Platoon-v0", args.timesteps) for a in args.algos.split(",") if a]
    if args.shielded_timesteps:
        plan.append(("ppo", "coalenv/PlatoonShielded-v0", args.shielded_timesteps))
    if args.ma_timesteps:
        plan.append(("ppo", "coalenv/PlatoonMA-v1", args.ma_timesteps))
    train_info: dict[str, dict] = {}
    for algo, env_id, steps in plan:
        for seed in args.seeds:
            name = run_name(algo, env_id, seed)
            out = runs / name
            if not args.skip_train and not args.retrain and _done(out, steps):
                print(f"kept {name}: already trained for {steps} steps", flush=True)
            elif not args.skip_train:
                shutil.rmtree(out, ignore_errors=True)  # a fresh run, no stale checkpoints
                t0 = time.perf_counter()
                train(
                    algo,
                    env_id,
                    steps,
                    seed,
                    out,
                    progress=False,
                    eval_freq=50_000,
                    checkpoint_freq=100_000,
                    argv=["python", "benchmarks/compare_policies.py", *sys.argv[1:]],
                )
                wall = time.perf_counter() - t0
                print(f"trained {name}: {steps} steps in {wall:.1f} s", flush=True)
            text = (out / "train_time.txt").read_text()
            fps = float(re.search(r"\(([\d.]+) env-steps/s\)", text).group(1))
            secs = float(re.search(r"in ([\d.]+) s", text).group(1))
            train_info[name] = {"algo": algo, "env": env_id, "seed": seed, "steps": steps, "train_s": secs, "fps": fps}
    names = ["lmi", "centralized", "decentralized", "random", "oracle"] + [str(runs / n) for n in train_info]
    t0 = time.perf_counter()
    doc = evaluate(names, RunConfig(), episodes=args.episodes, seed=0)
    eval_s = time.perf_counter() - t0
    pol = doc["policies"]
    label_of = {f"{i['algo']}:{n}": n for n, i in train_info.items()}

    # group learned runs by (algo, env): mean ± std across seeds of the per-seed mean cost
    groups: dict[str, list[str]] = {}
    for label, n in label_of.items():
        i = train_info[n]
        key = f"{i['algo']} on {i['env'].split('/')[1]}"
        groups.setdefault(key, []).append(label)
    lines = [
        "# Learned switchers against the LMI switcher",
        "",
        f"Command: `python benchmarks/compare_policies.py --seeds {' '.join(map(str, args.seeds))} "
        f"--timesteps {args.timesteps} --shielded-timesteps {args.shielded_timesteps} "
        f"--ma-timesteps {args.ma_timesteps} --episodes {args.episodes} --algos {args.algos}`",
        "",
        f"Machine: {os.cpu_count()} cores, Python {platform.python_version()}, {time.strftime('%Y-%m-%d')}; "
        f"one torch thread per run; evaluation of all policies took {eval_s:.0f} s. "
        f"Every policy ran on the same {doc['episodes']} held-out initial conditions "
        "(`agents.common.heldout_initial_states`, seed 0).",
        "",
        "## Per algorithm, across seeds",
        "",
        "| policy | seeds | mean total cost (mean ± std across seeds) | vs LMI (mean across seeds) "
        "| seeds with paired 95 % CI below -3 % ... below 0 | train time per seed | env-steps/s |",
        "|---|---|---|---|---|---|---|",
    ]
    lmi_mean = pol["lmi"]["total"]["mean"]
    for name in ("lmi", "oracle", "decentralized", "centralized", "random"):
        e = pol[name]
        lines.append(
            f"| {name} | - | {e['total']['mean']:.1f} | {100 * (e['total']['mean'] / lmi_mean - 1):+.2f} % "
            "| - | - | - |"
        )
    summary = {}
    for key, labels in groups.items():
        means = [pol[lb]["total"]["mean"] for lb in labels]
        rel = [pol[lb]["vs_lmi"]["relative"] for lb in labels]
        ci_hi = [pol[lb]["vs_lmi"]["ci95"][1] for lb in labels]
        beats3 = sum(r <= -0.03 and hi < 0 for r, hi in zip(rel, ci_hi))
        beats0 = sum(hi < 0 for hi in ci_hi)
        times = [train_info[label_of[lb]]["train_s"] for lb in labels]
        fps = [train_info[label_of[lb]]["fps"] for lb in labels]
        sd = statistics.stdev(means) if len(means) > 1 else 0.0
        lines.append(
            f"| {key} | {len(labels)} | {statistics.mean(means):.1f} ± {sd:.1f} | "
            f"{100 * statistics.mean(rel):+.2f} % | {beats3} ... {beats0} of {len(labels)} | "
            f"{statistics.mean(times):.0f} s | {statistics.mean(fps):.0f} |"
        )
        summary[key] = {
            "seeds": len(labels),
            "mean_total": means,
            "vs_lmi_relative": rel,
            "ci95_high": ci_hi,
            "train_s": times,
            "fps": fps,
        }
    lines += ["", "## Every policy and run", "", markdown_table(doc), ""]
    out = ROOT / "benchmarks" / "results" / "compare_policies.md"
    write_text(out, "\n".join(lines) + "\n")
    slim = {n: {k: v for k, v in e.items() if k != "per_episode"} for n, e in pol.items()}
    write_json(out.with_suffix(".json"), {"groups": summary, "policies": slim, "train": train_info})
    print("\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
