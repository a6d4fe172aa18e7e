"""8 tiny sweep trials on 1 and on 2 local Ray workers, side by side in one run.

Usage: python benchmarks/sweep_speed.py [--repeats 3] [--timesteps 24576]

Three measurements of the same 8 trials (PPO, seeds 0-3 x N = 2, 4), in a rotating order:

- serial (the baseline of the target): `agents.sweep.run_sweep` on a local Ray instance with
  1 CPU, so one trial after the other, end to end (validation, the trials as Ray tasks, the
  worker's imports of torch and Stable-Baselines3, unpacking, the results table and plots);
- 2 workers: the same on a local Ray instance with 2 CPUs;
- in-process, for reference: the very function a Ray worker runs (`agents.sweep.run_trial`)
  called for the 8 trials one after the other in this process, without Ray, imports done.

`ray.init` is timed apart from the sweeps and reported. Target: 2 workers <= 0.6x serial.
Every process runs on one thread. Writes benchmarks/results/sweep_speed.md, with the load
average before each measurement (the machine is shared).
"""

from __future__ import annotations

import os

for _k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET = 0.6


def busy_seconds() -> float:
    """CPU seconds the whole machine has been busy (every process, every core), from /proc/stat."""
    try:
        with open("/proc/stat") as fh:
            f = [int(x) for x in fh.readline().split()[1:]]
    except OSError:
        return float("nan")
    idle = f[3] + (f[4] if len(f) > 4 else 0)
    return (sum(f[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def tiny_spec(timesteps: int, episodes: int = 20) -> dict:
    """8 tiny PPO trials: seeds 0-3 x N = 2, 4, ``timesteps`` steps, ``episodes`` held-out episodes."""
    return {
        "name": "speed",
        "trial": {
            "algo": "ppo",
            "timesteps": timesteps,
            "n_envs": 2,
            "hyperparams": {"ppo": {"n_steps": 128, "batch_size": 128, "n_epochs": 4}},
            "eval_episodes": episodes,
            "policies": ["lmi"],
            "plots": False,
            "env": {"horizon_s": 10.0},
        },
        "grid": {"seed": [0, 1, 2, 3], "n_cars": [2, 4]},
    }


def wait_until_quiet(limit_s: float) -> float:
    """Wait (at most ``limit_s``) until the machine has been nearly idle for 5 s; returns the seconds waited."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < limit_s:
        b0 = busy_seconds()
        time.sleep(5.0)
        if (busy_seconds() - b0) / 5.0 < 0.3:
            break
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timesteps", type=int, default=24576, help="training steps per trial")
    ap.add_argument(
        "--wait-quiet", type=float, default=120.0, help="before each run, wait up to S s for an idle machine"
    )
    args = ap.parse_args()
    cache = Path(tempfile.mkdtemp(prefix="sweep-speed-cache-"))
    os.environ["COALENV_CACHE_DIR"] = str(cache)

    import ray
    import stable_baselines3  # noqa: F401
    import torch

    from agents import sweep as sw
    from coalenv import PlatoonConfig
    from coalenv.config import DesignOptions
    from coalenv.gains import design_gains

    torch.set_num_threads(1)
    spec = tiny_spec(args.timesteps)
    trials = sw.load_sweep(spec).trials
    assert len(trials) == 8
    for n in (2, 4):  # both sides find the gain tables designed
        design_gains(PlatoonConfig(n_cars=n), DesignOptions(processes=1))
    times: dict[str, list[float]] = {"in-process": [], "ray1": [], "ray2": []}
    inits: dict[str, list[float]] = {"ray1": [], "ray2": []}
    loads: dict[str, list[float]] = {k: [] for k in times}
    busy: dict[str, list[float]] = {k: [] for k in times}
    walls: list[float] = []

    def in_process() -> None:
        for t in trials:
            res = sw.run_trial(t, 1, env={"COALENV_CACHE_DIR": str(cache)})
            if not res["ok"]:
                raise RuntimeError(f"trial {t.id} failed in-process: {res['error']}")
            walls.append(res["timings"]["wall_s"])

    def on_ray(cpus: int) -> None:
        out = Path(tempfile.mkdtemp(prefix="sweep-speed-out-")) / "sweep"
        t0 = time.perf_counter()
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        inits[f"ray{cpus}"].append(time.perf_counter() - t0)
        try:
            t0 = time.perf_counter()
            res = sw.run_sweep(spec, out, log=lambda s: None)
            times[f"ray{cpus}"].append(time.perf_counter() - t0)
        finally:
            ray.shutdown()
        shutil.rmtree(out.parent, ignore_errors=True)
        if res.failed:
            raise RuntimeError(f"trials failed on Ray: {res.failed}")

    runs = {"in-process": in_process, "ray1": lambda: on_ray(1), "ray2": lambda: on_ray(2)}
    order = list(runs)
    for rep in range(args.repeats):
        for name in order[rep % 3 :] + order[: rep % 3]:
            waited = wait_until_quiet(args.wait_quiet)
            loads[name].append(os.getloadavg()[0])
            t0, b0 = time.perf_counter(), busy_seconds()
            runs[name]()
            wall = time.perf_counter() - t0
            busy[name].append((busy_seconds() - b0) / wall)  # cores busy on average, ours and others'
            if name == "in-process":
                times[name].append(wall)
            print(
                f"repeat {rep}: {name} {times[name][-1]:.1f} s (load average before: {loads[name][-1]:.2f}; "
                f"cores busy during: {busy[name][-1]:.2f}; waited {waited:.0f} s for a quiet machine)",
                flush=True,
            )
    shutil.rmtree(cache, ignore_errors=True)
    med = statistics.median
    serial, two, inproc = med(times["ray1"]), med(times["ray2"]), med(times["in-process"])
    ratio = two / serial
    ratio_init = (two + med(inits["ray2"])) / (serial + med(inits["ray1"]))

    def every(name: str) -> str:
        t = ", ".join(f"{x:.1f}" for x in times[name])
        return f"{t} s (cores busy: " + ", ".join(f"{x:.2f}" for x in busy[name]) + ")"

    lines = [
        "# Sweep speed: 8 tiny trials on 1 and on 2 local Ray workers",
        "",
        f"`python benchmarks/sweep_speed.py --repeats {args.repeats} --timesteps {args.timesteps}` "
        f"(medians of {args.repeats}; {platform.platform()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, Ray {ray.__version__}, torch {torch.__version__}, one thread per process).",
        "",
        f"Trials: PPO, {args.timesteps} training steps with 2 envs, then 20 held-out episodes of 10 s "
        f"scored for the model and the LMI switcher; seeds 0-3 x N = 2, 4. One trial in-process: "
        f"{med(walls):.1f} s median ({min(walls):.1f}-{max(walls):.1f} s).",
        "",
        "| measurement | measured | target |",
        "|---|---|---|",
        f"| serial: `run_sweep` on 1 Ray worker, end to end | {serial:.1f} s | - |",
        f"| `run_sweep` on 2 Ray workers, end to end | {two:.1f} s | - |",
        f"| **2 workers / serial** | **{ratio:.2f}x** | <= {TARGET}x |",
        f"| the same with `ray.init` counted on both sides | {ratio_init:.2f}x | - |",
        f"| `ray.init` of a local instance (1 / 2 CPUs) | {med(inits['ray1']):.1f} s / "
        f"{med(inits['ray2']):.1f} s | - |",
        f"| reference: the 8 trials in-process, no Ray, imports done | {inproc:.1f} s (2 workers / this: "
        f"{two / inproc:.2f}x) | - |",
        "",
        f"Every run: 1 worker {every('ray1')}; 2 workers {every('ray2')}; in-process {every('in-process')}.",
        "",
        "Cores busy: the machine's busy CPU time over the run's wall time, from /proc/stat, this "
        "benchmark's processes and any others together (2.00 = both cores). Alone, a 1-worker or "
        "in-process run keeps about one core busy and a 2-worker run about two; more than that is "
        "other work on the machine, which slows the runs it overlaps.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    p = ROOT / "benchmarks" / "results" / "sweep_speed.md"
    from coalenv.atomic import write_text

    write_text(p, text)
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
