"""The suite table of a sweep with variants: policies × scenarios, each against the LMI switcher.

Rows are the sweep's training variants (each aggregated over its seeds) and the policies that its
``algo: none`` variants evaluate (the reference policies, once per scenario); columns are the
scenarios. A cell is the mean total cost against the LMI switcher, in % of the LMI switcher's
mean cost, with a 95 % interval, paired over the same held-out episodes, and the regret against
the free bound (``hindsight``'s proven lower bound, in % of it). Everything is read back from the
trial folders (``trials/ID/evaluate/eval.json``): the per-episode costs of every policy.

The pairing is checked, not assumed: the LMI switcher's per-episode costs come from the
scenario's reference trial (its first ``algo: none`` trial that scores it), and every other trial
must give the very per-episode costs of the reference trial for the policies the two have in
common (a cheap fixed policy such as ``decentralized`` is enough: its costs depend on the initial
conditions and the disturbance seeds alone); a trial whose do not, or that has none in common, is
shown ``n/a``. A reference trial that failed (a bound
that cannot be computed on a scenario, say) shows ``n/a`` with its error. How the seeds are
combined and why: `combined_interval` and docs/choices.md ("The scenario suite").
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coalenv.atomic import save_figure, write_csv, write_json, write_text

from .spec import Sweep, Trial

#: The reference of every cell (always scored, `agents.sweep.spec`), and the free bound.
LMI = "lmi"
BOUND = "hindsight"
#: Per-episode LMI costs of two trials agree to this relative tolerance when they are paired.
PAIRED_RTOL = 1e-9
#: The kinds of reason a cell or the bound has no number, as the table names them.
NOT_RUN, NOT_PAIRED, FAILED, NA = "not run", "not paired", "failed", "n/a"
#: The kind shown for several reasons (a cell's seeds, a scenario's trials): the first of these present.
KIND_ORDER = (NOT_PAIRED, FAILED, NA, NOT_RUN)


@dataclass
class Cell:
    """One policy on one scenario: the paired difference against the LMI switcher and the regret."""

    vs_lmi: float | None = None
    """Mean total cost minus the LMI switcher's, in % of the LMI switcher's mean cost."""
    ci: tuple[float, float] | None = None
    """95 % interval of ``vs_lmi`` (None: one episode, no interval)."""
    regret: float | None = None
    """Mean total cost minus the free bound's proven lower bound, in % of the bound's mean."""
    regret_ci: tuple[float, float] | None = None
    seeds: list[int] = field(default_factory=list)
    """The training seeds combined (learners; empty for a reference policy)."""
    planned: int = 0
    """The trials planned for the cell (seeds, or 1 for a reference policy)."""
    per_seed: list[tuple[int, float]] = field(default_factory=list)
    """Each seed's own paired mean against the LMI switcher (%), learners only."""
    episodes: int = 0
    reason: str | None = None
    """Why the cell has no number (``vs_lmi`` None), or a remark (seeds that failed)."""
    kind: str | None = None
    """The kind of ``reason``: `NOT_RUN`, `NOT_PAIRED`, `FAILED` or `NA` (set where the reason is made)."""


@dataclass
class Row:
    name: str
    kind: str
    """``"learner"`` (a training variant, over its seeds) or ``"reference"`` (a policy of an ``algo: none`` variant)."""
    cells: dict[str, Cell]


def combined_interval(d: np.ndarray) -> tuple[float, tuple[float, float] | None]:
    """Mean and 95 % interval of the mean of ``d`` (seeds × episodes, paired differences).

    The seeds and the episodes are crossed (every seed on the same episodes), so the mean has two
    sources of error: which seeds were trained and which episodes were drawn. Its variance is
    estimated by ``var(seed means) / S + var(episode means) / E``, which is conservative (it
    counts the interaction term twice), and the t quantile takes the smaller of the two
    sources' degrees of freedom (S - 1 and E - 1): Welch–Satterthwaite's would be narrower and
    covers 92-94 % with 3 seeds in simulation (docs/choices.md). One seed leaves the episode
    term alone: the paired t-interval of `coalenv evaluate`. One episode and one seed: no interval.
    """
    from scipy import stats

    d = np.atleast_2d(np.asarray(d, dtype=float))
    s, e = d.shape
    mean = float(d.mean())
    parts = []  # (variance of the mean, degrees of freedom) of each source
    if s > 1:
        parts.append((float(d.mean(axis=1).var(ddof=1)) / s, s - 1))
    if e > 1:
        parts.append((float(d.mean(axis=0).var(ddof=1)) / e, e - 1))
    if not parts:
        return mean, None
    v = sum(p for p, _ in parts)
    if v == 0.0:
        return mean, (mean, mean)
    df = min(k for p, k in parts if p > 0)
    half = float(stats.t.ppf(0.975, df)) * math.sqrt(v)
    return mean, (mean - half, mean + half)


def _no_evaluation(result: Mapping[str, Any] | None) -> tuple[str, str]:
    """Why a trial has no evaluation to read, and the kind of that reason: ``not run`` (no result
    yet, `NOT_RUN`), its status and first error line (`FAILED` when it failed, `NA` while it is in
    flight, retrying say), or a finished trial whose ``evaluate/eval.json`` cannot be read (`FAILED`)."""
    status = (result or {}).get("status", "not run")
    if status == "not run":
        return "not run", NOT_RUN
    if status == "finished":
        return "finished, but its evaluate/eval.json cannot be read", FAILED
    return f"{status}: {_first_line(result.get('error'))}", FAILED if status == "failed" else NA


def _first_line(text: str | None) -> str:
    return text.strip().splitlines()[0] if (text or "").strip() else "unknown error"


def _load_eval(out: Path, t: Trial) -> dict[str, Any] | None:
    try:
        return json.loads((out / "trials" / t.id / "evaluate" / "eval.json").read_text())
    except (OSError, ValueError):
        return None


def _totals(doc: Mapping[str, Any], name: str, key: str = "total") -> np.ndarray:
    return np.array([ep[key] for ep in doc["policies"][name]["per_episode"]], dtype=float)


def _paired(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=PAIRED_RTOL, atol=0.0))


@dataclass
class _Scenario:
    """What a scenario's cells are measured against."""

    lmi: np.ndarray | None = None
    doc: dict[str, Any] | None = None
    """The reference trial's evaluation (its LMI switcher's costs are ``lmi``)."""
    bound: np.ndarray | None = None
    bound_reason: str | None = None
    bound_kind: str | None = None
    reason: str | None = None
    reason_kind: str | None = None

    def unpaired(self, doc: Mapping[str, Any], own: str | None = None) -> str | None:
        """Why ``doc`` is not paired with the reference trial (None: it is): the policies the two
        have in common (``own``, the trial's own model, aside) must cost the same per episode."""
        common = [p for p in doc["policies"] if p != own and p in self.doc["policies"]]
        if not common:
            return "no policy in common with the scenario's reference trial to check the pairing"
        bad = [p for p in common if not _paired(_totals(doc, p), _totals(self.doc, p))]
        if bad:
            return f"not paired: {bad[0]} costs otherwise per episode than in the reference trial"
        return None


def suite_table(sweep: Sweep, results: Mapping[str, Mapping[str, Any]], out: Path) -> dict[str, Any]:
    """The suite's rows, columns and cells from the trial folders in ``out`` (see the module doc)."""
    out = Path(out)
    scenarios = list(dict.fromkeys(t.scenario for t in sweep.trials))
    docs: dict[str, dict[str, Any] | None] = {}
    for t in sweep.trials:
        r = results.get(t.id)
        docs[t.id] = _load_eval(out, t) if r is not None and r["status"] == "finished" else None
    refs = {sc: _reference(sc, sweep, results, docs) for sc in scenarios}
    variants = list(dict.fromkeys(t.variant for t in sweep.trials))
    rows: list[Row] = []
    for v in variants:
        trials = [t for t in sweep.trials if t.variant == v]
        if all(t.trains for t in trials):
            rows.append(_learner_row(str(v), trials, scenarios, refs, results, docs, _absent(sweep, v)))
    seen = set()
    for v in variants:
        trials = [t for t in sweep.trials if t.variant == v and not t.trains]
        for name in dict.fromkeys(p for t in trials for p in t.policies):
            if name not in seen:
                seen.add(name)
                rows.append(_reference_row(name, sweep, scenarios, refs, results, docs, _absent(sweep, v)))
    return {
        "name": sweep.name,
        "scenarios": scenarios,
        "episodes": {sc: None if refs[sc].lmi is None else int(refs[sc].lmi.size) for sc in scenarios},
        "lmi_mean": {sc: None if refs[sc].lmi is None else float(refs[sc].lmi.mean()) for sc in scenarios},
        "bound_mean": {sc: None if refs[sc].bound is None else float(refs[sc].bound.mean()) for sc in scenarios},
        "bound_reason": {sc: refs[sc].bound_reason for sc in scenarios},
        "bound_kind": {sc: refs[sc].bound_kind for sc in scenarios},
        "rows": rows,
        "notes": {v: o["note"] for v, o in sweep.variants.items() if o.get("note") and v in variants},
    }


def _absent(sweep: Sweep, variant: str | None) -> str:
    """Why a variant has no trial on a scenario: its ``note``, else that its ``only`` leaves it out."""
    over = sweep.variants.get(variant) or {}
    if over.get("note"):
        return f"not run: {over['note']}"
    return f"not run: variants.{variant}.only" if over.get("only") else "not in the sweep"


def _reference(sc: str, sweep: Sweep, results, docs) -> _Scenario:
    """The LMI switcher's per-episode costs on ``sc`` (from its first finished ``algo: none``
    trial, else its first finished trial) and the free bound's, or why there are none."""
    ref = _Scenario()
    trials = [t for t in sweep.trials if t.scenario == sc]
    ordered = [t for t in trials if not t.trains] + [t for t in trials if t.trains]
    src = next((t for t in ordered if docs[t.id] is not None and LMI in docs[t.id]["policies"]), None)
    if src is None:
        kinds = {_no_evaluation(results.get(t.id))[1] for t in trials}
        ref.reason_kind = next(k for k in KIND_ORDER if k in kinds)
        ref.reason = "no trial of the scenario has run" if kinds == {NOT_RUN} else "no trial of the scenario finished"
        return ref
    ref.lmi, ref.doc = _totals(docs[src.id], LMI), docs[src.id]
    with_bound = [t for t in trials if BOUND in t.policies]
    done = next((t for t in with_bound if docs[t.id] is not None), None)
    if done is not None:
        why = ref.unpaired(docs[done.id])
        if why is None:
            ref.bound = _totals(docs[done.id], BOUND, "lower_bound")
        else:
            ref.bound_reason, ref.bound_kind = f"trial {done.id}: {why}", NOT_PAIRED
    elif with_bound:
        why, ref.bound_kind = _no_evaluation(results.get(with_bound[0].id))
        ref.bound_reason = f"trial {with_bound[0].id} {why}"
    else:  # the variant that has the bound is not run here, or none has it
        has = [v for v, o in sweep.variants.items() if BOUND in (o.get("policies") or [])]
        ref.bound_reason, ref.bound_kind = (
            (_absent(sweep, has[0]), NOT_RUN) if has else (f"no trial evaluates {BOUND}", NA)
        )
    return ref


def _cell(costs: np.ndarray, ref: _Scenario) -> Cell:
    """``costs`` (seeds × episodes) against the scenario's LMI switcher and free bound."""
    lmi = ref.lmi
    mean, ci = combined_interval(costs - lmi[None, :])
    scale = 100.0 / float(lmi.mean())
    cell = Cell(vs_lmi=mean * scale, ci=None if ci is None else (ci[0] * scale, ci[1] * scale))
    cell.episodes = int(lmi.size)
    if ref.bound is not None:
        rmean, rci = combined_interval(costs - ref.bound[None, :])
        bscale = 100.0 / float(ref.bound.mean())
        cell.regret = rmean * bscale
        cell.regret_ci = None if rci is None else (rci[0] * bscale, rci[1] * bscale)
    return cell


def _learner_row(name, trials: list[Trial], scenarios, refs, results, docs, absent: str) -> Row:
    cells = {}
    for sc in scenarios:
        mine = [t for t in trials if t.scenario == sc]
        ref = refs[sc]
        if not mine:
            cells[sc] = Cell(reason=absent, kind=NOT_RUN)
            continue
        if ref.lmi is None:
            cells[sc] = Cell(planned=len(mine), reason=ref.reason, kind=ref.reason_kind)
            continue
        costs, seeds, why, kinds = [], [], [], set()
        for t in mine:
            doc = docs[t.id]
            if doc is None:
                text, kind = _no_evaluation(results.get(t.id))
                why.append(f"seed {t.seed} {text}")
                kinds.add(kind)
                continue
            model = next(iter(doc["policies"]))  # the trained model comes first
            unpaired = ref.unpaired(doc, model)
            if unpaired is not None:
                why.append(f"seed {t.seed}: {unpaired}")
                kinds.add(NOT_PAIRED)
                continue
            costs.append(_totals(doc, model))
            seeds.append(t.seed)
        kind = next((k for k in KIND_ORDER if k in kinds), None)
        if not costs:
            cells[sc] = Cell(planned=len(mine), reason="; ".join(why), kind=kind)
            continue
        cell = _cell(np.vstack(costs), ref)
        cell.seeds, cell.planned = seeds, len(mine)
        lmi_mean = float(ref.lmi.mean())
        cell.per_seed = [(s, 100.0 * float((c - ref.lmi).mean()) / lmi_mean) for s, c in zip(seeds, costs)]
        cell.reason, cell.kind = "; ".join(why) or None, kind
        cells[sc] = cell
    return Row(name, "learner", cells)


def _reference_row(name: str, sweep: Sweep, scenarios, refs, results, docs, absent: str) -> Row:
    cells = {}
    for sc in scenarios:
        ref = refs[sc]
        trials = [t for t in sweep.trials if t.scenario == sc and not t.trains and name in t.policies]
        if not trials:
            cells[sc] = Cell(reason=absent, kind=NOT_RUN)
            continue
        done = next((t for t in trials if docs[t.id] is not None), None)
        if done is None:
            reason, kind = _no_evaluation(results.get(trials[0].id))
            cells[sc] = Cell(planned=1, reason=reason, kind=kind)
            continue
        doc = docs[done.id]
        if ref.lmi is None:
            cells[sc] = Cell(planned=1, reason=ref.reason, kind=ref.reason_kind)
            continue
        unpaired = ref.unpaired(doc)
        if unpaired is not None:
            cells[sc] = Cell(planned=1, reason=unpaired, kind=NOT_PAIRED)
            continue
        cell = _cell(_totals(doc, name)[None, :], ref)
        cell.planned = 1
        cells[sc] = cell
    return Row(name, "reference", cells)


# ------------------------------------------------------------------------------ output


def _pct(x: float | None, fmt: str = "+.2f") -> str:
    return "-" if x is None else format(x, fmt)


def cell_text(c: Cell, label: str | None = None) -> str:
    """``vs LMI [95 % CI] / regret`` (all in %), or ``n/a (kind, label)``: ``label`` names the
    cell's reason in the remarks below the table (the reason itself when None)."""
    why = c.reason if label is None else label
    if c.vs_lmi is None:
        return f"n/a ({c.kind or NA}, {why})" if c.reason else "n/a"
    ci = "" if c.ci is None else f" [{c.ci[0]:+.2f}, {c.ci[1]:+.2f}]"
    reg = "n/a" if c.regret is None else f"{c.regret:+.2f}"
    seeds = f" ({len(c.seeds)}/{c.planned} seeds, {why})" if c.seeds and len(c.seeds) < c.planned else ""
    return f"{c.vs_lmi:+.2f}{ci} / {reg}{seeds}"


def markdown_suite(table: Mapping[str, Any], header: str = "") -> str:
    scs = table["scenarios"]
    rows: list[Row] = table["rows"]
    learners = [r for r in rows if r.kind == "learner"]
    n_seeds = max((c.planned for r in learners for c in r.cells.values()), default=0)
    lines = [f"# Suite {table['name']}", ""]
    if header:
        lines += [header, ""]
    lines += [
        "Each cell: **mean total cost against the LMI switcher, in %** of the LMI switcher's mean cost "
        "[95 % interval], paired over the same held-out episodes (the same initial conditions and "
        "disturbance seeds for every policy of a scenario) **/ regret against the free bound** "
        f"(`{BOUND}`: the cheapest schedule of each episode in hindsight; mean cost minus its proven "
        "lower bound, in % of the bound). Negative: cheaper than the LMI switcher.",
        "",
        f"- Learner rows (**bold**, one per training variant) combine their seeds ({n_seeds} per scenario): "
        "the cell is the mean over seeds and episodes of the paired difference (= the mean of the seeds' "
        "own paired means, listed per seed below); its interval counts both the seeds and the episodes: "
        "variance of the mean = var(seed means)/S + var(episode means)/E, t quantile with min(S, E) - 1 "
        "degrees of freedom (conservative; with one seed it is the paired t-interval over the episodes "
        "that `coalenv evaluate` reports). A cell with fewer seeds than planned says so.",
        "- Reference rows are evaluated once per scenario (`algo: none` trials: no training, no seed): "
        "the paired t-interval over the episodes.",
        f"- `{LMI}` is the LMI switcher with `worst_case=auto` (the paper's box up to N = 6, the "
        "ellipsoid above); `lmi:box` and `lmi:ellipsoid` fix the worst case; `centralized`: every link "
        "on; `decentralized`: no link; `random`: a random topology each period; `oracle`: the depth-1 "
        "lookahead on the true state; `hindsight:paper`: the cheapest schedule that keeps the paper's "
        "certificate at every decision.",
        "- `n/a (reason)`: no number, and why (a failed trial, a bound that cannot be computed, "
        "episodes that are not paired, a variant not run on the scenario).",
        *[f"- `{v}`: {note}" for v, note in table.get("notes", {}).items()],
        "",
    ]
    head = ["policy", *scs]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    eps = [str(table["episodes"][sc] or "-") for sc in scs]
    lines.append("| held-out episodes | " + " | ".join(eps) + " |")
    lmi = ["-" if table["lmi_mean"][sc] is None else f"{table['lmi_mean'][sc]:.1f}" for sc in scs]
    lines.append("| LMI switcher: mean total cost | " + " | ".join(lmi) + " |")
    labels: dict[str, str] = {}  # each distinct reason once, as R1, R2, ... below the table
    where: dict[str, list[str]] = {}

    def label(reason: str, what: str) -> str:
        where.setdefault(reason, []).append(what)
        return labels.setdefault(reason, f"R{len(labels) + 1}")

    means, why, kinds = table["bound_mean"], table["bound_reason"], table["bound_kind"]
    bound = [
        f"{means[sc]:.1f}"
        if means[sc] is not None
        else f"n/a ({kinds[sc] or NA}, {label(why[sc], f'the bound on {sc}')})"
        for sc in scs
    ]
    lines.append(f"| free bound `{BOUND}`: mean lower bound | " + " | ".join(bound) + " |")
    for r in rows:
        name = f"**{r.name}**" if r.kind == "learner" else f"`{r.name}`"
        cells = []
        for sc in scs:
            c = r.cells[sc]
            cells.append(cell_text(c, label(c.reason, f"{r.name} on {sc}") if c.reason else None))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if learners:
        lines += ["", "## Learners per seed", "", "Each seed's paired mean against the LMI switcher (%).", ""]
        lines += ["| variant | " + " | ".join(scs) + " |", "|" + "---|" * (len(scs) + 1)]
        for r in learners:
            lines.append(f"| {r.name} | " + " | ".join(_per_seed(r, sc) for sc in scs) + " |")
    lines += ["", "## Remarks", ""]
    lines += [f"- **{labels[r]}** ({', '.join(where[r])}): {r}" for r in labels] or ["None."]
    return "\n".join(lines) + "\n"


def _per_seed(row: Row, sc: str) -> str:
    vals = row.cells[sc].per_seed
    return ", ".join(f"s{s}: {v:+.2f}" for s, v in vals) if vals else "-"


def suite_rows(table: Mapping[str, Any]) -> list[list[Any]]:
    """The CSV rows: one per policy and scenario."""
    rows = []
    for r in table["rows"]:
        for sc in table["scenarios"]:
            c = r.cells[sc]
            rows.append(
                [
                    r.name,
                    r.kind,
                    sc,
                    len(c.seeds) if r.kind == "learner" else (1 if c.vs_lmi is not None else 0),
                    c.planned,
                    c.episodes,
                    c.vs_lmi,
                    *(c.ci or (None, None)),
                    c.regret,
                    *(c.regret_ci or (None, None)),
                    c.reason or "",
                ]
            )
    return rows


SUITE_COLUMNS = [
    "policy",
    "kind",
    "scenario",
    "n_used",
    "n_planned",
    "episodes",
    "vs_lmi_pct",
    "vs_lmi_ci_low",
    "vs_lmi_ci_high",
    "regret_pct",
    "regret_ci_low",
    "regret_ci_high",
    "remark",
]


def plot_suite(table: Mapping[str, Any], outdir: Path) -> list[Path]:
    """One figure per scenario: every row's cost against the LMI switcher (%) with its interval."""
    from coalenv.plotting import pyplot_module

    plt = pyplot_module()
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    for sc in table["scenarios"]:
        rows = table["rows"]
        fig, ax = plt.subplots(figsize=(6.5, 0.38 * len(rows) + 1.4))
        ys = np.arange(len(rows))[::-1]
        for y, r in zip(ys, rows):
            c = r.cells[sc]
            color = "tab:blue" if r.kind == "learner" else "tab:gray"
            if c.vs_lmi is None:
                ax.text(0.0, y, "  n/a", va="center", fontsize=7, color="tab:red")
                continue
            err = None if c.ci is None else [[c.vs_lmi - c.ci[0]], [c.ci[1] - c.vs_lmi]]
            ax.barh(y, c.vs_lmi, color=color, alpha=0.75)
            if err is not None:
                ax.errorbar(c.vs_lmi, y, xerr=err, fmt="none", ecolor="black", capsize=3, lw=1)
        bound = table["bound_mean"][sc]
        lmi = table["lmi_mean"][sc]
        if bound is not None and lmi:
            ax.axvline(100.0 * (bound - lmi) / lmi, color="tab:green", ls="--", lw=1, label="free bound (mean)")
            ax.legend(fontsize=7, loc="lower right")
        ax.axvline(0.0, color="black", lw=0.8)
        ax.set_yticks(ys)
        ax.set_yticklabels([r.name for r in rows], fontsize=7)
        ax.set_xlabel("mean total cost vs the LMI switcher (%), 95 % interval")
        ax.set_title(f"{sc} ({table['episodes'][sc] or 0} paired episodes)", fontsize=9)
        ax.grid(axis="x", alpha=0.3)
        fig.tight_layout()
        paths.append(save_figure(fig, outdir / f"{sc}.png", dpi=110))
        plt.close(fig)
    return paths


def write_suite(sweep: Sweep, results: Mapping[str, Mapping[str, Any]], out: Path, header: str = "") -> list[Path]:
    """Write ``suite.md``, ``suite.csv``, ``suite.json`` and ``suite/SCENARIO.png`` into ``out``."""
    out = Path(out)
    table = suite_table(sweep, results, out)
    written = [write_text(out / "suite.md", markdown_suite(table, header))]
    written.append(write_csv(out / "suite.csv", SUITE_COLUMNS, suite_rows(table)))
    doc = {
        "name": table["name"],
        "scenarios": table["scenarios"],
        "episodes": table["episodes"],
        "lmi_mean": table["lmi_mean"],
        "bound_mean": table["bound_mean"],
        "bound_reason": table["bound_reason"],
        "bound_kind": table["bound_kind"],
        "rows": [
            {"name": r.name, "kind": r.kind, "cells": {sc: vars(c) for sc, c in r.cells.items()}} for r in table["rows"]
        ],
    }
    written.append(write_json(out / "suite.json", doc))
    written += plot_suite(table, out / "suite")
    return written
