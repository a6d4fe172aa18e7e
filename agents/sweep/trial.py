"""One trial: `coalenv train` then `coalenv evaluate` in a temporary folder, returned as an archive.

`train_and_evaluate` builds the two commands of a trial and runs exactly those, in this
process, from the trial's folder (`run_command`), so the ``commands.txt`` that redoes the
trial is the very command that made it. `run_trial` runs one attempt on one thread in a fresh
temporary folder on whichever node Ray picked and returns the outcome with the whole folder as
a ``.tar.gz``: the driver unpacks it, so the nodes need no file system in common with it.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shlex
import shutil
import socket
import sys
import tarfile
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import yaml

from coalenv.atomic import write_text
from coalenv.threads import THREAD_VARS

from .spec import Trial

#: Thread counts of the numerical libraries, set to 1 in every trial (a trial has one CPU).

#: What a trial runs: ``fn(trial, folder)`` writes into ``folder`` and returns
#: ``{"metrics": {...}, "timings": {...}}``; `train_and_evaluate` unless a test replaces it.
TrialFn = Callable[[Trial, Path], dict[str, Any]]


@contextlib.contextmanager
def _in_folder(folder: Path, argv: list[str]) -> Iterator[None]:
    """Work from ``folder`` with ``sys.argv`` = ``argv``, as a console command started there would."""
    cwd, saved = os.getcwd(), sys.argv
    os.chdir(folder)
    sys.argv = list(argv)
    try:
        yield
    finally:
        sys.argv = saved
        os.chdir(cwd)


def run_command(argv: list[str], folder: Path) -> None:
    """Run ``argv`` (``coalenv SUBCOMMAND ...``) in this process from ``folder``, parsed by the
    console command's own parser; an error of the command is raised, not printed."""
    from coalenv.cli import build_parser

    from ..cli import add_agent_commands

    try:
        args = build_parser(add_agent_commands).parse_args(argv[1:])
    except SystemExit:  # argparse's exit: the command line built here is wrong
        raise RuntimeError(f"not a valid command line: {shlex.join(argv)}") from None
    with _in_folder(folder, argv):
        status = args.func(args)
    if status:
        raise RuntimeError(f"{shlex.join(argv)} exited with status {status}")


def trial_commands(trial: Trial) -> tuple[list[str] | None, list[str]]:
    """The `coalenv train` and `coalenv evaluate` commands of ``trial``, run from its folder
    (which holds ``run_config.yml`` and, with hyperparameter updates, ``hyperparams.yml``);
    a trial that trains nothing (``algo: none``) has no train command (None) and evaluates its
    policies alone."""
    if not trial.trains:
        return None, _evaluate_command(trial, trial.policies)
    train = ["coalenv", "train", "--algo", trial.algo, "--env", trial.env_id, "--timesteps", str(trial.timesteps)]
    train += ["--seed", str(trial.seed), "--config", "run_config.yml", "--out", "train", "--no-progress"]
    train += ["--eval-freq", str(trial.eval_freq), "--checkpoint-freq", str(trial.checkpoint_freq)]
    if trial.n_envs is not None:
        train += ["--n-envs", str(trial.n_envs)]
    if trial.hyperparams:
        train += ["--hyperparams", "hyperparams.yml"]
    return train, _evaluate_command(trial, ("./train", *trial.policies))


def _evaluate_command(trial: Trial, policies) -> list[str]:
    evaluate = ["coalenv", "evaluate", "--policies", ",".join(policies)]
    evaluate += ["--episodes", str(trial.eval_episodes), "--seed", str(trial.eval_seed), "--config", "run_config.yml"]
    return evaluate + ["--json", "evaluate/eval.json"] + (["--plots", "evaluate/plots"] if trial.plots else [])


def train_and_evaluate(trial: Trial, folder: Path) -> dict[str, Any]:
    """Train and evaluate ``trial`` into ``folder`` by running its two commands (`trial_commands`)
    there; returns the metrics of the trained model (from ``evaluate/eval.json``) and timings.
    A trial that trains nothing only evaluates; its metrics are its first policy's (the LMI
    switcher's, unless ``lmi_reference`` is false; every policy's are in ``evaluate/eval.json``)."""
    from coalenv.config import DesignOptions
    from coalenv.gains import design_gains

    run = trial.run_config()
    write_text(folder / "run_config.yml", yaml.safe_dump(run.to_dict(), sort_keys=False))
    if trial.hyperparams:
        write_text(folder / "hyperparams.yml", yaml.safe_dump({trial.env_id: trial.hyperparams}, sort_keys=False))
    train_cmd, eval_cmd = trial_commands(trial)
    lines = [shlex.join(c) for c in (train_cmd, eval_cmd) if c is not None]
    write_text(folder / "commands.txt", "# run from this folder to redo the trial\n" + "\n".join(lines) + "\n")
    t0 = time.perf_counter()
    # design (or load) the gains in this process: a trial has one CPU, and the cached table is
    # what the envs then load (the cache key does not depend on the number of processes)
    design_gains(run.platoon, DesignOptions(processes=1))
    t_design = time.perf_counter() - t0
    if train_cmd is not None:
        run_command(train_cmd, folder)
    t1 = time.perf_counter()
    run_command(eval_cmd, folder)
    t2 = time.perf_counter()
    doc = json.loads((folder / "evaluate" / "eval.json").read_text())
    label = next(iter(doc["policies"]))  # the trained model comes first (else the LMI switcher)
    entry = doc["policies"][label]
    metrics: dict[str, Any] = {m: entry[m]["mean"] for m in ("total", "J_x", "J_e", "comm", "links_mean", "switches")}
    metrics["total_std"] = entry["total"]["std"]
    vs = entry.get("vs_lmi") or {}  # none when the trial does not score the LMI switcher
    metrics["vs_lmi"] = vs.get("relative")
    metrics["vs_lmi_mean"] = vs.get("mean")
    metrics["vs_lmi_ci95"] = vs.get("ci95")
    # every other policy's mean total cost (a trial that trains nothing: every policy's, its own first)
    metrics["baselines"] = {n: e["total"]["mean"] for n, e in doc["policies"].items() if n != label or not trial.trains}
    metrics["episodes"] = doc["episodes"]
    return {"metrics": metrics, "timings": {"design_s": t_design, "train_s": t1 - t0 - t_design, "eval_s": t2 - t1}}


def node_id() -> str | None:
    """The id of the Ray node this process runs on (None outside Ray)."""
    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return None
    return ray.get_runtime_context().get_node_id()


def run_trial(trial: Trial, attempt: int, fn: TrialFn | None = None, env: Mapping[str, str] | None = None) -> dict:
    """Run one attempt of ``trial`` in a fresh temporary folder, on one thread.

    Never raises for an error of the trial itself: the outcome says ``ok`` or carries the error
    and its traceback; either way it carries the folder as a ``.tar.gz`` archive (bytes), and
    the host, process and Ray node that ran it.
    """
    for k, v in (env or {}).items():
        os.environ[k] = v
    for k in THREAD_VARS:
        os.environ[k] = "1"
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # reported by `coalenv train` with the install hint
        pass
    fn = fn or train_and_evaluate
    t0, started = time.perf_counter(), time.time()
    tmp = Path(tempfile.mkdtemp(prefix="coalenv-trial-"))
    folder = tmp / trial.id
    folder.mkdir()
    out: dict[str, Any] = {"ok": False, "attempt": attempt, "host": socket.gethostname(), "pid": os.getpid()}
    out["node"] = node_id()
    try:
        with open(folder / "log.txt", "w") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("default")
                try:
                    res = fn(trial, folder)
                    out.update(ok=True, metrics=res["metrics"], timings=res.get("timings", {}))
                except Exception as exc:  # the trial's own failure: reported, then retried by the driver
                    tb = traceback.format_exc()
                    print(tb, file=sys.stderr)
                    out.update(error=f"{type(exc).__name__}: {exc}", traceback=tb)
        out.setdefault("timings", {}).update(wall_s=time.perf_counter() - t0, start=started, end=time.time())
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tar:
            tar.add(folder, arcname=".")
        out["archive"] = buf.getvalue()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
