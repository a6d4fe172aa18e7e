"""The scenario suite: one `coalenv sweep` of benchmarks/sweeps/suite.yml on Ray, and its table.

Usage:
    python benchmarks/suite.py [--quick] [--workers 2] [--resume] [--out FOLDER]
        [--spec benchmarks/sweeps/suite.yml] [--results benchmarks/results/suite.md]

Runs the sweep through the public API (`agents.sweep.run_sweep`, what `coalenv sweep
benchmarks/sweeps/suite.yml --workers 2 [--quick]` runs): every scenario x every learner variant
x 3 seeds, and the reference policies once per scenario, on the same held-out episodes. The
sweep folder (default benchmarks/runs/NAME, not committed) gets the suite table (suite.md,
suite.csv, suite.json, suite/SCENARIO.png: `agents.sweep.suite`); this script adds the command,
the wall time and the machine at its head and copies the table to benchmarks/results/suite.md
and the plots to benchmarks/results/suite/ (suite_quick.md and suite_quick/ with --quick). A
sweep that was interrupted continues with --resume. Exit status 1 when a trial failed (the table
shows its cells as n/a with the error).
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.sweep import load_sweep, run_sweep  # noqa: E402
from agents.sweep.suite import markdown_suite, suite_table  # noqa: E402
from coalenv.atomic import write_bytes, write_text  # noqa: E402

SPEC = ROOT / "benchmarks" / "sweeps" / "suite.yml"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", default=str(SPEC), help="the sweep spec (default benchmarks/sweeps/suite.yml)")
    ap.add_argument("--quick", action="store_true", help="the spec's quick section: one seed, short training")
    ap.add_argument("--workers", type=int, default=2, help="CPUs of the local Ray instance (default 2)")
    ap.add_argument("--out", help="sweep folder (default benchmarks/runs/NAME)")
    ap.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    ap.add_argument("--results", help="the table's copy (default benchmarks/results/suite.md, suite_quick.md)")
    args = ap.parse_args(argv)
    sweep = load_sweep(args.spec, quick=args.quick)
    out = Path(args.out) if args.out else ROOT / "benchmarks" / "runs" / sweep.name
    results = Path(args.results or ROOT / "benchmarks" / "results" / ("suite_quick.md" if args.quick else "suite.md"))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    t0 = time.perf_counter()
    res = run_sweep(args.spec, out, workers=args.workers, resume=args.resume, quick=args.quick)
    wall = time.perf_counter() - t0
    command = shlex.join(["python", "benchmarks/suite.py", *(sys.argv[1:] if argv is None else argv)])
    header = (
        f"`{command}`: {len(res.results)} trials, {len(res.ran)} run by this call in {wall:.0f} s "
        f"({wall / 60:.1f} min) with {args.workers} Ray workers"
        + (f", {len(res.failed)} failed" if res.failed else "")
        + f"; {platform.platform()}, {os.cpu_count()} CPUs, load average {load:.2f} at the start "
        f"({time.strftime('%Y-%m-%d')}). Sweep folder: `{_shown(out)}`."
    )
    # the sweep wrote the suite's table, csv, json and plots; the table again, with this call at its head
    text = markdown_suite(suite_table(sweep, res.results, out), header)
    published = [write_text(out / "suite.md", text), write_text(results, text)]
    # the plots beside the table's copy: benchmarks/results/suite/SCENARIO.png
    for png in sorted((out / "suite").glob("*.png")):
        published.append(write_bytes(results.with_suffix("") / png.name, png.read_bytes()))
    for p in published:
        print(f"wrote {p}")
    return 1 if res.failed else 0


def _shown(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


if __name__ == "__main__":
    sys.exit(main())
