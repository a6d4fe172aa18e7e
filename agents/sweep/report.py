"""What a sweep's results become: the group table (mean ± std across seeds), results.md, the
CSV files and one plot per swept variable; with variants, the suite table too (`agents.sweep.suite`)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from coalenv.atomic import save_figure, write_csv, write_text

from .spec import Sweep, Trial, format_value


def _mean_std(xs: list[float | None]) -> tuple[float | None, float | None]:
    """Mean and std (ddof 1) of the values that are there (a trial without the LMI switcher has
    no ``vs_lmi``); None without any."""
    a = np.asarray([x for x in xs if x is not None], dtype=float)
    if a.size == 0:
        return None, None
    return float(a.mean()), (float(a.std(ddof=1)) if a.size > 1 else None)


#: Columns of the results table: (metric key in result.json, header, scale, format).
TABLE_METRICS = (
    ("total", "total cost", 1.0, ".1f"),
    ("vs_lmi", "vs LMI switcher (%)", 100.0, "+.2f"),
    ("J_x", "J_x", 1.0, ".1f"),
    ("J_e", "J_e", 1.0, ".2f"),
    ("comm", "comm", 1.0, ".1f"),
    ("links_mean", "links on", 1.0, ".2f"),
    ("switches", "switches", 1.0, ".2f"),
)


def group_table(sweep: Sweep, results: Mapping[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per group of trials that differ only in the seed: mean and std across seeds."""
    groups: dict[tuple, list[Trial]] = {}
    for t in sweep.trials:
        groups.setdefault(tuple(format_value(t.params.get(v)) for v in sweep.group_vars), []).append(t)
    rows = []
    for trials in groups.values():
        ok = [results[t.id] for t in trials if results[t.id]["status"] == "finished"]
        row: dict[str, Any] = dict(zip(sweep.group_vars, (trials[0].params.get(v) for v in sweep.group_vars)))
        row["seeds"] = [t.seed for t in trials if results[t.id]["status"] == "finished"]
        row["trials"] = len(trials)
        row["failed"] = [t.id for t in trials if results[t.id]["status"] != "finished"]
        for m, *_ in TABLE_METRICS:
            if ok:
                row[m], row[m + "_std"] = _mean_std([r["metrics"][m] for r in ok])
            else:
                row[m] = row[m + "_std"] = None
        row["lmi_total"] = _mean_std([r["metrics"]["baselines"].get("lmi") for r in ok])[0] if ok else None
        row["train_s"] = _mean_std([sum(x.get("train_s", 0) for x in r["timings"]) for r in ok])[0] if ok else None
        rows.append(row)
    return rows


def best_row(sweep: Sweep, rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    scored = [r for r in rows if r[sweep.metric] is not None]
    if not scored:
        return None
    pick = min if sweep.mode == "min" else max
    return pick(scored, key=lambda r: r[sweep.metric])


def _pm(mean: float | None, std: float | None, scale: float, fmt: str) -> str:
    if mean is None:
        return "-"
    s = format(mean * scale, fmt)
    return s + (f" ± {format(std * scale, fmt.lstrip('+'))}" if std is not None else "")


def markdown_results(sweep: Sweep, rows: list[dict[str, Any]], results: Mapping[str, dict[str, Any]]) -> str:
    head = [*sweep.group_vars, "seeds"] + [h for _, h, *_ in TABLE_METRICS] + ["LMI switcher", "train s"]
    lines = [
        f"# Sweep {sweep.name}",
        "",
        f"{len(sweep.trials)} trials, {sum(r['status'] == 'finished' for r in results.values())} finished. "
        "Mean ± std across seeds of each trial's mean over the held-out episodes; "
        "'vs LMI switcher' is the paired difference against the LMI switcher on the same episodes.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in rows:
        seeds = f"{len(r['seeds'])}/{r['trials']}" + (f" ({len(r['failed'])} failed)" if r["failed"] else "")
        cells = [format_value(r[v]) for v in sweep.group_vars] + [seeds]
        cells += [_pm(r[m], r[m + "_std"], sc, f) for m, _, sc, f in TABLE_METRICS]
        cells += ["-" if r["lmi_total"] is None else f"{r['lmi_total']:.1f}"]
        cells += ["-" if r["train_s"] is None else f"{r['train_s']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    b = best_row(sweep, rows)
    if b is not None:
        where = ", ".join(f"{v}={format_value(b[v])}" for v in sweep.group_vars) or "the only group"
        lines += ["", f"Best by {sweep.metric} ({sweep.mode}): {where}: {b[sweep.metric]:.6g}"]
    failed = [r for r in results.values() if r["status"] != "finished"]
    lines += ["", "## Failures", ""]
    if not failed:
        lines.append("None.")
    for r in failed:
        lines.append(f"- `{r['id']}` ({r['status']} after {r['attempts']} attempts): {r['error']}")
    return "\n".join(lines) + "\n"


def gather(sweep: Sweep, results: Mapping[str, dict[str, Any]], out: Path) -> list[Path]:
    """Write results.csv/.md (groups), trials.csv (one row per trial) and a plot per swept variable."""
    rows = group_table(sweep, results)
    cols = [m for m, *_ in TABLE_METRICS]
    head = [*sweep.group_vars, "n_seeds", "n_trials", "n_failed", *[f"{m}{s}" for m in cols for s in ("", "_std")]]
    table = [
        [
            *(r[v] for v in sweep.group_vars),
            len(r["seeds"]),
            r["trials"],
            len(r["failed"]),
            *(r[f"{m}{s}"] for m in cols for s in ("", "_std")),
            r["lmi_total"],
            r["train_s"],
        ]
        for r in rows
    ]
    written = [write_csv(out / "results.csv", [*head, "lmi_total", "train_s"], table)]
    written.append(write_text(out / "results.md", markdown_results(sweep, rows, results)))
    per_trial = []
    for t in sweep.trials:
        r = results[t.id]
        m = r["metrics"] or {}
        per_trial.append(
            [t.id, *(t.params.get(v) for v in sweep.swept), r["status"], r["attempts"], *(m.get(c) for c in cols)]
            + [r["error"] or ""]
        )
    head = ["id", *sweep.swept, "status", "attempts", *cols, "error"]
    written.append(write_csv(out / "trials.csv", head, per_trial))
    written += plot_sweep(sweep, rows, out / "plots")
    if sweep.variants:  # a study of variants: the suite table, policies x scenarios
        from .suite import write_suite

        written += write_suite(sweep, results, out)
    return written


def plot_sweep(sweep: Sweep, rows: list[dict[str, Any]], outdir: Path) -> list[Path]:
    """One figure per swept variable (seed excepted): the metric against its values, one line per
    combination of the other variables, error bars the std across seeds."""
    if not sweep.group_vars or not any(r[sweep.metric] is not None for r in rows):
        return []
    from coalenv.plotting import pyplot_module

    plt = pyplot_module()
    outdir.mkdir(parents=True, exist_ok=True)
    m = next(x for x in TABLE_METRICS if x[0] == sweep.metric)
    paths = []
    for var in sweep.group_vars:
        others = [v for v in sweep.group_vars if v != var]
        numeric = all(isinstance(r[var], (int, float)) and not isinstance(r[var], bool) for r in rows)
        values = sorted({r[var] for r in rows}, key=lambda v: v if numeric else str(v))
        xs = {v: (v if numeric else i) for i, v in enumerate(values)}
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        lines: dict[tuple, list] = {}
        for r in rows:
            lines.setdefault(tuple(format_value(r[o]) for o in others), []).append(r)
        continuous = var in sweep.sampled and numeric
        for key, rs in lines.items():
            rs = sorted((r for r in rs if r[sweep.metric] is not None), key=lambda r: xs[r[var]])
            if not rs:
                continue
            label = ", ".join(f"{o}={k}" for o, k in zip(others, key)) or None
            ax.errorbar(
                [xs[r[var]] for r in rs],
                [r[sweep.metric] * m[2] for r in rs],
                yerr=[(r[sweep.metric + "_std"] or 0.0) * m[2] for r in rs],
                fmt="o" if continuous else "o-",
                capsize=3,
                label=label,
            )
        if not numeric:
            ax.set_xticks(range(len(values)))
            ax.set_xticklabels([str(v) for v in values])
        ax.set_xlabel(var)
        ax.set_ylabel(f"{m[1]} (mean ± std across seeds)")
        ax.grid(alpha=0.3)
        if len(lines) > 1 and len(lines) <= 12:
            ax.legend(fontsize=6)
        fig.tight_layout()
        paths.append(save_figure(fig, outdir / f"{var}.png", dpi=110))
        plt.close(fig)
    return paths
