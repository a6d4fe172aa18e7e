"""`coalenv sweep`: grids and random searches of train-plus-evaluate trials, run as Ray tasks.

A sweep spec (YAML or JSON) names the trial defaults, a ``grid`` of values to cross and,
optionally, a ``search`` that samples points of a space; every resulting trial trains a
Stable-Baselines3 switcher (`coalenv train`) and scores it (`coalenv evaluate`) on the held-out
initial conditions. Trials run as Ray tasks with one CPU each, on a local Ray instance or on a
cluster given by its address. The package holds one idea per module:

- `agents.sweep.keys`: the spec's vocabulary (its keys, the variables a grid may sweep) and the
  small checks every part of it shares;
- `agents.sweep.space`: what a spec crosses: the grid, the seeded random search
  (`sample_space`), the named variants and the ``quick`` section;
- `agents.sweep.spec`: the spec's validation and its expansion into `Trial` s (`load_sweep`)
  and the trial ids;
- `agents.sweep.trial`: one trial in a temporary folder, returned as an archive (`run_trial`);
- `agents.sweep.engine`: the driver (`run_sweep`): Ray, the sweep folder, one retry, resume;
- `agents.sweep.report`: the results table, the CSV files and the plots (`gather`);
- `agents.sweep.suite`: with named variants, the suite table: policies x scenarios against the
  LMI switcher, paired over the episodes (`write_suite`).

Every trial is validated before Ray starts (unknown keys, values out of range, unknown
algorithms or envs). A trial's id is derived from its parameters, so `--resume` finds the
trials that finished. A trial that raises, or whose worker or node dies, is run again once; if
it fails again it is reported with its error in the table and in the failures section, and
the command exits with status 1. The trial folders come back to the driver as archives, so a
cluster needs no shared file system. ``OUT`` then holds::

    OUT/spec.yml                 the spec as given
    OUT/sweep.json               the planned trials (id, parameters)
    OUT/trials/ID/train/         what `coalenv train` writes (model.zip, config.yml, args.yml, command.txt, ...)
    OUT/trials/ID/evaluate/      what `coalenv evaluate` writes (eval.json, eval.csv, eval.md, plots/)
    OUT/trials/ID/commands.txt   the two commands that redo the trial from its folder (the ones that ran)
    OUT/trials/ID/log.txt        the trial's output
    OUT/trials/ID/result.json    status, attempts, errors, metrics, timings, the host and Ray node
    OUT/results.csv, results.md  one row per group of trials that differ only in the seed
    OUT/trials.csv               one row per trial
    OUT/plots/VAR.png            the metric against every swept variable
    OUT/suite.md, .csv, .json    with variants: the suite table (policies x scenarios)
    OUT/suite/SCENARIO.png       with variants: every policy against the LMI switcher, per scenario
"""

from coalenv.errors import SweepError

from . import engine, report, spec, suite, trial
from .engine import (
    CONNECT_TIMEOUT_S,
    MAX_ATTEMPTS,
    SweepResult,
    check_address,
    load_result,
    ray_session,
    run_sweep,
)
from .report import TABLE_METRICS, best_row, gather, group_table, markdown_results, plot_sweep
from .spec import (
    DISTRIBUTIONS,
    METRICS,
    NO_TRAINING,
    SEARCH_TAG,
    SWEEP_VARS,
    Sweep,
    Trial,
    apply_quick,
    build_trial,
    load_sweep,
    read_spec,
    sample_space,
    trial_id,
)
from .suite import combined_interval, suite_table, write_suite
from .trial import THREAD_VARS, TrialFn, run_trial, train_and_evaluate, trial_commands

__all__ = [
    "CONNECT_TIMEOUT_S",
    "DISTRIBUTIONS",
    "MAX_ATTEMPTS",
    "METRICS",
    "NO_TRAINING",
    "SEARCH_TAG",
    "SWEEP_VARS",
    "TABLE_METRICS",
    "THREAD_VARS",
    "Sweep",
    "SweepError",
    "SweepResult",
    "Trial",
    "TrialFn",
    "apply_quick",
    "best_row",
    "build_trial",
    "check_address",
    "combined_interval",
    "engine",
    "gather",
    "group_table",
    "load_result",
    "load_sweep",
    "markdown_results",
    "plot_sweep",
    "ray_session",
    "read_spec",
    "report",
    "run_sweep",
    "run_trial",
    "sample_space",
    "spec",
    "suite",
    "suite_table",
    "train_and_evaluate",
    "trial",
    "trial_commands",
    "trial_id",
    "write_suite",
]
