"""What the named scenarios' values do: the classical policies' costs on each, and on the values considered.

Usage: python benchmarks/scenario_values.py [--episodes 8] [--no-bounds]

For every scenario of `coalenv.scenarios` (and a few alternative values of
its parameters, marked "considered"), the mean total cost of an episode
(random initial states, seeds 0..episodes-1, the same for every policy and
row) under the LMI switcher, every link on, and no links, the LMI
switcher's mean communication cost, and the free perfect-information bound
(`coalenv.bounds.hindsight_bound`: the cheapest schedule of each episode,
known in hindsight), which measures the room a switching policy has. docs/choices.md ("Named scenarios")
cites it. Writes benchmarks/results/scenario_values.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from baselines import FixedTopology, LMISwitcher  # noqa: E402
from coalenv import scenarios  # noqa: E402
from coalenv.bounds import hindsight_bound  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "scenario_values.md"
#: The exact search is not run beyond this many cars: at N = 8 (longlink8, 256 topologies) 8 episodes
#: did not finish in 15 minutes on this machine.
BOUNDS_MAX_CARS = 6

#: Values weighed against the chosen ones: (row label, scenario it varies, option overrides).
CONSIDERED = [
    ("noisy, 0.01 / 0.02", "noisy", {"process_noise": 0.01, "measurement_noise": 0.02}),
    ("noisy, 0.05 / 0.1", "noisy", {"process_noise": 0.05, "measurement_noise": 0.1}),
    ("brake, 2 m/s²", "brake", {"leader_amplitude": 2.0}),
    ("brake, 5 m/s²", "brake", {"leader_amplitude": 5.0}),
    ("lossy, p = 0.5", "lossy", {"link_loss": 0.5}),
    ("bursty, mean outage 10", "bursty", {"link_burst": 10.0}),
]


def episode_costs(env, policy, seeds) -> tuple[float, float]:
    """Mean total and mean communication cost of ``policy`` over one episode per seed."""
    totals, comms = [], []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        total = comm = 0.0
        done = False
        while not done:
            action, _ = policy.predict(obs)
            obs, _, terminated, truncated, info = env.step(action)
            total += info["cost_total"]
            comm += info["cost_comm"]
            done = terminated or truncated
        totals.append(total)
        comms.append(comm)
    return float(np.mean(totals)), float(np.mean(comms))


def row(label: str, name: str, overrides: dict, seeds, bounds: bool) -> str:
    env = scenarios.make(name, **overrides)
    lmi, lmi_comm = episode_costs(env, LMISwitcher.from_env(env), seeds)
    full, _ = episode_costs(env, FixedTopology.from_env(env, "centralized"), seeds)
    none, _ = episode_costs(env, FixedTopology.from_env(env, 0), seeds)
    cells = f"| {label} | {lmi:.0f} | {lmi_comm:.0f} | {full:.0f} | {none:.0f} | {100 * (lmi / none - 1):+.1f} % |"
    said = f"{label}: lmi {lmi:.0f} (comm {lmi_comm:.0f}), all links {full:.0f}, no links {none:.0f}"
    if bounds and env.unwrapped.config.n_cars > BOUNDS_MAX_CARS:
        cells += " n/a | n/a | n/a | not run |"
    elif bounds:
        t0 = time.perf_counter()
        table = env.unwrapped.gain_table
        found = [hindsight_bound(table, env.unwrapped.options, seed) for seed in seeds]
        free = float(np.mean([b.cost for b in found]))
        gap = max(b.gap for b in found)
        took = time.perf_counter() - t0
        cells += f" {free:.0f} | {100 * (free / lmi - 1):+.1f} % | {100 * gap:.2f} % | {took:.0f} s |"
        said += f", free bound {free:.0f} ({100 * (free / lmi - 1):+.1f} %)"
    print(said, flush=True)
    return cells


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--no-bounds", action="store_true", help="without the free bound's columns")
    args = ap.parse_args()
    bounds = not args.no_bounds
    seeds = range(args.episodes)
    t0 = time.perf_counter()
    rows = [row(s.name, s.name, {}, seeds, bounds) for s in scenarios.SCENARIOS.values()]
    rows += [row(f"{label} (considered)", name, kw, seeds, bounds) for label, name, kw in CONSIDERED]
    lines = [
        "# The named scenarios under the classical policies",
        "",
        f"Measured {time.strftime('%Y-%m-%d')} with `python benchmarks/scenario_values.py --episodes {args.episodes}"
        + (" --no-bounds" if not bounds else "")
        + "` "
        f"({time.perf_counter() - t0:.0f} s on {os.cpu_count()} cores): mean total cost of one 20 s episode "
        f"(random initial states, seeds 0..{args.episodes - 1}, the same for every policy and row). "
        "LMI: the paper's switcher (`LMISwitcher`, `worst_case='auto'`); all links / no links: fixed topologies. "
        "Rows marked *considered* vary one value of the scenario above them."
        + (
            " Free bound: the mean cost of each episode's cheapest schedule in hindsight "
            "(`coalenv.bounds.hindsight_bound`), its distance to the LMI switcher, the largest gap "
            "between schedule and proven lower bound, and the time the bounds of the row took; not run "
            f"beyond N = {BOUNDS_MAX_CARS} (at N = 8, 8 episodes of the exact search did not finish in 15 min)."
            if bounds
            else ""
        ),
        "",
        "| scenario | LMI switcher | its comm cost | all links | no links | LMI vs no links |"
        + (" free bound | bound vs LMI | largest gap | bound time |" if bounds else ""),
        "|---|---|---|---|---|---|" + ("---|---|---|---|" if bounds else ""),
        *rows,
    ]
    OUT.write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
