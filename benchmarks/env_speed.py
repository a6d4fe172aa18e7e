"""Env step rates measured side by side in one run (issue 3).

Usage: python benchmarks/env_speed.py [--repeats 5]

Measures, as medians over repeats:
- `gym.make("coalenv/Platoon-v0")` step rate against `gym.make("CartPole-v1")`
  (target >= 1.0x, although one of our steps is 100 plant steps);
- the native vector env with 1024 envs in env-decisions/s (target >= 2M/s),
  with random topologies and with one topology for every env;
- the PettingZoo parallel env step rate against Platoon-v0 (target >= 0.5x);
- the memory of 1024 envs (target <= 50 MB), by tracemalloc.

BLAS runs on one thread (set before numpy is imported), as the project's
machines are shared; the result file says so.  Writes benchmarks/results/env_speed.md.
"""

from __future__ import annotations

import os

for _k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import coalenv  # noqa: E402, F401  (registers the env)


def single_rate(env, action, n: int) -> float:
    env.reset(seed=1)
    t0 = time.perf_counter()
    for _ in range(n):
        _, _, te, tr, _ = env.step(action)
        if te or tr:
            env.reset()
    return n / (time.perf_counter() - t0)


def vector_rate(venv, actions: list, k: int) -> float:
    venv.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        venv.step(a)
    return len(actions) * k / (time.perf_counter() - t0)


def parallel_rate(penv, n: int) -> float:
    penv.reset(seed=0)
    acts = {a: np.ones(penv.max_degree, dtype=np.int64) for a in penv.possible_agents}
    t0 = time.perf_counter()
    for _ in range(n):
        penv.step(acts)
        if not penv.agents:
            penv.reset()
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    n, reps = args.steps, args.repeats
    ours = gym.make("coalenv/Platoon-v0")
    cart = gym.make("CartPole-v1")
    penv = coalenv.parallel_env()
    r_ours, r_cart, r_par = [], [], []
    for _ in range(reps):  # interleaved, so that load on the machine hits all alike
        r_ours.append(single_rate(ours, 7, n))
        r_cart.append(single_rate(cart, 0, n))
        r_par.append(parallel_rate(penv, n))
    m_ours, m_cart, m_par = (statistics.median(x) for x in (r_ours, r_cart, r_par))

    k = 1024
    venv = gym.make_vec("coalenv/Platoon-v0", num_envs=k, vectorization_mode="vector_entry_point")
    rng = np.random.default_rng(0)
    rand_actions = [rng.integers(0, 8, size=k) for _ in range(60)]
    one_actions = [np.full(k, 7) for _ in range(60)]
    m_vec_rand = statistics.median(vector_rate(venv, rand_actions, k) for _ in range(reps))
    m_vec_one = statistics.median(vector_rate(venv, one_actions, k) for _ in range(reps))

    tracemalloc.start()
    venv2 = gym.make_vec("coalenv/Platoon-v0", num_envs=k, vectorization_mode="vector_entry_point")
    venv2.reset(seed=0)
    for a in rand_actions[:25]:
        venv2.step(a)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    rows = [
        ("Platoon-v0 env.step (gym.make)", f"{m_ours:,.0f} steps/s", ""),
        ("CartPole-v1 env.step (gym.make)", f"{m_cart:,.0f} steps/s", ""),
        ("Platoon-v0 / CartPole-v1", f"{m_ours / m_cart:.2f}x", ">= 1.0x"),
        ("vector env, 1024 envs, random topologies", f"{m_vec_rand:,.0f} decisions/s", ">= 2,000,000/s"),
        ("vector env, 1024 envs, one topology", f"{m_vec_one:,.0f} decisions/s", ">= 2,000,000/s"),
        ("PettingZoo parallel env step", f"{m_par:,.0f} steps/s", ""),
        ("PettingZoo / Platoon-v0", f"{m_par / m_ours:.2f}x", ">= 0.5x"),
        ("memory of 1024 envs (tracemalloc peak, build + 25 steps)", f"{peak / 2**20:.1f} MB", "<= 50 MB"),
    ]
    for a, b, c in rows:
        print(f"{a:<58} {b:>24}   target {c or '-'}")
    out = ROOT / "benchmarks" / "results" / "env_speed.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Env speed (issue 3)",
        "",
        f"Command: `python benchmarks/env_speed.py --repeats {reps} --steps {n}`",
        "",
        f"Machine: {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}, "
        f"gymnasium {gym.__version__}, BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}, "
        f"{time.strftime('%Y-%m-%d')}. Medians of {reps} interleaved repeats; ratios from the same run.",
        "",
        "| measurement | median | target |",
        "|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
