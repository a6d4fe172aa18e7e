"""Design, load, decision and reproduce timings for the paper's setup, side by side.

Usage: python benchmarks/design_speed.py [--repeats 3] [--skip-cvxpy]

Prints every measurement with its median and writes
benchmarks/results/design_speed.md.  Targets: fresh design of all 8
topologies <= 10 s wall, table load <= 50 ms, one LMISwitcher decision over
all 8 topologies <= 1 ms, `coalenv reproduce` end to end <= 15 s.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from coalenv import DesignOptions, PlatoonConfig  # noqa: E402
from coalenv.atomic import write_text  # noqa: E402
from coalenv.gains import SHIPPED_PATH, GainTable, design_table  # noqa: E402
from coalenv.switching import SwitchingRule, worst_case_bruteforce  # noqa: E402


def median_time(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def cvxpy_design_all(cfg: PlatoonConfig, opt: DesignOptions, table: GainTable) -> None:
    """The three problems of every topology in plain cvxpy (analysis on ``table``'s gains)."""
    from coalenv.reference_cvxpy import analysis_cvxpy, controller_cvxpy, observer_cvxpy

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for m, g in table.items():
            controller_cvxpy(cfg, m, opt)
            observer_cvxpy(cfg, m, opt)
            analysis_cvxpy(cfg, m, g.Kx, g.Ku, g.L, opt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-cvxpy", action="store_true")
    args = ap.parse_args()
    cfg = PlatoonConfig.paper()
    rows: list[tuple[str, str, str, str]] = []

    def row(name: str, med: float, unit: str, target: str, note: str = "") -> None:
        scale = {"s": 1.0, "ms": 1e3, "us": 1e6}[unit]
        print(f"{name:<58} {med * scale:10.3f} {unit}   target {target or '-'}  {note}")
        rows.append((name, f"{med * scale:.3f} {unit}", target, note))

    # 1. fresh design
    d1, _ = median_time(lambda: design_table(cfg, DesignOptions(processes=1)), args.repeats)
    d2, _ = median_time(lambda: design_table(cfg, DesignOptions(processes=2)), args.repeats)
    row("fresh design, 8 topologies, 1 process", d1, "s", "")
    row("fresh design, 8 topologies, 2 processes (default)", d2, "s", "<= 10 s", f"ratio 1p/2p {d1 / d2:.2f}")
    if not args.skip_cvxpy:
        shipped = GainTable.load(SHIPPED_PATH, cfg)
        t0 = time.perf_counter()
        cvxpy_design_all(cfg, DesignOptions(processes=1), shipped)
        tc = time.perf_counter() - t0
        row(
            "plain cvxpy formulation, 8 topologies, 1 process",
            tc,
            "s",
            "",
            f"one run, not a median; ratio cvxpy/direct-1p {tc / d1:.1f}, cvxpy/direct-2p {tc / d2:.1f}",
        )

    # 2. load
    lo, _ = median_time(lambda: GainTable.load(SHIPPED_PATH, cfg), 20)
    row("load the shipped table (with re-verification)", lo, "ms", "<= 50 ms")
    with tempfile.TemporaryDirectory() as tmp:
        cached = Path(tmp) / "gains.npz"
        shutil.copy(SHIPPED_PATH, cached)
        lc, _ = median_time(lambda: GainTable.load(cached, cfg), 20)
        row("load a cached table file (with re-verification)", lc, "ms", "<= 50 ms")

    # 3. one decision
    table = GainTable.load(SHIPPED_PATH, cfg)
    rule = SwitchingRule(table)
    rng = np.random.default_rng(0)
    xhat, u, rho = rng.normal(size=12), rng.normal(size=4), 3.0
    n = 2000
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            rule.choose(xhat, u, rho, 7)
        times.append((time.perf_counter() - t0) / n)
    dec = statistics.median(times)
    hw = rule.half_widths(rho)
    bt, _ = median_time(lambda: [worst_case_bruteforce(table[m].P, xhat, u, hw) for m in table.masks], 10)
    row("switching rule, 8 topologies (split enumeration)", dec, "us", "<= 1000 us")
    from baselines import LMISwitcher
    from coalenv.observation import ObservationLayout

    layout = ObservationLayout.for_config(cfg, 2000)
    pol = LMISwitcher(table, layout)
    obs = layout.encode(xhat, u, rho, 7, 0)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            pol.predict(obs)
        times.append((time.perf_counter() - t0) / n)
    row("LMISwitcher.predict(obs), 8 topologies", statistics.median(times), "us", "<= 1000 us")
    row("plain numpy, 4096 x 28 vertices x 8 topologies", bt, "us", "", f"ratio plain/split {bt / dec:.1f}")

    # 4. reproduce end to end (a fresh interpreter each time)
    exe = shutil.which("coalenv")
    cmd = [exe] if exe else [sys.executable, "-m", "coalenv.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        full = cmd + ["reproduce", "--json", f"{tmp}/r.json", "--plots", f"{tmp}/plots"]
        env = dict(os.environ)
        rp, _ = median_time(lambda: subprocess.run(full, check=True, capture_output=True, env=env), args.repeats)
        row("`coalenv reproduce --json --plots` end to end", rp, "s", "<= 15 s")

    out = ROOT / "benchmarks" / "results" / "design_speed.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Design speed",
        "",
        f"Command: `python benchmarks/design_speed.py --repeats {args.repeats}`"
        + (" --skip-cvxpy" if args.skip_cvxpy else ""),
        "",
        f"Machine: {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}, "
        f"{time.strftime('%Y-%m-%d')}. Medians; ratios are measured in the same run.",
        "",
        "| measurement | median of runs | target | note |",
        "|---|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    write_text(out, "\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
