"""The same sweep trials as plain Ray tasks and as Ray Tune trials, side by side on 2 local CPUs.

Usage: python benchmarks/sweep_engines.py [--repeats 3] [--timesteps 2048] [--trivial 16]

Two workloads, each run by three engines in a rotating order on one local Ray instance with 2 CPUs:

- real: 8 tiny train-plus-evaluate trials (PPO, seeds 0-3 x N = 2, 4), each one call of
  `agents.sweep.run_trial` (the function a sweep's worker runs);
- trivial: ``--trivial`` trials whose trial function returns at once (`run_trial` with a
  function that trains nothing): what an engine costs per trial, apart from the work.

Engines: ``tasks`` (`ray.remote(num_cpus=1)(run_trial)`, what `coalenv sweep` uses; Ray reuses
its worker processes across tasks), ``tune`` (a function trainable calling `run_trial` and
reporting with `tune.report`, `tune.with_resources(..., {"cpu": 1})`, Tune's defaults: a new
actor process per trial) and ``tune-reuse`` (the same with ``reuse_actors=True``). Each engine's
wall time is measured from the submission of the first trial to the last result, Tune's
experiment set-up included. Also reported: the worker processes each engine used, and the
import of ``ray.tune`` in the driver. Writes benchmarks/results/sweep_engines.md. Needs Ray Tune,
which `coalenv sweep` does not use (``pip install 'ray[tune]'``; the ``rllib`` extra has it).
"""

from __future__ import annotations

import os

for _k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ENGINES = ("tasks", "tune", "tune-reuse")


def instant(trial, folder):
    """A trial function that trains nothing: the engine's own cost per trial."""
    return {"metrics": {"total": float(trial.seed)}, "timings": {}}


def run_tasks(ray, trials, fn, env):
    from agents.sweep import run_trial

    task = ray.remote(num_cpus=1, max_retries=0)(run_trial)
    return ray.get([task.remote(t, 1, fn, env) for t in trials])


def run_tune(trials, fn, env, reuse: bool, storage: Path):
    from ray import tune

    from agents.sweep import run_trial

    def trainable(config):
        out = run_trial(trials[config["i"]], 1, fn, env)
        out.pop("archive", None)
        tune.report({"total": out["metrics"]["total"], "pid": out["pid"], "ok": out["ok"]})

    tuner = tune.Tuner(
        tune.with_resources(trainable, {"cpu": 1}),
        param_space={"i": tune.grid_search(list(range(len(trials))))},
        tune_config=tune.TuneConfig(reuse_actors=reuse),
        run_config=tune.RunConfig(storage_path=str(storage), name="bench", verbose=0),
    )
    grid = tuner.fit()
    return [{"ok": r.error is None and r.metrics["ok"], "pid": r.metrics.get("pid"), "error": r.error} for r in grid]


def tune_import_s() -> float:
    code = "import time, ray; t = time.perf_counter(); from ray import tune; print(time.perf_counter() - t)"
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timesteps", type=int, default=2048, help="training steps per real trial")
    ap.add_argument("--trivial", type=int, default=16, help="number of trivial trials")
    args = ap.parse_args()
    cache = Path(tempfile.mkdtemp(prefix="sweep-engines-cache-"))
    os.environ["COALENV_CACHE_DIR"] = str(cache)
    env = {"COALENV_CACHE_DIR": str(cache)}

    import ray
    import torch

    from agents.sweep import load_sweep
    from benchmarks.sweep_speed import tiny_spec
    from coalenv import PlatoonConfig
    from coalenv.config import DesignOptions
    from coalenv.gains import design_gains

    spec = tiny_spec(args.timesteps, episodes=10)
    real = load_sweep(spec).trials
    trivial = load_sweep({**spec, "grid": {"seed": list(range(args.trivial))}}).trials
    for n in (2, 4):
        design_gains(PlatoonConfig(n_cars=n), DesignOptions(processes=1))
    imp = tune_import_s()
    times = {(w, e): [] for w in ("real", "trivial") for e in ENGINES}
    pids = {k: [] for k in times}
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        for rep in range(args.repeats):
            for workload, trials, fn in (("trivial", trivial, instant), ("real", real, None)):
                order = ENGINES[rep % 3 :] + ENGINES[: rep % 3]
                for engine in order:
                    storage = Path(tempfile.mkdtemp(prefix="sweep-engines-tune-"))
                    t0 = time.perf_counter()
                    if engine == "tasks":
                        outs = run_tasks(ray, trials, fn, env)
                    else:
                        outs = run_tune(trials, fn, env, engine == "tune-reuse", storage)
                    wall = time.perf_counter() - t0
                    shutil.rmtree(storage, ignore_errors=True)
                    bad = [o.get("error") for o in outs if not o["ok"]]
                    if bad:
                        raise RuntimeError(f"{engine}: trials failed: {bad}")
                    times[workload, engine].append(wall)
                    pids[workload, engine].append(len({o["pid"] for o in outs}))
                    n_pids = pids[workload, engine][-1]
                    print(f"repeat {rep}: {workload} {engine}: {wall:.1f} s, {n_pids} worker processes", flush=True)
    finally:
        ray.shutdown()
        shutil.rmtree(cache, ignore_errors=True)
    med = statistics.median
    lines = [
        "# Sweep engines: the same trials as Ray tasks and as Ray Tune trials",
        "",
        f"`python benchmarks/sweep_engines.py --repeats {args.repeats} --timesteps {args.timesteps} "
        f"--trivial {args.trivial}` (medians of {args.repeats}, one local Ray instance with 2 CPUs; "
        f"{platform.platform()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, Ray {ray.__version__}, "
        f"torch {torch.__version__}, one thread per process; the machine was shared with other work).",
        "",
        f"Real: 8 trials of PPO, {args.timesteps} steps, 10 held-out episodes of 10 s. Trivial: "
        f"{args.trivial} trials whose function returns at once.",
        "",
        "| workload | engine | wall (median) | per trial | vs tasks | worker processes | every run |",
        "|---|---|---|---|---|---|---|",
    ]
    for workload, n in (("real", len(real)), ("trivial", len(trivial))):
        base = med(times[workload, "tasks"])
        for e in ENGINES:
            m = med(times[workload, e])
            runs = ", ".join(f"{x:.1f}" for x in times[workload, e])
            lines.append(
                f"| {workload} | {e} | {m:.1f} s | {m / n:.2f} s | {m / base:.2f}x | "
                f"{max(pids[workload, e])} | {runs} s |"
            )
    lines += [
        "",
        f"`from ray import tune` in a fresh driver (after `import ray`): {imp:.1f} s.",
        "",
        "Worker processes: how many distinct processes ran the trials of one run. Ray tasks reuse "
        "the 2 workers (torch and Stable-Baselines3 imported once per worker); a Tune trial is an "
        "actor, a new process per trial unless `reuse_actors=True`.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    from coalenv.atomic import write_text

    p = write_text(ROOT / "benchmarks" / "results" / "sweep_engines.md", text)
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
