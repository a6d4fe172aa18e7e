"""coalenv: certified topology-switching coalitional control of a vehicle platoon.

Commands: `reproduce` runs the paper's experiment on the shipped certified
gain table; `design` designs and certifies the gain table of a config;
`train` and `evaluate` (RL extra) train Stable-Baselines3 switchers and
score every policy on the same held-out initial conditions.
"""

from __future__ import annotations

import argparse
import sys
import time

from .atomic import check_output_file, check_output_folder, write_json
from .config import ANALYSIS_METHODS, OBSERVER_METHODS, DesignOptions, PlatoonConfig
from .errors import CoalenvError, ConfigError
from .switching import WORST_CASE_METHODS

#: Longest horizon `coalenv reproduce` accepts [s] (1000 s takes about 4 s).
MAX_HORIZON_S = 3600.0


def _load_config(path: str | None) -> PlatoonConfig:
    return PlatoonConfig.paper() if path is None else PlatoonConfig.from_file(path)


def cmd_design(args: argparse.Namespace) -> int:
    from .gains import design_table, stage_cache_dir

    if args.out:  # before the design, not after
        check_output_file(args.out, ".npz", "--out", kind="the gain table, an npz archive,")
    if args.json:
        check_output_file(args.json, ".json", "--json")
    config = _load_config(args.config)
    options = DesignOptions(processes=args.processes, observer=args.observer, analysis=args.analysis)
    cache = None if args.no_cache else stage_cache_dir()
    table = design_table(config, options, progress=not args.no_progress, stage_cache=cache)
    print(table.report())
    if args.out:
        path = table.save(args.out)
        print(f"wrote {path}")
    if args.json:
        payload = {
            "fingerprint": table.fingerprint,
            "design_time_s": table.design_time,
            "topologies": {
                str(m): {
                    "status": g.status,
                    "margins": g.margins,
                    "beta": g.beta,
                    "sigma": g.sigma,
                    "time_s": g.time,
                    "sources": g.sources,
                }
                for m, g in table.items()
            },
            "dropped": {str(m): r for m, r in table.dropped.items()},
        }
        _write_json(args.json, payload)
    return 0


def _write_json(path: str, payload: dict) -> None:
    print(f"wrote {write_json(path, payload, indent=2)}")


def reproduce_summary(results: dict, horizon_steps: int) -> dict:
    """The JSON document of ``coalenv reproduce``."""
    return {
        "horizon_steps": int(horizon_steps),
        "schemes": {name: tr.summary() for name, tr in results.items()},
    }


def format_reproduction(summary: dict, config: PlatoonConfig) -> str:
    from .experiment import PAPER_RESULTS, check_paper_targets
    from .topology import paper_name

    lines = [
        f"paper experiment, horizon {summary['horizon_steps']} steps ({summary['horizon_steps'] * config.ts:g} s)",
        f"{'scheme':<14} {'J_x':>10} {'paper':>9} {'J_e':>8} {'paper':>8} {'comm':>9} {'links':>6}",
    ]
    if summary["horizon_steps"] != 2000:
        lines.insert(1, "note: the paper's numbers are for its full run (reproduced here with 20 s)")
    for name, s in summary["schemes"].items():
        pr = PAPER_RESULTS[name]
        lines.append(
            f"{name:<14} {s['J_x']:>10.4g} {pr['J_x']:>9.3g} {s['J_e']:>8.2f} {pr['J_e']:>8.2f} "
            f"{s['comm']:>9.1f} {s['links_mean']:>6.2f}"
        )
    seq = " ".join(paper_name(m, config) for m in summary["schemes"]["coalitional"]["topologies"])
    lines.append(f"coalitional topology sequence (one per {config.period_steps * config.ts:g} s): {seq}")
    lines.append("paper-match targets:")
    for label, (ok, value) in check_paper_targets(summary).items():
        lines.append(f"  [{'ok' if ok else 'MISS'}] {label}: {value}")
    return "\n".join(lines)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .experiment import reproduce
    from .gains import GainTable, design_gains

    t0 = time.perf_counter()
    if MAX_HORIZON_S < args.horizon < float("inf"):  # nan and inf are reported by reproduce()
        raise ConfigError(f"horizon: expected at most {MAX_HORIZON_S:g} s but found {args.horizon!r}")
    # fail before the run when an output cannot be written
    if args.json:
        check_output_file(args.json, ".json", "--json")
    if args.plots:
        check_output_folder(args.plots, "--plots")
    if args.plots:
        from .plotting import pyplot_module

        pyplot_module()  # fail before the run when matplotlib is missing
    config = _load_config(args.config)
    table = GainTable.load(args.table, config) if args.table else design_gains(config, progress=True)
    results = reproduce(table, horizon_s=args.horizon, worst_case=args.worst_case)
    steps = len(results["coalitional"].t)
    summary = reproduce_summary(results, steps)
    print(f"gain table: {table.source} ({len(table)} certified topologies)")
    print(format_reproduction(summary, config))
    from .experiment import omega_box_report

    inside, text = omega_box_report(results, config)
    print(f"V_o {'held' if inside else 'LEFT (observer certificate does not apply)'} along every run: {text}")
    if args.json:
        _write_json(args.json, summary)
    if args.plots:
        from .plotting import plot_reproduction

        for p in plot_reproduction(results, args.plots, config):
            print(f"wrote {p}")
    print(f"done in {time.perf_counter() - t0:.2f} s")
    return 0


def build_parser(extra=None) -> argparse.ArgumentParser:
    """The parser of every subcommand; ``extra(sub)`` adds more (the ``agents`` package adds train/evaluate)."""
    parser = argparse.ArgumentParser(
        prog="coalenv", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    d = sub.add_parser("design", help="design and certify the gain table of a config")
    d.add_argument("--config", help="PlatoonConfig as .json/.yml (default: the paper's)")
    d.add_argument("--out", help="write the table to this .npz")
    d.add_argument("--json", help="write the design report as JSON")
    d.add_argument(
        "--processes",
        type=int,
        default=DesignOptions().processes,
        help="worker processes for the design (default %(default)s; 1 = in this process)",
    )
    d.add_argument(
        "--observer",
        choices=OBSERVER_METHODS,
        default=DesignOptions().observer,
        help="Theorem 2 as exact independent blocks (split, default) or the paper's one joint LMI",
    )
    d.add_argument(
        "--analysis",
        choices=ANALYSIS_METHODS,
        default=DesignOptions().analysis,
        help="analysis LMI: auto (Lyapunov equation where P has no structure, exact), sdp, or lyapunov "
        "(every topology, P without the M_Λ structure)",
    )
    d.add_argument(
        "--no-cache",
        action="store_true",
        help="solve every problem afresh (default: reuse per-problem results from the design cache)",
    )
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    d.set_defaults(func=cmd_design)

    r = sub.add_parser("reproduce", help="the paper's experiment: table, JSON and figures")
    r.add_argument("--json", help="write the results as JSON")
    r.add_argument("--plots", help="write the four figures (PNG) to this folder")
    r.add_argument(
        "--horizon", type=float, default=20.0, help=f"horizon in seconds (default 20, at most {MAX_HORIZON_S:g})"
    )
    r.add_argument("--config", help="PlatoonConfig as .json/.yml (N must be 4)")
    r.add_argument("--table", help="use this gain-table .npz instead of the shipped/cached one")
    r.add_argument(
        "--worst-case",
        choices=WORST_CASE_METHODS,
        default="auto",
        help="the switching rule's maximum: over the box's vertices (the paper's, auto for N <= 6) "
        "or over the ellipsoid itself (exact, tighter)",
    )
    r.set_defaults(func=cmd_reproduce)
    if extra is not None:
        extra(sub)
    return parser


def main(argv: list[str] | None = None, extra=None) -> int:
    parser = build_parser(extra)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (CoalenvError, OSError, ModuleNotFoundError) as exc:
        # a user error (bad input, an unusable or missing file, a missing extra): one line and
        # status 2; anything else is a bug and keeps its traceback
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"coalenv {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
