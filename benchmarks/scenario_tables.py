"""Regenerate the shipped gain tables of the named scenarios; measure their sizes and load times.

Usage:
    python benchmarks/scenario_tables.py                      # design the missing tables, then measure
    python benchmarks/scenario_tables.py --design hetero,chain6  # design these anew (overwrites the files)
    python benchmarks/scenario_tables.py --measure-only       # only measure the shipped files

Scenarios that share their design fields (they differ only in ``link_cost``,
``kappa_steps``, ``period_steps`` or the env options) share one table: the
first scenario of each group in `coalenv.scenarios.SCENARIOS` names its file,
``coalenv/data/<name>_gains.npz`` (the paper's is ``paper_gains.npz``, written by
``coalenv design``; it is only redesigned when asked by name). A design runs
from scratch (no design cache) with `DesignOptions()` (2 worker processes),
is verified in numpy, and is saved stacked (`GainTable.save(stacked=True)`: one array per gain
over all topologies, exact zeros left out). Its design time is kept in the
file, so the results table can be rewritten from the files alone.

Load times: the median of ``--repeats`` calls of ``scenario.gain_table()``
(`design_gains`: finds the shipped file, checks its checksum, re-targets it
with ``with_config``) in this process, the same in a fresh process (one call
after ``import coalenv``), and the median of ``gym.make(scenario.gym_id)``
(the env's construction, table included). Target: a shipped scenario's table
loads in <= 50 ms with no solver run. Writes benchmarks/results/scenario_tables.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402

from coalenv import DesignOptions  # noqa: E402
from coalenv.gains import DATA_DIR, SHIPPED_PATH, GainTable, design_table, fingerprint  # noqa: E402
from coalenv.scenarios import SCENARIOS, Scenario  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "scenario_tables.md"
TARGET_MS = 50.0
LOADS: list[float] = []  # 1-minute load average before and after the load measurements


def groups() -> dict[str, list[Scenario]]:
    """The scenarios by table fingerprint, in registry order."""
    out: dict[str, list[Scenario]] = {}
    for s in SCENARIOS.values():
        out.setdefault(fingerprint(s.config, DesignOptions()), []).append(s)
    return out


def table_file(base: Scenario) -> Path:
    """The shipped file of the table whose group ``base`` heads."""
    return SHIPPED_PATH if base.name == "paper" else DATA_DIR / f"{base.name}_gains.npz"


def design(base: Scenario) -> None:
    """Design ``base``'s table from scratch, verify it, and save it to its shipped file."""
    path = table_file(base)
    print(f"designing {base.name}: N={base.config.n_cars}, {base.config.n_links} links ...", flush=True)
    table = design_table(base.config, DesignOptions())
    print(f"  {len(table)} certified, {len(table.dropped)} dropped, {table.design_time:.1f} s", flush=True)
    tmp = path.with_name(path.name + ".tmp")  # not *.npz: never taken for a shipped table
    table.save(tmp, stacked=base.name != "paper")  # the paper's: the layout `coalenv design --out` writes
    GainTable.load(tmp, base.config, require_checksum=True)  # verifies every topology in numpy
    os.replace(tmp, path)
    print(f"  wrote {path} ({path.stat().st_size / 1e3:.0f} kB)", flush=True)


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


FRESH = """
import sys, time
sys.path.insert(0, {root!r})
import coalenv
from coalenv.scenarios import get
s = get({name!r})
t0 = time.perf_counter()
table = s.gain_table()
dt = time.perf_counter() - t0
assert table.source == "shipped", table.source
if {make!r}:
    import gymnasium as gym
    t0 = time.perf_counter()
    gym.make(s.gym_id)
    dt = time.perf_counter() - t0
print(1e3 * dt)
"""


def fresh_process_ms(name: str, repeats: int, make: bool = False) -> float:
    """Median over ``repeats`` fresh processes of the first ``gain_table()`` call after ``import coalenv``,
    or with ``make`` of the first ``gym.make`` after it (which builds the env's model of the table)."""
    # the bytecode cache on, as an installed package has it (a shell may set PYTHONDONTWRITEBYTECODE,
    # and every fresh process would then time the compiler); one untimed process fills it
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(ROOT)
    times = []
    for i in range(repeats + 1):
        out = subprocess.run(
            [sys.executable, "-c", FRESH.format(root=str(ROOT), name=name, make=make)],
            capture_output=True,
            text=True,
            check=True,
            env=env,
            cwd=ROOT,
        )
        if i:
            times.append(float(out.stdout.strip().splitlines()[-1]))
    return statistics.median(times)


def measure(repeats: int) -> list[dict]:
    rows = []
    LOADS.append(os.getloadavg()[0])
    for group in groups().values():
        base = group[0]
        path = base.table_path
        row = {"group": group, "base": base, "path": path}
        if path is not None:
            meta_table = GainTable.load(path, verify=False)
            row.update(
                size_kb=path.stat().st_size / 1e3,
                deflated_kb=len(zlib.compress(path.read_bytes(), 6)) / 1e3,  # as a wheel (a zip) stores it
                certified=len(meta_table),
                dropped=dict(meta_table.dropped),
                design_s=meta_table.design_time,
            )
            t0 = time.perf_counter()
            GainTable.load(path, base.config)
            row["verify_ms"] = 1e3 * (time.perf_counter() - t0)
            row["loads"] = {}
            for s in group:
                s.gain_table()  # warm the shipped-file index once
                in_proc = median_ms(s.gain_table, repeats)
                fresh = fresh_process_ms(s.name, fresh_repeats(repeats))
                fresh_make = fresh_process_ms(s.name, 3, make=True)

                def make(s=s):
                    gym.make(s.gym_id).close()

                make()  # builds the env's model of the table, cached for the process
                made = median_ms(make, max(3, repeats // 3))
                row["loads"][s.name] = (in_proc, fresh, made, fresh_make)
                print(
                    f"{s.name}: load {in_proc:.1f} ms, fresh process {fresh:.1f} ms, gym.make {made:.0f} ms "
                    f"(first in a process {fresh_make:.0f} ms)",
                    flush=True,
                )
        rows.append(row)
    LOADS.append(os.getloadavg()[0])
    return rows


def fresh_repeats(repeats: int) -> int:
    return max(3, repeats // 2)


def write(rows: list[dict], cmd: str, repeats: int) -> None:
    lines = [
        "# Shipped gain tables of the named scenarios",
        "",
        f"Measured {time.strftime('%Y-%m-%d')} on {os.cpu_count()} cores "
        f"({platform.processor() or platform.machine()}, Python {platform.python_version()}, one BLAS thread) "
        f"with `{cmd}`. "
        "Each table is designed once from scratch (no design cache, `DesignOptions()`: 2 worker processes) "
        "and verified in numpy before it is written; scenarios that differ only in fields the design does not "
        "read share one table (`GainTable.with_config`). The design time is the one stored in the file: the wall "
        "time when it was designed, which depends on what else ran on the machine then.",
        "",
        "| table file | scenarios | N | links | topologies | certified | design [s] | file [kB] | "
        "deflated [kB] | verify on load [ms] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    total = deflated = 0.0
    for r in rows:
        base, group = r["base"], r["group"]
        cfg = base.config
        names = ", ".join(s.name for s in group)
        if r["path"] is None:
            lines.append(
                f"| (designed once, cached) | {names} | {cfg.n_cars} | {cfg.n_links} | {1 << cfg.n_links} "
                "| - | - | - | - | - |"
            )
            continue
        total += r["size_kb"]
        deflated += r["deflated_kb"]
        lines.append(
            f"| `coalenv/data/{r['path'].name}` | {names} | {cfg.n_cars} | {cfg.n_links} | {1 << cfg.n_links} | "
            f"{r['certified']} | {r['design_s']:.1f} | {r['size_kb']:.0f} | {r['deflated_kb']:.0f} | "
            f"{r['verify_ms']:.0f} |"
        )
    lines += [
        "",
        f"Shipped files in all: {total / 1e3:.2f} MB, {deflated / 1e3:.2f} MB deflated (zlib level 6, as a wheel "
        "stores them). The scenario tables are stacked, without their exact zeros; "
        "`paper_gains.npz` is the file `coalenv design` writes, five arrays per topology.",
        "",
        "`verify on load`: one `GainTable.load(path, config)` that re-verifies every topology in numpy; "
        "a shipped table is loaded without it (its sha256 checksum is checked instead).",
        "",
        f"## Load times (target <= {TARGET_MS:.0f} ms, no solver run)",
        "",
        "`gain_table()` is `design_gains(scenario.config)`: it finds the shipped file by fingerprint, checks its "
        "checksum and re-targets it to the scenario's config. In-process: median of repeated calls in one "
        f"process; fresh process: median over {fresh_repeats(repeats)} fresh processes of the first call after "
        "`import coalenv`, with the bytecode cache on (as an installed package has it; one untimed process "
        "first); `gym.make`: median of `gym.make(scenario.gym_id)` (the env's construction, table load "
        "included) once the process has built the env's model of the table (`coalenv.simulation.EnvModel`, "
        "cached per table); first `gym.make`: the first one in a fresh process (after a `gain_table()` call), "
        "which builds it, median of 3 processes. The last column is the target, on the table load. "
        f"Load average (1 min) before / after these measurements: {LOADS[0]:.1f} / {LOADS[-1]:.1f} "
        f"on {os.cpu_count()} cores.",
        "",
        "| scenario | Gymnasium id | table | in-process [ms] | fresh process [ms] | gym.make [ms] | "
        "first gym.make [ms] | load <= 50 ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for s in r["group"]:
            if r["path"] is None:
                lines.append(f"| {s.name} | `{s.gym_id}` | designed once | - | - | - | - | - |")
                continue
            a, b, c, d = r["loads"][s.name]
            ok = "yes" if max(a, b) <= TARGET_MS else "no"
            lines.append(
                f"| {s.name} | `{s.gym_id}` | `{r['path'].name}` | {a:.1f} | {b:.1f} | {c:.0f} | {d:.0f} | {ok} |"
            )
    dropped = [(r["base"].name, m, why) for r in rows if r["path"] is not None for m, why in r["dropped"].items()]
    if dropped:
        lines += ["", "Dropped topologies (reason kept, never used):"]
        lines += [f"- {name}, mask {m}: {why}" for name, m, why in dropped]
    OUT.write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--design", default="", help="comma-separated scenario names whose tables to design anew")
    ap.add_argument("--measure-only", action="store_true", help="design nothing; measure the shipped files")
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    wanted = {n.strip() for n in args.design.split(",") if n.strip()}
    for group in groups().values():
        base = group[0]
        if args.measure_only:
            continue
        if wanted & {s.name for s in group} or (not wanted and base.table_path is None):
            design(base)
    cmd = "python benchmarks/scenario_tables.py" + (f" --design {args.design}" if wanted else "")
    if args.measure_only:
        cmd = "python benchmarks/scenario_tables.py --measure-only"
    write(measure(args.repeats), cmd, args.repeats)


if __name__ == "__main__":
    main()
