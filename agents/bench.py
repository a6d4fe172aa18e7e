"""`coalenv bench`: how design, decisions, the env and PPO scale with the platoon size N.

For every N (the chain graph, ``2^(N-1)`` topologies) it measures, in one run:

- **design**: a fresh design of every topology from scratch (no cache, in a
  new process with ``--processes`` workers), wall time in all and per
  topology, the median single-topology solve time, the topologies dropped
  and the peak resident memory of the parent and of its largest worker;
- **decision**: one `SwitchingRule.choose` over every certified topology,
  for the box method (N <= 6) and the ellipsoid method, median of
  ``--repeats`` blocks of calls at states drawn from the env;
- **env**: ``coalenv/Platoon-v0`` steps per second (one step = one decision
  period), random certified topologies;
- **PPO**: Stable-Baselines3 PPO training frames per second with the
  shipped hyperparameters (8 envs, one torch thread); skipped with a note
  when the RL extra is missing.

Everything runs on one BLAS thread per process.  Tables designed for the
decision, env and PPO columns are kept in ``--cache-dir`` (default
``benchmarks/runs/cache``), so a second run only re-measures.  Writes
``scaling.md``, ``scaling.json`` and ``scaling.png`` to ``--out``.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from coalenv.atomic import save_figure, write_json, write_text
from coalenv.errors import ConfigError, DesignError
from coalenv.threads import THREAD_VARS


def _design_in_fresh_process(n: int, processes: int) -> dict[str, Any]:
    """A fresh design of the N-car chain in a new interpreter; the table is saved to the bench cache.

    The process is started by multiprocessing's spawn, so it imports this module the way this
    process does (same import path, same working directory) and inherits the environment that
    `run_bench` set: one thread per library and ``COALENV_CACHE_DIR``.
    """
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_design_child, args=(n, processes, send), name=f"bench-design-N{n}")
    child.start()
    send.close()  # the child holds the only writing end: EOF if it dies without a word
    try:
        kind, payload = receive.recv()
    except EOFError:
        kind, payload = "error", "the process died without a result"
    child.join()
    if kind != "ok":
        raise DesignError(f"bench: the design of N={n} failed (exit code {child.exitcode}):\n{payload[-2000:]}")
    return payload


def _peak_rss_mb() -> float:
    """This process' peak resident memory (VmHWM, which, unlike ru_maxrss, starts afresh at exec)."""
    import resource

    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _design_child(n: int, processes: int, send) -> None:
    """In the fresh process: design, save, and send ``("ok", measurements)`` or ``("error", traceback)``."""
    try:
        send.send(("ok", _design_measured(n, processes)))
    except BaseException:
        import traceback

        send.send(("error", traceback.format_exc()))
        raise
    finally:
        send.close()


def _design_measured(n: int, processes: int) -> dict[str, Any]:
    import resource

    from coalenv import DesignOptions, PlatoonConfig
    from coalenv.gains import cache_path, design_table

    cfg = PlatoonConfig(n_cars=n)
    opt = DesignOptions(processes=processes)
    t0 = time.perf_counter()
    table = design_table(cfg, opt)  # no per-problem cache: every problem is solved
    wall = time.perf_counter() - t0
    table.save(cache_path(cfg, opt))
    solve = [g.time for _, g in table.items()]
    out = {
        "n_cars": n,
        "topologies": 1 << cfg.n_links,
        "certified": len(table),
        "dropped": {str(k): v for k, v in table.dropped.items()},
        "design_s": wall,
        "per_topology_s": wall / (1 << cfg.n_links),
        "median_solve_s": statistics.median(solve) if solve else float("nan"),
        "max_solve_s": max(solve) if solve else float("nan"),
        "parent_rss_mb": _peak_rss_mb(),
        "worker_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
        "processes": processes,
    }
    return out


def _table(n: int, processes: int):
    from coalenv import DesignOptions, PlatoonConfig
    from coalenv.gains import design_gains

    return design_gains(PlatoonConfig(n_cars=n), DesignOptions(processes=processes))


def synthetic_table(n: int, seed: int):
    """A table of the N-car chain with random positive definite certificates (timing only).

    Every one of the ``2^(N-1)`` topologies gets ``P = A Aᵀ / 7N + I`` of the real
    shape; nothing else is filled in.  The switching rule's cost depends on the
    shapes and the number of topologies, not on the values (apart from the
    Newton iteration count of the ellipsoid method, 4-5 on real tables).
    """
    from coalenv import DesignOptions, PlatoonConfig
    from coalenv.design import TopologyGains
    from coalenv.gains import GainTable

    cfg = PlatoonConfig(n_cars=n)
    rng = np.random.default_rng(seed)
    nxi = 7 * n
    z = np.zeros((1, 1))
    gains = {}
    for m in range(1 << cfg.n_links):
        a = rng.normal(size=(nxi, nxi))
        gains[m] = TopologyGains(m, z, z, z, a @ a.T / nxi + np.eye(nxi), z, 0.5, 0.1)
    return GainTable(cfg, DesignOptions(), gains, source="synthetic")


def _states(table, seed: int) -> list[tuple]:
    """What the agents know along a random run, decoded from the env's observation."""
    import gymnasium as gym

    rng = np.random.default_rng(seed)
    if table.source == "synthetic":  # no gains to run an env with: random states of the observation's scale
        cfg = table.config
        return [(rng.normal(scale=3, size=cfg.n_x), rng.normal(scale=5, size=cfg.n_u), 10.0, 0) for _ in range(8)]
    env = gym.make("coalenv/Platoon-v0", config=table.config, gain_table=table)
    layout = env.unwrapped.observation_layout
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(8):
        f = layout.decode(obs[None, :])
        out.append((f["xhat"][0], f["u"][0], float(f["rho"][0]), int(f["topology"][0])))
        obs, *_ = env.step(int(rng.choice(table.masks)))
    return out


def _decision_times(table, repeats: int, calls: int, seed: int) -> dict[str, float]:
    from coalenv.switching import MAX_BOX_STATES, SwitchingRule

    obs_states = _states(table, seed)
    out = {}
    methods = ["ellipsoid"] + (["box"] if table.config.n_x <= MAX_BOX_STATES else [])
    for method in methods:
        rule = SwitchingRule(table, method)
        blocks = []
        for r in range(repeats):
            t0 = time.perf_counter()
            for i in range(calls):
                xhat, u, rho, cur = obs_states[(i + r) % len(obs_states)]
                rule.choose(xhat, u, rho, cur)
            blocks.append((time.perf_counter() - t0) / calls)
        out[method] = statistics.median(blocks)
    return out


def _env_steps_per_s(table, steps: int, repeats: int, seed: int) -> float:
    import gymnasium as gym

    env = gym.make("coalenv/Platoon-v0", config=table.config, gain_table=table)
    rng = np.random.default_rng(seed)
    acts = rng.choice(np.array(table.masks), size=steps)
    rates = []
    for r in range(repeats):
        env.reset(seed=seed + r)
        t0 = time.perf_counter()
        for a in acts:
            _, _, term, trunc, _ = env.step(int(a))
            if term or trunc:
                env.reset()
        rates.append(steps / (time.perf_counter() - t0))
    return statistics.median(rates)


def _ppo_fps(table, timesteps: int, seed: int) -> float | str:
    try:
        import torch
        from stable_baselines3 import PPO
    except ImportError:
        return "RL extra not installed"
    from .common import RunConfig
    from .train import load_hyperparams, make_train_env

    torch.set_num_threads(1)
    from coalenv.episode import EnvOptions

    # a learner's Discrete(2^L) space includes any topology the design dropped: keep the current one then
    run = RunConfig(platoon=table.config, env=EnvOptions(uncertified_action="keep" if table.dropped else "error"))
    hp = load_hyperparams("ppo", run.env_id)
    n_envs = int(hp.pop("n_envs", 8))
    policy = hp.pop("policy", "MlpPolicy")
    venv = make_train_env(run, n_envs, seed)
    model = PPO(policy, venv, seed=seed, device="cpu", verbose=0, **hp)
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    fps = model.num_timesteps / (time.perf_counter() - t0)
    venv.close()
    return fps


def run_bench(
    sizes: list[int],
    design_sizes: list[int],
    out: Path,
    processes: int = 2,
    repeats: int = 3,
    ppo_steps: int = 8192,
    env_steps: int = 2000,
    cache_dir: Path | None = None,
    progress: bool = True,
    synthetic_sizes: list[int] | None = None,
) -> dict[str, Any]:
    """Measure every column for every N; write ``scaling.md``/``.json``/``.png`` to ``out``.

    ``synthetic_sizes`` (a subset of ``sizes``) get only the decision column,
    timed on `synthetic_table` certificates, for sizes too slow to design here.
    """
    synthetic_sizes = list(synthetic_sizes or [])
    if set(synthetic_sizes) & set(design_sizes):
        raise ConfigError("sizes: a size cannot be both designed and synthetic")
    for n in sizes + design_sizes + synthetic_sizes:
        if not 2 <= n <= 10:
            raise ConfigError(f"sizes: expected N in [2, 10] but found {n}")
    missing = sorted((set(design_sizes) | set(synthetic_sizes)) - set(sizes))
    if missing:
        raise ConfigError(f"design sizes {missing} are not among the sizes {sizes}")
    for k in THREAD_VARS:
        os.environ[k] = "1"  # takes effect for this process' later imports and every child
    cache_dir = Path(cache_dir or Path("benchmarks") / "runs" / "cache")
    os.environ["COALENV_CACHE_DIR"] = str(cache_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in sizes:
        row: dict[str, Any] = {"n_cars": n, "topologies": 1 << (n - 1)}
        if n in design_sizes:
            if progress:
                print(f"N={n}: designing {1 << (n - 1)} topologies from scratch ...", flush=True)
            row["design"] = _design_in_fresh_process(n, processes)
        if n in synthetic_sizes:
            if progress:
                print(f"N={n}: decisions on synthetic certificates ...", flush=True)
            row["certified"] = "synthetic"
            row["decision_s"] = _decision_times(synthetic_table(n, seed=n), repeats, calls=20, seed=n)
            row["env_steps_per_s"] = "-"
            row["ppo_fps"] = "-"
            rows.append(row)
            if progress:
                print("  " + _row_text(row), flush=True)
            continue
        if progress:
            print(f"N={n}: decisions, env and PPO ...", flush=True)
        table = _table(n, processes)
        row["certified"] = len(table)
        row["table_dropped"] = {str(k): v for k, v in table.dropped.items()}
        row["table_source"] = table.source
        row["decision_s"] = _decision_times(table, repeats, calls=200 if n <= 6 else 50, seed=n)
        row["env_steps_per_s"] = _env_steps_per_s(table, env_steps, repeats, seed=n)
        row["ppo_fps"] = _ppo_fps(table, ppo_steps, seed=n) if ppo_steps > 0 else "skipped"
        rows.append(row)
        if progress:
            print("  " + _row_text(row), flush=True)
    meta = {
        "command": "coalenv bench " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["bench"] else "coalenv bench",
        "date": time.strftime("%Y-%m-%d"),
        "cpus": os.cpu_count(),
        "processes": processes,
        "repeats": repeats,
        "ppo_steps": ppo_steps,
    }
    result = {"meta": meta, "rows": rows}
    write_json(out / "scaling.json", result)
    write_text(out / "scaling.md", scaling_markdown(result))
    try:
        plot_scaling(result, out / "scaling.png")
    except ImportError:
        print("matplotlib is missing: no scaling.png")
    return result


def _fmt(v: Any, spec: str) -> str:
    return format(v, spec) if isinstance(v, (int, float)) else str(v)


def _row_text(row: dict[str, Any]) -> str:
    d = row.get("design")
    parts = [f"N={row['n_cars']}"]
    if d:
        parts.append(f"design {d['design_s']:.1f} s ({d['per_topology_s']:.2f} s/topology)")
    parts += [f"decision {k} {v * 1e3:.3f} ms" for k, v in row["decision_s"].items()]
    parts.append(f"env {_fmt(row['env_steps_per_s'], '.0f')} steps/s")
    parts.append(f"PPO {_fmt(row['ppo_fps'], '.0f')} fps")
    return ", ".join(parts)


def scaling_markdown(result: dict[str, Any]) -> str:
    m = result["meta"]
    lines = [
        "# Scaling in N (`coalenv bench`)",
        "",
        f"Measured {m['date']} on {m['cpus']} cores with `{m['command']}`: the chain graph, "
        f"design from scratch with {m['processes']} worker processes (one thread each), medians of "
        f"{m['repeats']} repeats for decisions and env steps, one BLAS/torch thread.",
        "",
        "| N | topologies | certified | design total [s] | per topology [s] | median solve [s] | "
        "peak RSS parent / worker [MB] | decision box [ms] | decision ellipsoid [ms] | env steps/s | PPO fps |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        d = r.get("design")
        dec = r["decision_s"]
        cells = [
            str(r["n_cars"]),
            str(r["topologies"]),
            str(r["certified"]),
            f"{d['design_s']:.1f}" if d else "-",
            f"{d['per_topology_s']:.3f}" if d else "-",
            f"{d['median_solve_s']:.3f}" if d else "-",
            f"{d['parent_rss_mb']:.0f} / {d['worker_rss_mb']:.0f}" if d else "-",
            f"{dec['box'] * 1e3:.3f}" if "box" in dec else "- (N > 6)",
            f"{dec['ellipsoid'] * 1e3:.3f}",
            _fmt(r["env_steps_per_s"], ".0f"),
            _fmt(r["ppo_fps"], ".0f"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    drops = [(r["n_cars"], k, v) for r in result["rows"] if r.get("design") for k, v in r["design"]["dropped"].items()]
    drops += [
        (r["n_cars"], k, v)
        for r in result["rows"]
        if not r.get("design")
        for k, v in r.get("table_dropped", {}).items()
    ]
    lines.append("")
    if drops:
        lines.append("Dropped topologies (reason kept, never used):")
        lines += [f"- N={n}, mask {k}: {v}" for n, k, v in drops]
    else:
        lines.append("No topology was dropped.")
    if any(r["certified"] == "synthetic" for r in result["rows"]):
        lines += [
            "",
            "Rows marked `synthetic` were not designed here (too slow for this run): their decision time is "
            "measured on random positive definite certificates of the real shapes, one per topology "
            "(`agents.bench.synthetic_table`); the rule's cost depends on the shapes and the number of "
            "topologies, not on the values.",
        ]
    return "\n".join(lines) + "\n"


def plot_scaling(result: dict[str, Any], path: Path) -> Path:
    from coalenv.plotting import pyplot_module

    plt = pyplot_module()
    rows = result["rows"]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    dn = [r["n_cars"] for r in rows if r.get("design")]
    if dn:
        ax = axes[0]
        ax.semilogy(dn, [r["design"]["design_s"] for r in rows if r.get("design")], "o-", label="total")
        ax.semilogy(dn, [r["design"]["per_topology_s"] for r in rows if r.get("design")], "s--", label="per topology")
        ax.set(title="design from scratch", xlabel="N", ylabel="s")
        ax.legend()
    ax = axes[1]
    for method, marker in (("box", "o-"), ("ellipsoid", "s-")):
        pts = [(r["n_cars"], r["decision_s"][method] * 1e3) for r in rows if method in r["decision_s"]]
        if pts:
            ax.semilogy(*zip(*pts), marker, label=method)
    ax.set(title="one decision (all topologies)", xlabel="N", ylabel="ms")
    ax.legend()
    es = [(r["n_cars"], r["env_steps_per_s"]) for r in rows if isinstance(r["env_steps_per_s"], (int, float))]
    if es:
        axes[2].plot(*zip(*es), "o-")
    axes[2].set(title="Platoon-v0 steps/s", xlabel="N")
    pp = [(r["n_cars"], r["ppo_fps"]) for r in rows if isinstance(r["ppo_fps"], (int, float))]
    if pp:
        axes[3].plot(*zip(*pp), "o-")
    axes[3].set(title="PPO training fps", xlabel="N")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def rewrite(out: Path) -> None:
    """Redraw ``scaling.md`` and ``scaling.png`` from ``scaling.json`` (no measurement)."""
    result = json.loads((out / "scaling.json").read_text())
    write_text(out / "scaling.md", scaling_markdown(result))
    plot_scaling(result, out / "scaling.png")
