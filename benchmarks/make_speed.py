"""`gym.make` time of named scenarios, each in a fresh process, optionally against earlier commits.

Usage: python benchmarks/make_speed.py [--repeats 3] [--scenarios paper chain6 longlink8] [--baseline REV]...

Each measurement is one fresh Python process that imports gymnasium and coalenv (not timed) and
then times ``gym.make(scenario.gym_id)``: loading the gain table, building the env model of every
topology (`coalenv.simulation.EnvModel`) and the simulation core; then, in the same process, the
scenario's PettingZoo env (`coalenv.scenarios.make_parallel`, the table and model already built:
the adapter alone). The table gives the median and
the fastest wall time and the median CPU time (user + system) of the process over the repeats: on
a shared machine the wall time also counts the waits for a core. With ``--baseline REV``
(repeatable) the same runs on that commit (checked out with ``git worktree`` into a temporary
folder), interleaved with this tree's, and the table gives the ratio. Every tree runs once
untimed first (so that imports read compiled bytecode in every tree alike). BLAS runs on one
thread. Target: the 8-car scenario (``longlink8``, 256 topologies) well under 1 s. Writes
benchmarks/results/make_speed.md.
"""

from __future__ import annotations

import os

for _k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("paper", "chain6", "longlink8")


def measure(tree: str, scenario: str) -> dict[str, float]:
    """One ``gym.make`` of ``scenario`` with coalenv imported from ``tree``."""
    sys.path.insert(0, tree)
    import gymnasium as gym

    import coalenv
    from coalenv import scenarios

    assert Path(coalenv.__file__).resolve().is_relative_to(Path(tree).resolve()), coalenv.__file__
    gym_id = scenarios.get(scenario).gym_id
    t0, c0 = time.perf_counter(), time.process_time()
    env = gym.make(gym_id)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    env.close()
    # then the scenario's PettingZoo env, whose table and model this process already holds
    t0 = time.perf_counter()
    scenarios.make_parallel(scenario)
    return {"wall": wall, "cpu": cpu, "pz": time.perf_counter() - t0}


def bytecode_env() -> dict[str, str]:
    """This process's environment with Python's bytecode cache on, as an installed package has it:
    a shell that sets PYTHONDONTWRITEBYTECODE would otherwise make every fresh process compile the
    modules that `gym.make` imports, and time the compiler."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def run_worker(tree: str, scenario: str) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--worker", tree, "--scenarios", scenario]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tree, check=False, env=bytecode_env())
    if res.returncode != 0:
        raise SystemExit(f"worker on {tree} ({scenario}) failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--baseline", action="append", default=[], help="a git revision to measure beside this tree")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(args.worker, args.scenarios[0])))
        return
    trees: dict[str, str] = {}
    tmps = []
    load_before = os.getloadavg()[0]
    try:
        for rev in args.baseline:
            tmp = tempfile.mkdtemp(prefix="coalenv-baseline-")
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", tmp, rev], check=True)
            tmps.append(tmp)
            trees[rev] = tmp
        trees["now"] = str(ROOT)
        for tree in trees.values():  # untimed: compiles every tree's bytecode
            run_worker(tree, args.scenarios[0])
        runs: dict[tuple[str, str], list[dict[str, float]]] = {(s, t): [] for s in args.scenarios for t in trees}
        for _ in range(args.repeats):  # interleaved, so that load on the machine hits all alike
            for s in args.scenarios:
                for name, tree in trees.items():
                    runs[s, name].append(run_worker(tree, s))
    finally:
        for tmp in tmps:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", tmp], check=False)

    load_after = os.getloadavg()[0]

    def med(s: str, name: str, key: str) -> float:
        return statistics.median(r[key] for r in runs[s, name])

    rows = []
    for s in args.scenarios:
        for name in trees:
            ratio = ""
            if name != "now":  # median of the per-repeat ratios of the wall times
                pairs = zip(runs[s, "now"], runs[s, name])
                ratio = f"{statistics.median(b['wall'] / a['wall'] for a, b in pairs):.1f}x"
            target = "< 1 s" if s == "longlink8" and name == "now" else ""
            fastest = f"{min(r['wall'] for r in runs[s, name]):.3f} s"
            pz = f"{med(s, name, 'pz'):.3f} s"
            rows.append(
                (s, name, f"{med(s, name, 'wall'):.3f} s", fastest, f"{med(s, name, 'cpu'):.3f} s", ratio, pz, target)
            )
    head = ("scenario", "tree", "gym.make wall", "fastest", "CPU (user + sys)", "tree / now", "then PZ", "target")
    for r in (head, *rows):
        print(f"{r[0]:<10} {r[1]:<10} {r[2]:>14} {r[3]:>9} {r[4]:>17} {r[5]:>11} {r[6]:>9}   {r[7]}")
    import gymnasium as gym
    import numpy as np

    out = ROOT / "benchmarks" / "results" / "make_speed.md"
    flags = f"--repeats {args.repeats} --scenarios {' '.join(args.scenarios)}" + "".join(
        f" --baseline {rev}" for rev in args.baseline
    )
    lines = [
        "# gym.make speed",
        "",
        f"Command: `python benchmarks/make_speed.py {flags}`",
        "",
        f"Machine: {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}, "
        f"gymnasium {gym.__version__}, BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}, "
        f"{time.strftime('%Y-%m-%d')}. Medians of {args.repeats} interleaved repeats, one fresh process per "
        "tree, scenario and repeat, with the bytecode cache on (as an installed package has it; one untimed "
        "process per tree first), timing `gym.make` only (imports excluded), then the scenario's PettingZoo "
        "env in the same process (`coalenv.scenarios.make_parallel`: the table and the env model already "
        "built, so the PettingZoo adapter alone); the ratio is the median of "
        "the per-repeat ratios of the wall times"
        + (f"; the baseline trees are commits {', '.join(args.baseline)}" if args.baseline else "")
        + f". Load average (1 min) before / after: {load_before:.2f} / {load_after:.2f}.",
        "",
        "| scenario | tree | gym.make wall | fastest wall | CPU (user + sys) | tree / now (wall) "
        "| then its PettingZoo env (wall) | target |",
        "|---|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {' | '.join(r)} |" for r in rows]
    sys.path.insert(0, str(ROOT))  # this tree's coalenv (the measured trees run in their own processes)
    from coalenv.atomic import write_text

    write_text(out, "\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
