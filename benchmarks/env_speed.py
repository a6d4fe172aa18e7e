"""Env step rates measured side by side in one run, optionally against an earlier commit.

Usage: python benchmarks/env_speed.py [--repeats 5] [--steps 20000] [--baseline REV]

Measures, as medians over interleaved repeats (each repeat one fresh process per tree):
- `gym.make("coalenv/Platoon-v0")` step rate against `gym.make("CartPole-v1")`, both given
  the action as a numpy integer, as SB3, Tianshou and TorchRL pass it (target >= 1.0x);
- the native vector env with 1024 envs in env-decisions/s, with random topologies
  (target >= 4M/s) and with one topology for every env, its simulation core alone
  (`PlatoonCore.advance` of the 1024 rows, random topologies) and the core's arithmetic alone
  (`coalenv.kernels`: the sort by topology, the products, the quadratic forms, the scatter), so
  that the table shows what the core's rules and the env's observations and infos add;
- the PettingZoo parallel env step rate against Platoon-v0 (target >= 0.5x);
- the memory of 1024 envs (tracemalloc peak, this tree only).

With ``--baseline REV`` the same measurements run on that commit (checked out with
``git worktree`` into a temporary folder), alternating with this tree in the same run, and
the table gives both and their ratio. BLAS runs on one thread. Writes
benchmarks/results/env_speed.md.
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
K = 1024
#: The vector env's parts measured on their own: its simulation core, and the core's arithmetic.
PARTS = (
    ("core_rand", "its core alone (PlatoonCore.advance)"),
    ("kernel_rand", "its arithmetic alone (coalenv.kernels)"),
)


def measure(tree: str, n: int) -> dict[str, float]:
    """One round of every rate, importing coalenv from ``tree``."""
    sys.path.insert(0, tree)
    import gymnasium as gym
    import numpy as np

    import coalenv

    assert Path(coalenv.__file__).resolve().is_relative_to(Path(tree).resolve()), coalenv.__file__

    def single(env, action) -> float:
        env.reset(seed=1)
        t0 = time.perf_counter()
        for _ in range(n):
            _, _, te, tr, _ = env.step(action)
            if te or tr:
                env.reset()
        return n / (time.perf_counter() - t0)

    def parallel(penv) -> float:
        penv.reset(seed=0)
        acts = {a: np.ones(penv.max_degree, dtype=np.int64) for a in penv.possible_agents}
        t0 = time.perf_counter()
        for _ in range(n):
            penv.step(acts)
            if not penv.agents:
                penv.reset()
        return n / (time.perf_counter() - t0)

    def vector(venv, actions) -> float:
        venv.reset(seed=0)
        t0 = time.perf_counter()
        for a in actions:
            venv.step(a)
        return len(actions) * K / (time.perf_counter() - t0)

    out = {
        "ours": single(gym.make("coalenv/Platoon-v0"), np.int64(7)),
        "cart": single(gym.make("CartPole-v1"), np.int64(0)),
        "pz": parallel(coalenv.parallel_env()),
    }
    venv = gym.make_vec("coalenv/Platoon-v0", num_envs=K, vectorization_mode="vector_entry_point")
    rng = np.random.default_rng(0)
    rand = [rng.integers(0, 8, size=K) for _ in range(60)]
    out["vec_rand"] = vector(venv, rand)
    out["vec_one"] = vector(venv, [np.full(K, 7) for _ in range(60)])
    core = getattr(venv.unwrapped, "core", None)  # the simulation core (trees before it have none)
    for key, part in (("core_rand", advance), ("kernel_rand", arithmetic)):
        venv.reset(seed=0)
        try:
            out[key] = part(core, rand)
        except (AttributeError, ImportError, TypeError):
            # a baseline tree without this core or these kernels: its table leaves the part out
            if Path(tree).resolve() == ROOT:
                raise
    return out


def arithmetic(core, masks: list) -> float:
    """The closed-form period's arithmetic alone (`coalenv.kernels`: the sort by topology, one product
    per topology, the quadratic forms, the scatter back), in decisions/s, on the core's rows."""
    from coalenv import kernels

    n, m_all = core.n_xi, core.n_topologies
    _, _, readout_z = kernels.affine_readout_map(core.readout, core.readout_bias, m_all, n)
    fused = kernels.batch_matrices(kernels.period_matrices(core.model, readout_z), n)
    z = kernels.with_one(core.xi)
    width = readout_z.shape[2]
    t0 = time.perf_counter()
    for m in masks:
        kernels.closed_form_period(z, *kernels.sort_by_topology(m, m_all), fused, width)
    return len(masks) * core.num_rows / (time.perf_counter() - t0)


def advance(core, masks: list) -> float:
    """``PlatoonCore.advance`` of every row, in decisions/s: episodes of 20 periods, each from the
    same initial states (so that the states do not decay into subnormal numbers)."""
    x0, xhat0 = core.xi[:, : core.config.n_x].copy(), core.xhat().copy()
    spent = 0.0
    for j in range(0, len(masks), 20):
        core.reset(None, x0, xhat0)
        t0 = time.perf_counter()
        for m in masks[j : j + 20]:
            core.advance(m)
        spent += time.perf_counter() - t0
    return len(masks) * core.num_rows / spent


def memory(tree: str) -> float:
    import tracemalloc

    sys.path.insert(0, tree)
    import gymnasium as gym
    import numpy as np

    import coalenv  # noqa: F401

    rng = np.random.default_rng(0)
    tracemalloc.start()
    venv = gym.make_vec("coalenv/Platoon-v0", num_envs=K, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    for _ in range(25):
        venv.step(rng.integers(0, 8, size=K))
    _, peak = tracemalloc.get_traced_memory()
    return peak / 2**20


def run_worker(tree: str, n: int) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--worker", tree, "--steps", str(n)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tree, check=False)
    if res.returncode != 0:
        raise SystemExit(f"worker on {tree} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--baseline", help="a git revision to measure beside this tree")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--memory", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(args.worker, args.steps)))
        return
    if args.memory:
        print(json.dumps({"mb": memory(args.memory)}))
        return
    trees = {"now": str(ROOT)}
    tmp = None
    if args.baseline:
        tmp = tempfile.mkdtemp(prefix="coalenv-baseline-")
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", tmp, args.baseline], check=True)
        trees = {"before": tmp, **trees}
    try:
        runs: dict[str, list[dict[str, float]]] = {k: [] for k in trees}
        for _ in range(args.repeats):  # interleaved, so that load on the machine hits all alike
            for name, tree in trees.items():
                runs[name].append(run_worker(tree, args.steps))
        cmd = [sys.executable, __file__, "--memory", str(ROOT)]
        mem = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.splitlines()[-1])["mb"]
    finally:
        if tmp is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", tmp], check=False)

    def med(name: str, key: str) -> float:
        return statistics.median(r[key] for r in runs[name])

    def ratio_med(name: str, num: str, den: str) -> float:  # median of per-repeat ratios
        return statistics.median(r[num] / r[den] for r in runs[name])

    rows = []
    for name in trees:
        rows += [
            (name, "Platoon-v0 env.step, numpy int action (gym.make)", f"{med(name, 'ours'):,.0f} steps/s", ""),
            (name, "CartPole-v1 env.step, numpy int action (gym.make)", f"{med(name, 'cart'):,.0f} steps/s", ""),
            (name, "Platoon-v0 / CartPole-v1", f"{ratio_med(name, 'ours', 'cart'):.2f}x", ">= 1.0x"),
            (name, "vector env, 1024 envs, random topologies", f"{med(name, 'vec_rand'):,.0f} decisions/s", ">= 4M/s"),
            (name, "vector env, 1024 envs, one topology", f"{med(name, 'vec_one'):,.0f} decisions/s", ""),
            (name, "PettingZoo parallel env step", f"{med(name, 'pz'):,.0f} steps/s", ""),
            (name, "PettingZoo / Platoon-v0", f"{ratio_med(name, 'pz', 'ours'):.2f}x", ">= 0.5x"),
        ]
        for key, what in PARTS:  # the vector env's parts, where the tree measured them
            if all(key in r for r in runs[name]):
                rows.insert(-2, (name, f"{what}, random topologies", f"{med(name, key):,.0f} decisions/s", ""))
    if "before" in trees:
        for key, what in (("ours", "Platoon-v0 step"), ("vec_rand", "vector env, random"), ("pz", "PettingZoo step")):
            r = statistics.median(a[key] / b[key] for a, b in zip(runs["now"], runs["before"]))
            rows.append(("now / before", f"{what} rate", f"{r:.2f}x", ">= 1.0x (no slow-down)"))
    rows.append(("now", "memory of 1024 envs (tracemalloc peak, build + 25 steps)", f"{mem:.1f} MB", "<= 50 MB"))
    for t, a, b, c in rows:
        print(f"{t:<13} {a:<58} {b:>24}   target {c or '-'}")
    import gymnasium as gym
    import numpy as np

    out = ROOT / "benchmarks" / "results" / "env_speed.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    base = f" --baseline {args.baseline}" if args.baseline else ""
    lines = [
        "# Env speed",
        "",
        f"Command: `python benchmarks/env_speed.py --repeats {args.repeats} --steps {args.steps}{base}`",
        "",
        f"Machine: {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}, "
        f"gymnasium {gym.__version__}, BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}, "
        f"{time.strftime('%Y-%m-%d')}. Medians of {args.repeats} interleaved repeats, one fresh process per tree "
        "and repeat; ratios from the same run" + (f"; `before` is commit {args.baseline}." if args.baseline else "."),
        "",
        "| tree | measurement | median | target |",
        "|---|---|---|---|",
    ]
    lines += [f"| {t} | {a} | {b} | {c} |" for t, a, b, c in rows]
    sys.path.insert(0, str(ROOT))  # this tree's coalenv (the measured trees run in their own processes)
    from coalenv.atomic import write_text

    write_text(out, "\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
