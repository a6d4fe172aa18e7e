"""`coalenv evaluate`: every policy on the same held-out initial conditions, with paired statistics.

Held-out initial conditions come from `agents.common.heldout_initial_states`
(a random stream that training never uses). Every policy, classical or
learned, runs on the very same list; per policy the evaluator reports mean,
std and a 95 % t-interval of the total cost and its parts, the paired
difference against the LMI switcher with its interval, and the regret
against the lookahead oracle.
"""

from __future__ import annotations

import math
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coalenv.errors import ConfigError, MissingFileError
from coalenv.topology import mask_to_action
from coalenv.validate import integer

from .common import (
    ALGOS,
    ENV_IDS,
    HELDOUT_TAG,
    SHIELDED_ID,
    RunConfig,
    check_spaces,
    heldout_initial_states,
    unknown_name_error,
)

BUILTIN = ("lmi", "centralized", "decentralized", "random", "oracle")
#: Reference rows: the cheapest schedule of each episode in hindsight, free or certified.
HINDSIGHT = ("hindsight", "hindsight:paper", "hindsight:B")
METRICS = ("total", "J_x", "J_e", "comm", "links_mean", "switches")


@dataclass
class PolicyRunner:
    """A named policy and the env it runs in (single-agent or PettingZoo)."""

    name: str
    policy: Any
    env: Any
    multi_agent: bool = False

    def episode(self, x0: np.ndarray, xhat0: np.ndarray, seed: int) -> dict[str, Any]:
        """One episode from ``(x0, xhat0)``; ``seed`` fixes its disturbances (the same for every policy)."""
        opts = {"initial_state": x0, "initial_estimate": xhat0}
        steps = self._steps_ma(opts, seed) if self.multi_agent else self._steps(opts, seed)
        prev = next(steps)  # the topology before the first decision
        out = {"total": 0.0, "J_x": 0.0, "J_e": 0.0, "comm": 0.0}
        tops = []
        switches = 0
        for info in steps:
            for k in out:
                out[k] += info[f"cost_{k}"]
            top = int(info["topology"])
            switches += top != prev
            prev = top
            tops.append(top)
        return out | {
            "links_mean": float(np.mean([bin(m).count("1") for m in tops])),
            "switches": switches,
            "topologies": tops,
        }

    def _steps(self, opts: dict, seed: int):
        """Yield the initial topology, then every step's info (single-agent env)."""
        obs, info = self.env.reset(seed=seed, options=opts)
        yield info["topology"]
        done = False
        while not done:
            action, _ = self.policy.predict(obs, deterministic=True)
            obs, _, te, tr, info = self.env.step(action)
            done = te or tr
            yield info

    def _steps_ma(self, opts: dict, seed: int):
        """Yield the initial topology, then every step's info (PettingZoo env, shared policy)."""
        env = self.env
        obs, infos = env.reset(seed=seed, options=opts)
        yield next(iter(infos.values()))["topology"]
        while env.agents:
            batch = np.stack([obs[a] for a in env.possible_agents])
            acts, _ = self.policy.predict(batch, deterministic=True)
            obs, _, _, _, infos = env.step(dict(zip(env.possible_agents, acts)))
            yield next(iter(infos.values()))


@dataclass
class HindsightRunner:
    """A reference row: the cheapest schedule of each episode, known in hindsight
    (`coalenv.bounds.hindsight_bound`), free or under a certificate.

    Its cost is the schedule's, simulated as the env charges it; ``lower_bound`` and
    ``gap`` say how far from proven optimal that schedule is. No policy that decides
    from what it has seen so far can cost less than ``lower_bound`` on the episode.

    Every schedule is replayed in the env on the same episode (``reset(seed, options)``, then
    its topologies as actions): a bound whose cost is not what the env charges for its own
    schedule is not a bound of this env's episodes and is refused (`ConfigError`), never
    reported.
    """

    name: str
    certificate: str | float | None
    env: Any

    def episode(self, x0: np.ndarray, xhat0: np.ndarray, seed: int) -> dict[str, Any]:
        from coalenv.bounds import hindsight_bound

        base = self.env.unwrapped
        opts = {"initial_state": x0, "initial_estimate": xhat0}
        b = hindsight_bound(base.gain_table, base.options, seed, opts, certificate=self.certificate)
        charged = self.env_cost(b.schedule, opts, seed)
        if not math.isclose(charged, b.cost, rel_tol=REPLAY_RTOL, abs_tol=1e-6):
            raise ConfigError(
                f"policies: {self.name}: its schedule costs {b.cost:.6g} by the bound but {charged:.6g} in the env "
                f"(episode seed {seed}): the bound does not describe this env's episodes "
                f"(link_loss = {base.options.link_loss:g}, link_burst = {base.options.link_burst:g})"
            )
        tops = list(b.topologies)  # applied, as the policies' rows count them (links can fail)
        # every link is on at reset
        switches = sum(a != b for a, b in zip([base.n_topologies - 1, *tops[:-1]], tops))
        return {
            "total": b.cost,
            "J_x": b.J_x,
            "J_e": b.J_e,
            "comm": b.comm,
            "links_mean": float(np.mean([bin(m).count("1") for m in tops])),
            "switches": switches,
            "topologies": tops,
            "lower_bound": b.lower_bound,
            "gap": b.gap,
        }

    def env_cost(self, schedule, opts: dict, seed: int) -> float:
        """The env's summed ``cost_total`` of ``schedule`` (link bitmasks) on the episode ``seed``."""
        import gymnasium as gym

        env = self.env
        space = env.action_space
        env.reset(seed=seed, options=opts)
        total = 0.0
        fmt, n_links = ("discrete", 0) if isinstance(space, gym.spaces.Discrete) else ("multibinary", space.n)
        for top in schedule:
            _, _, te, tr, info = env.step(mask_to_action(top, fmt, n_links))
            total += info["cost_total"]
            if te or tr:
                break
        return total


#: How closely the env must charge a hindsight schedule what the bound says it costs.
REPLAY_RTOL = 1e-6


def hindsight_certificate(name: str) -> str | float | None | bool:
    """The certificate of a ``hindsight``, ``hindsight:paper`` or ``hindsight:B`` row (False: not one)."""
    if name == "hindsight":
        return None
    m = re.fullmatch(r"hindsight:(.+)", name)
    if not m:
        return False
    if m.group(1) == "paper":
        return "paper"
    try:
        budget = float(m.group(1))
    except ValueError:
        raise ConfigError(
            f"policies: {name!r}: expected hindsight, hindsight:paper or hindsight:B with a budget B >= 0"
        ) from None
    from coalenv.switching import check_budget

    return check_budget(budget, f"policies: {name}: the budget")


def make_runner(name: str, run: RunConfig, seed: int) -> PolicyRunner | HindsightRunner:
    """A built-in policy by name, a hindsight reference row, or a trained model by its path.

    The built-in policies and the hindsight rows run in the plain single-agent env of ``run``'s
    platoon and options, whatever ``run``'s env (a shield is a trained model's, not theirs); a
    trained model runs in the env it was trained in (`load_model_runner`)."""
    from baselines import FixedTopology, LMISwitcher, LookaheadOracle, RandomTopology

    plain = RunConfig("coalenv/Platoon-v0", run.platoon, run.env, scenario=run.scenario)
    cert = hindsight_certificate(name)
    if cert is not False:
        return HindsightRunner(name, cert, plain.make_env())

    m = re.fullmatch(r"oracle:(\d+)", name)
    if m:  # a deeper lookahead: oracle:D tries every sequence of D topologies
        env = plain.make_env(observe="true")
        return PolicyRunner(name, LookaheadOracle.from_env(env, depth=int(m.group(1))), env)
    m = re.fullmatch(r"lmi:(box|ellipsoid)", name)
    if m:  # the LMI switcher with an explicit worst-case method
        env = plain.make_env()
        return PolicyRunner(name, LMISwitcher.from_env(env, worst_case=m.group(1)), env)
    if name in BUILTIN:
        env = plain.make_env(observe="true") if name == "oracle" else plain.make_env()
        policy = {
            "lmi": lambda: LMISwitcher.from_env(env),
            "centralized": lambda: FixedTopology.from_env(env, "centralized"),
            "decentralized": lambda: FixedTopology.from_env(env, "decentralized"),
            "random": lambda: RandomTopology.from_env(env, seed=seed),
            "oracle": lambda: LookaheadOracle.from_env(env),
        }[name]()
        return PolicyRunner(name, policy, env)
    path = Path(name)
    if not path.exists():
        if "/" in name or name.endswith(".zip"):
            raise MissingFileError(f"{name}: no model there")
        valid = [*BUILTIN, "lmi:box", "lmi:ellipsoid", "oracle:DEPTH", *HINDSIGHT, "PATH_TO_MODEL"]
        raise unknown_name_error("policy", name, valid)
    return load_model_runner(path, run)


def load_model_runner(path: Path, run: RunConfig) -> PolicyRunner:
    """Load a model saved by `coalenv train` and build the env it needs on ``run``'s platoon."""
    import yaml

    from .train import algo_class

    model_path = path / "model.zip" if path.is_dir() else path
    # the run folder: the model's own folder, or one up for best/ and checkpoints/
    folder = next((f for f in (model_path.parent, model_path.parent.parent) if (f / "args.yml").exists()), None)
    if folder is None:
        raise MissingFileError(
            f"{model_path}: no args.yml beside it or one folder up (was it saved by `coalenv train`?)"
        )
    args_path = folder / "args.yml"
    try:
        args = yaml.safe_load(args_path.read_text())
    except yaml.YAMLError:
        args = None
    if not (isinstance(args, dict) and args.get("algo") in ALGOS and args.get("env") in ENV_IDS):
        raise ConfigError(f"{args_path}: not an args.yml written by `coalenv train` (no valid algo and env)")
    try:
        model = algo_class(args["algo"]).load(model_path, device="cpu")
    except (ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise ConfigError(f"{model_path}: not a {args['algo']} model that Stable-Baselines3 can load ({why})") from None
    env_id = args["env"]
    label = f"{args['algo']}:{folder.name}" + ("" if model_path.parent == folder else f"/{model_path.stem}")
    hint = f"it was trained with {folder / 'config.yml'}: pass it with --config"
    trained = RunConfig.from_file(folder / "config.yml") if (folder / "config.yml").exists() else None
    if trained is not None and (trained.platoon, trained.env) != (run.platoon, run.env):
        import warnings

        warnings.warn(f"{label}: evaluated on another platoon or env options than it was trained on", stacklevel=2)
    own = RunConfig(env_id, run.platoon, run.env, scenario=run.scenario)
    if own.multi_agent:
        env = own.make_parallel_env()
        check_spaces(model, _AgentSpaces(env), str(model_path), hint)
        return PolicyRunner(label, model, env, multi_agent=True)
    shielded = env_id == SHIELDED_ID
    # a shielded model runs behind the shield (and its budget) it was trained with
    budget = (trained.shield_budget if trained is not None else run.shield_budget) if shielded else 0.0
    model_run = RunConfig(SHIELDED_ID if shielded else "coalenv/Platoon-v0", run.platoon, run.env, budget, run.scenario)
    env = model_run.make_env()
    check_spaces(model, env, str(model_path), hint)
    return PolicyRunner(label, model, env)


class _AgentSpaces:
    def __init__(self, penv: Any) -> None:
        a = penv.possible_agents[0]
        self.observation_space = penv.observation_space(a)
        self.action_space = penv.action_space(a)


def summarize(values: list[float]) -> dict[str, Any]:
    """Mean, std (ddof 1) and the 95 % t-interval of the mean."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    n = x.size
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if n > 1 else 0.0
    if n < 2:  # no interval from one sample (and NaN is not JSON)
        return {"mean": mean, "std": std, "ci95": None}
    half = float(stats.t.ppf(0.975, n - 1) * std / math.sqrt(n))
    return {"mean": mean, "std": std, "ci95": [mean - half, mean + half]}


def evaluate(
    names: list[str],
    run: RunConfig,
    episodes: int = 100,
    seed: int = 0,
    states: list[tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[str, Any]:
    """Run every policy on the same initial conditions; return the JSON document."""
    if not names:
        raise ConfigError("policies: expected at least one policy name")
    # one episode is allowed: its statistics have no interval (ci95 None, "-" in the table)
    episodes = integer("episodes", episodes, 1)
    seed = integer("seed", seed, 0)
    given = states is not None
    states = states if given else heldout_initial_states(run, episodes, seed)
    # one disturbance seed per episode, shared by every policy (paired comparison)
    ep_seeds = [int(s) for s in np.random.SeedSequence([HELDOUT_TAG, seed, 1]).generate_state(len(states))]
    runners = [make_runner(n, run, seed) for n in names]
    results: dict[str, Any] = {}
    for r in runners:
        eps = [r.episode(x0, xh0, s) for (x0, xh0), s in zip(states, ep_seeds)]
        entry = {m: summarize([e[m] for e in eps]) for m in METRICS}
        entry["per_episode"] = eps
        results[r.name] = entry
    for name, ref_key in (("lmi", "vs_lmi"), ("oracle", "regret_vs_oracle")):
        if name in results:
            ref = [e["total"] for e in results[name]["per_episode"]]
            for entry in results.values():
                d = [e["total"] - b for e, b in zip(entry["per_episode"], ref)]
                s = summarize(d)
                s["relative"] = s["mean"] / float(np.mean(ref))
                entry[ref_key] = s
    bound_name = next((n for n in names if hindsight_certificate(n) is None), None)
    if bound_name is not None:  # the exact free bound: regret and the share of the room LMI -> bound
        lower = [e["lower_bound"] for e in results[bound_name]["per_episode"]]
        lmi = [e["total"] for e in results["lmi"]["per_episode"]] if "lmi" in results else None
        for entry in results.values():
            total = [e["total"] for e in entry["per_episode"]]
            s = summarize([t - lb for t, lb in zip(total, lower)])
            s["relative"] = s["mean"] / float(np.mean(lower))
            entry["regret_vs_bound"] = s
            if lmi is not None:
                room = float(np.mean(lmi) - np.mean(lower))
                entry["room_captured"] = float(np.mean(lmi) - np.mean(total)) / room if room > 0 else None
    return {
        "episodes": len(states),
        "seed": seed,
        "config": run.to_dict(),
        "initial_states": "given" if given else "agents.common.heldout_initial_states",
        "policies": results,
    }


def _ci(ci: list[float] | None, fmt: str) -> str:
    """A 95 % interval as ``[low, high]``, or ``-`` when there is none (one episode)."""
    return f"[{ci[0]:{fmt}}, {ci[1]:{fmt}}]" if ci else "-"


def markdown_table(doc: dict[str, Any]) -> str:
    pol = doc["policies"]
    head = ["policy", "total cost (mean ± std)", "95 % CI", "J_x", "J_e", "comm", "links on", "switches"]
    head += ["vs LMI (paired, 95 % CI of the difference)", "regret vs oracle"]
    with_bound = any("regret_vs_bound" in e for e in pol.values())
    if with_bound:
        head += ["regret vs the free bound (95 % CI)", "room LMI → bound captured"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, e in pol.items():
        t = e["total"]
        vs = e.get("vs_lmi")
        rg = e.get("regret_vs_oracle")
        vs_s = f"{100 * vs['relative']:+.2f} % {_ci(vs['ci95'], '+.1f')}" if vs and name != "lmi" else "-"
        rg_s = f"{rg['mean']:.1f} ({100 * rg['relative']:+.2f} %)" if rg else "-"
        ci_s = _ci(t["ci95"], ".1f")
        row = (
            f"| {name} | {t['mean']:.1f} ± {t['std']:.1f} | {ci_s} "
            f"| {e['J_x']['mean']:.1f} | {e['J_e']['mean']:.2f} | {e['comm']['mean']:.1f} "
            f"| {e['links_mean']['mean']:.2f} | {e['switches']['mean']:.2f} | {vs_s} | {rg_s} |"
        )
        if with_bound:
            b = e["regret_vs_bound"]
            ci = f" [{b['ci95'][0]:+.1f}, {b['ci95'][1]:+.1f}]" if b["ci95"] else ""
            room = e.get("room_captured")
            row += f" {b['mean']:+.1f} ({100 * b['relative']:+.2f} %){ci} | "
            row += ("-" if room is None else f"{100 * room:.0f} %") + " |"
        lines.append(row)
    return "\n".join(lines)


def output_paths(json_path: str | Path) -> tuple[Path, Path, Path]:
    """The JSON, markdown and CSV files of ``--json PATH`` (the two others beside it)."""
    p = Path(json_path)
    return p, p.with_suffix(".md"), p.with_suffix(".csv")


def check_outputs(json_path: str | Path | None, plots: str | Path | None) -> None:
    """Fail before any episode when the outputs cannot be written: ``--json`` must name a .json
    file (the markdown and CSV files beside it never take its name) in a folder this process
    can write in, and ``--plots`` a folder it can write in or create."""
    from coalenv.atomic import check_output_file, check_output_folder

    if json_path:
        check_output_file(json_path, ".json", "--json")
    if plots:
        check_output_folder(plots, "--plots")


def write_outputs(doc: dict[str, Any], json_path: str | Path | None, plots: str | Path | None) -> list[Path]:
    from coalenv.atomic import write_csv, write_json, write_text

    check_outputs(json_path, plots)
    written = []
    if json_path:
        p, md, csv_path = output_paths(json_path)
        write_json(p, doc)
        write_text(md, markdown_table(doc) + "\n")
        rows = [
            [name, i, *[ep[m] for m in METRICS], " ".join(map(str, ep["topologies"]))]
            for name, e in doc["policies"].items()
            for i, ep in enumerate(e["per_episode"])
        ]
        write_csv(csv_path, ["policy", "episode", *METRICS, "topologies"], rows)
        written += [p, md, csv_path]
    if plots:
        written += plot_evaluation(doc, plots)
    return written


def run_platoon(doc: dict[str, Any]):
    """The platoon config an evaluation document was made on."""
    from coalenv import PlatoonConfig

    return PlatoonConfig.from_dict(doc["config"]["platoon"])


def plot_evaluation(doc: dict[str, Any], outdir: str | Path) -> list[Path]:
    from coalenv.atomic import save_figure
    from coalenv.plotting import pyplot_module

    plt = pyplot_module()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    pol = doc["policies"]
    names = list(pol)
    paths = []
    fig, ax = plt.subplots(figsize=(1.4 * len(names) + 2, 3.6))
    ax.boxplot([[e["total"] for e in pol[n]["per_episode"]] for n in names], tick_labels=names)
    ax.set_ylabel("total cost per episode")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(save_figure(fig, outdir / "cost_boxplot.png", dpi=110))
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    markers = "o^sDvP*Xh<>"
    for j, n in enumerate(names):
        eps = pol[n]["per_episode"]
        ax.scatter(
            [e["comm"] for e in eps],
            [e["J_x"] + e["J_e"] for e in eps],
            s=14,
            label=n,
            alpha=0.5,
            marker=markers[j % len(markers)],
            facecolors="none" if j % 2 else None,
        )
    ax.set_xlabel("communication cost")
    ax.set_ylabel("control cost J_x + J_e")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(save_figure(fig, outdir / "control_vs_comm.png", dpi=110))
    plt.close(fig)
    from coalenv.topology import paper_name

    cfg = run_platoon(doc)
    n_masks = 1 << cfg.n_links
    cmap = plt.get_cmap("tab10" if n_masks <= 10 else "viridis", n_masks)
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 1.3 * len(names) + 0.8), sharex=True, squeeze=False)
    fig.subplots_adjust(left=0.28)
    im = None
    for ax, n in zip(axes[:, 0], names):
        tops = np.array([e["topologies"] for e in pol[n]["per_episode"]][:40])
        im = ax.imshow(tops, aspect="auto", interpolation="nearest", cmap=cmap, vmin=-0.5, vmax=n_masks - 0.5)
        ax.set_ylabel(n, fontsize=7, rotation=0, ha="right", va="center")
        ax.set_yticks([])
    width = len(pol[names[0]]["per_episode"][0]["topologies"])
    axes[-1, 0].set_xticks(range(width))
    axes[-1, 0].set_xticklabels([str(i) for i in range(width)], fontsize=6)
    axes[-1, 0].set_xlabel("decision (one per period); rows = episodes (up to 40)")
    cbar = fig.colorbar(im, ax=axes[:, 0].tolist(), ticks=range(n_masks), fraction=0.04)
    cbar.ax.set_yticklabels([paper_name(m, cfg) for m in range(n_masks)], fontsize=6)
    paths.append(save_figure(fig, outdir / "topology_timelines.png", dpi=110))
    plt.close(fig)
    return paths
