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
is verified in numpy, and is saved deflated and stacked (`GainTable.save`). Its design time is kept in the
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
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402

from coalenv import DesignOptions  # noqa: E402
from coalenv.gains import DATA_DIR, SHIPPED_PATH, GainTable, design_table, fingerprint  # noqa: E402
from coalenv.scenarios import SCENARIOS, Scenario  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "scenario_tables.md"
TARGET_MS = 50.0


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
    """Design ``base``'s table from scratch, verify it, and save it deflated to its shipped file."""
    path = table_file(base)
    print(f"designing {base.name}: N={base.config.n_cars}, {base.config.n_links} links ...", flush=True)
    table = design_table(base.config, DesignOptions())
    print(f"  {len(table)} certified, {len(table.dropped)} dropped, {table.design_time:.1f} s", flush=True)
    tmp = path.with_name(path.name + ".tmp")  # not *.npz: never taken for a shipped table
    if base.name == "paper":  # the file `coalenv design --out` writes
        table.save(tmp)
    else:
        table.save(tmp, compress=True, stacked=True)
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
print(1e3 * dt)
"""


def fresh_process_ms(name: str, repeats: int) -> float:
    """Median over ``repeats`` fresh processes of one ``gain_table()`` call after ``import coalenv``."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    times = []
    for _ in range(repeats):
        out = subprocess.run(
            [sys.executable, "-c", FRESH.format(root=str(ROOT), name=name)],
            capture_output=True,
            text=True,
            check=True,
            env=env,
            cwd=ROOT,
        )
        times.append(float(out.stdout.strip().splitlines()[-1]))
    return statistics.median(times)


def measure(repeats: int) -> list[dict]:
    rows = []
    for group in groups().values():
        base = group[0]
        path = base.table_path
        row = {"group": group, "base": base, "path": path}
        if path is not None:
            meta_table = GainTable.load(path, verify=False)
            row.update(
                size_kb=path.stat().st_size / 1e3,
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
                fresh = fresh_process_ms(s.name, max(3, repeats // 3))

                def make(s=s):
                    gym.make(s.gym_id).close()

                make()
                row["loads"][s.name] = (in_proc, fresh, median_ms(make, max(3, repeats // 3)))
                print(f"{s.name}: load {in_proc:.1f} ms, fresh process {fresh:.1f} ms", flush=True)
        rows.append(row)
    return rows


def write(rows: list[dict], cmd: str) -> None:
    lines = [
        "# Shipped gain tables of the named scenarios",
        "",
        f"Measured {time.strftime('%Y-%m-%d')} on {os.cpu_count()} cores "
        f"({platform.processor() or platform.machine()}, Python {platform.python_version()}, one BLAS thread) "
        f"with `{cmd}`. "
        "Each table is designed once from scratch (no design cache, `DesignOptions()`: 2 worker processes) "
        "and verified in numpy before it is written; scenarios that differ only in fields the design does not "
        "read share one table (`GainTable.with_config`). The design time is the one stored in the file.",
        "",
        "| table file | scenarios | N | links | topologies | certified | design [s] | file [kB] | "
        "verify on load [ms] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    total = 0.0
    for r in rows:
        base, group = r["base"], r["group"]
        cfg = base.config
        names = ", ".join(s.name for s in group)
        if r["path"] is None:
            lines.append(
                f"| (designed once, cached) | {names} | {cfg.n_cars} | {cfg.n_links} | {1 << cfg.n_links} "
                "| - | - | - | - |"
            )
            continue
        total += r["size_kb"]
        lines.append(
            f"| `coalenv/data/{r['path'].name}` | {names} | {cfg.n_cars} | {cfg.n_links} | {1 << cfg.n_links} | "
            f"{r['certified']} | {r['design_s']:.1f} | {r['size_kb']:.0f} | {r['verify_ms']:.0f} |"
        )
    lines += [
        "",
        f"Shipped files in all: {total / 1e3:.2f} MB (the N >= 4 scenario tables are saved deflated; "
        "`paper_gains.npz` is the file `coalenv design` writes).",
        "",
        "`verify on load`: one `GainTable.load(path, config)` that re-verifies every topology in numpy; "
        "a shipped table is loaded without it (its sha256 checksum is checked instead).",
        "",
        f"## Load times (target <= {TARGET_MS:.0f} ms, no solver run)",
        "",
        "`gain_table()` is `design_gains(scenario.config)`: it finds the shipped file by fingerprint, checks its "
        "checksum and re-targets it to the scenario's config. In-process: median of repeated calls in one process; "
        "fresh process: median over fresh processes of the first call after `import coalenv`; `gym.make`: median "
        "of `gym.make(scenario.gym_id)` (the env's construction, table load included).",
        "",
        "| scenario | Gymnasium id | table | in-process [ms] | fresh process [ms] | gym.make [ms] | <= 50 ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for s in r["group"]:
            if r["path"] is None:
                lines.append(f"| {s.name} | `{s.gym_id}` | designed once | - | - | - | - |")
                continue
            a, b, c = r["loads"][s.name]
            ok = "yes" if max(a, b) <= TARGET_MS else "no"
            lines.append(f"| {s.name} | `{s.gym_id}` | `{r['path'].name}` | {a:.1f} | {b:.1f} | {c:.0f} | {ok} |")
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
    write(measure(args.repeats), cmd)


if __name__ == "__main__":
    main()
