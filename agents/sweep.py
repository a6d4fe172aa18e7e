"""`coalenv sweep`: grids and random searches of train-plus-evaluate trials on Ray.

A sweep spec (YAML or JSON) names the trial defaults, a ``grid`` of values to cross and,
optionally, a ``search`` that samples points of a space; every resulting trial trains a
Stable-Baselines3 switcher (`agents.train.train`) and scores it with `agents.evaluate.evaluate`
on the held-out initial conditions. Trials run as Ray tasks with one CPU each; a local Ray
instance is started unless an address is given.

With ``search: {engine: tune, ...}`` the search runs through Ray Tune instead: Tune samples the
space (a seeded `BasicVariantGenerator`, the grid crossed in with ``tune.grid_search``), and each
Tune trial (one CPU) runs the same `run_trial`, with the same retry, writes the same trial folder
and result.json itself and reports the metrics to Tune; Tune's own files go to ``OUT/tune/``.
A resumed Tune search samples the same points, and a trial that finished returns its stored
result without training. The workers write ``OUT`` directly, so on a cluster it must be on a
shared file system.

Every trial is validated before Ray starts (unknown keys, values out of range, unknown
algorithms or envs). A trial's id is derived from its parameters, so `--resume` finds the
trials that finished. A trial that raises is run again once; if it fails again it is reported
with its error in the table and in the failures section, and the command exits with status 1.

The trial runs in a temporary folder on whichever node Ray picks; its folder comes back to the
driver as an archive, so a cluster needs no shared file system. ``OUT`` then holds::

    OUT/spec.yml                 the spec as given
    OUT/sweep.json               the planned trials (id, parameters)
    OUT/trials/ID/train/         what `coalenv train` writes (model.zip, config.yml, args.yml, command.txt, ...)
    OUT/trials/ID/evaluate/      what `coalenv evaluate` writes (eval.json, eval.csv, eval.md, plots/)
    OUT/trials/ID/commands.txt   the two commands that redo the trial from its folder
    OUT/trials/ID/log.txt        the trial's output
    OUT/trials/ID/result.json    status, attempts, errors, metrics, timings
    OUT/results.csv, results.md  one row per group of trials that differ only in the seed
    OUT/trials.csv               one row per trial
    OUT/plots/VAR.png            the metric against every swept variable
"""

from __future__ import annotations

import contextlib
import difflib
import hashlib
import io
import itertools
import json
import math
import os
import re
import shlex
import shutil
import socket
import sys
import tarfile
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from coalenv.atomic import check_output_folder, save_figure, write_csv, write_json, write_text
from coalenv.config import PlatoonConfig
from coalenv.errors import ConfigError, RunFolderError, SweepError
from coalenv.runfolder import LOCK_NAME, check_folder_free, claim_folder
from coalenv.validate import integer, plain, shown

from .common import ALGOS, ENV_IDS, MULTI_AGENT_ID, RunConfig
from .hyperparameters import MAX_ENVS, check_hyperparams

#: Top-level keys of a spec.
SPEC_KEYS = ("name", "description", "trial", "grid", "search", "metric", "mode")
#: Keys of the ``trial`` section (defaults of every trial).
TRIAL_KEYS = (
    "algo",
    "seed",
    "env_id",
    "timesteps",
    "n_envs",
    "hyperparams",
    "eval_episodes",
    "eval_seed",
    "eval_freq",
    "checkpoint_freq",
    "policies",
    "plots",
    "platoon",
    "env",
)
#: Variables a grid or a search may sweep, and where each one lands.
SWEEP_VARS = {
    "algo": "trial",
    "seed": "trial",
    "env_id": "trial",
    "timesteps": "trial",
    "n_cars": "platoon",
    "link_cost": "platoon",
    "period_steps": "platoon",
    "kappa_steps": "platoon",
    "noise": "env",  # process_noise = measurement_noise = noise
    "process_noise": "env",
    "measurement_noise": "env",
}
SEARCH_KEYS = ("engine", "num_samples", "seed", "space")
#: How a search is run: ``random`` expands the samples into trials before Ray starts and runs them as
#: Ray tasks (the default); ``tune`` samples the space with a seeded Ray Tune searcher, one Tune trial each.
ENGINES = ("random", "tune")
DISTRIBUTIONS = ("choice", "uniform", "loguniform", "randint")
#: Metrics a sweep can rank by; ``vs_lmi`` is the relative paired difference against the LMI switcher.
METRICS = ("total", "vs_lmi", "J_x", "J_e", "comm", "links_mean", "switches")
MODES = ("min", "max")
#: Short names of the swept variables in trial ids.
SHORT = {
    "seed": "s",
    "n_cars": "N",
    "link_cost": "c",
    "period_steps": "T",
    "kappa_steps": "kappa",
    "timesteps": "steps",
    "process_noise": "pnoise",
    "measurement_noise": "mnoise",
}
#: How often a trial is run at most (one retry).
MAX_ATTEMPTS = 2
#: Seconds to wait for a cluster's address to answer before giving up.
CONNECT_TIMEOUT_S = 10.0
#: Tag of the random stream of a search: SeedSequence([SEARCH_TAG, search.seed]).
SEARCH_TAG = 0x5E_A4C4
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS")
DEFAULT_TRIAL: dict[str, Any] = {
    "seed": 0,
    "env_id": "coalenv/Platoon-v0",
    "n_envs": None,
    "hyperparams": None,
    "eval_episodes": 100,
    "eval_seed": 0,
    "eval_freq": 20_000,
    "checkpoint_freq": 20_000,
    "policies": ["lmi"],
    "plots": True,
    "platoon": {},
    "env": {},
}


# --------------------------------------------------------------------------- the spec


@dataclass(frozen=True)
class Trial:
    """One train-plus-evaluate run: everything it needs, as plain data (sent to a Ray worker)."""

    id: str
    params: dict[str, Any]
    """The swept variables and their values for this trial (seed included)."""
    algo: str
    seed: int
    env_id: str
    timesteps: int
    n_envs: int | None
    hyperparams: dict[str, Any] | None
    """Overrides of the shipped hyperparameters of ``algo`` (None: the shipped ones)."""
    eval_episodes: int
    eval_seed: int
    eval_freq: int
    checkpoint_freq: int
    policies: tuple[str, ...]
    plots: bool
    run: dict[str, Any]
    """`RunConfig.to_dict()` of the trial's platoon and env options."""

    def run_config(self) -> RunConfig:
        return RunConfig.from_mapping(self.run)

    def definition(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("id")
        d["policies"] = list(self.policies)
        return d


@dataclass(frozen=True)
class Sweep:
    """A validated spec: its name, the trials, which variables vary and how to rank them."""

    name: str
    trials: list[Trial]
    swept: list[str]
    """Swept variables (grid first, then the search space), seed included."""
    sampled: list[str]
    """The variables drawn by the search (continuous ones are scattered in the plots)."""
    metric: str = "total"
    mode: str = "min"
    spec: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    """Remarks for the user (e.g. duplicate search samples, which are run once)."""
    engine: str = "random"
    """``random`` (trials listed here, run as Ray tasks) or ``tune`` (``trials`` is empty until Tune has
    sampled them; `run_sweep` returns the trials it ran)."""
    tune: dict[str, Any] | None = None
    """For ``engine: tune``: the source name, the trial defaults, the grid, the space, num_samples and seed."""

    @property
    def group_vars(self) -> list[str]:
        return [v for v in self.swept if v != "seed"]


def _where(src: str, *path: object) -> str:
    return src + ": " + ".".join(str(p) for p in path) if path else src


def _check_keys(src: str, where: tuple, data: Any, valid: Iterable[str]) -> dict[str, Any]:
    valid = list(valid)
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{_where(src, *where)}: expected a mapping but found {data!r}")
    for key in data:
        if key not in valid:
            near = difflib.get_close_matches(str(key), valid, n=1, cutoff=0.5)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            section = f"{'.'.join(map(str, where))} " if where else ""
            raise ConfigError(f"{src}: unknown {section}key {key!r}{hint} Valid keys are {valid}")
    return dict(data)


def _int(src: str, where: tuple, v: Any, low: int, high: int | None = None) -> int:
    """An integer (Python, numpy or an integral float) in range, as an ``int``."""
    try:
        return integer("", v, low, high)
    except ConfigError as exc:
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise type(exc)(f"{_where(src, *where)}: expected an integer {rng} but found {shown(v)}") from None


def read_spec(path: str | Path) -> dict[str, Any]:
    """The spec file as a mapping (YAML or JSON), with errors that name the file."""
    from coalenv.config import read_mapping

    return read_mapping(path, "sweep spec")


def load_sweep(spec: Mapping[str, Any] | str | Path, src: str | None = None) -> Sweep:
    """Validate a spec (a mapping or a file) and expand it into trials; raises `ConfigError`."""
    if not isinstance(spec, Mapping):
        src = src or str(spec)
        name_default = Path(spec).stem
        spec = read_spec(spec)
    else:
        src = src or "sweep spec"
        name_default = "sweep"
    spec = _check_keys(src, (), plain(spec), SPEC_KEYS)  # numpy values as Python ones
    name = spec.get("name", name_default)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise ConfigError(f"{src}: name: expected letters, digits, '.', '_' or '-' but found {name!r}")
    metric = spec.get("metric", "total")
    if metric not in METRICS:
        raise ConfigError(f"{src}: metric: expected one of {list(METRICS)} but found {metric!r}")
    mode = spec.get("mode", "min")
    if mode not in MODES:
        raise ConfigError(f"{src}: mode: expected one of {list(MODES)} but found {mode!r}")
    base = _check_keys(src, ("trial",), spec.get("trial"), TRIAL_KEYS)
    base = {**DEFAULT_TRIAL, **base}
    grid = _check_keys(src, ("grid",), spec.get("grid"), SWEEP_VARS)
    for var, values in grid.items():
        if not isinstance(values, (list, tuple)) or not values:
            raise ConfigError(f"{_where(src, 'grid', var)}: expected a non-empty list of values but found {values!r}")
        grid[var] = values = list(values)
        dup = [v for i, v in enumerate(values) if v in values[:i]]
        if dup:
            raise ConfigError(f"{_where(src, 'grid', var)}: value {dup[0]!r} is given twice")
    search = _check_keys(src, ("search",), spec.get("search"), SEARCH_KEYS) if "search" in spec else None
    space: dict[str, tuple[str, list]] = {}
    samples: list[dict[str, Any]] = [{}]
    notes: list[str] = []
    engine = "random"
    if search is not None:
        engine = search.get("engine", "random")
        if engine not in ENGINES:
            near = difflib.get_close_matches(str(engine), ENGINES, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"{src}: search.engine: expected one of {list(ENGINES)} but found {engine!r}{hint}")
        space = _check_space(src, search.get("space"), grid)
        n = _int(src, ("search", "num_samples"), search.get("num_samples", 1), 1, 100_000)
        sseed = _int(src, ("search", "seed"), search.get("seed", 0), 0)
    if engine == "tune":
        # Tune samples the space; every grid point is built (and so checked) here, the bounds below
        samples = [{}]
    elif search is not None:
        drawn = sample_space(space, n, sseed)
        samples = [dict(p) for p in dict.fromkeys(tuple(p.items()) for p in drawn)]
        if len(samples) < n:
            notes.append(f"search: {n} samples gave {len(samples)} distinct points; each is run once")
    if "noise" in grid or "noise" in space:
        both = ("process_noise", "measurement_noise")
        if any(v in grid or v in space or v in (base.get("env") or {}) for v in both):
            raise ConfigError(
                f"{src}: 'noise' sets both process_noise and measurement_noise; sweep either 'noise' or those two"
            )
    swept = list(grid) + [v for v in space if v not in grid]
    if "algo" not in grid and "algo" not in space and "algo" not in base:
        raise ConfigError(f"{src}: no algorithm: set trial.algo or sweep grid.algo (one of {list(ALGOS)})")
    # the bounds of every distribution must be valid values too, even those no sample hits
    for var, (dist, args) in space.items():
        for i, v in enumerate(args if dist == "choice" else args[:2]):
            _trial(src, ("search", "space", var, dist, i), base, {var: v}, check_only=True)
    combos = [dict(zip(grid, vals)) for vals in itertools.product(*grid.values())] if grid else [{}]
    trials, seen = [], {}
    for sample in samples:
        for combo in combos:
            params = {**combo, **sample}
            values = ", ".join(f"{k}={params[k]!r}" for k in (grid if engine == "tune" else swept))
            t = _trial(src, (f"{'search' if sample else 'grid'} trial ({values})",), base, params)
            if t.id in seen:
                raise ConfigError(f"{src}: two trials have the same parameters {params} (trial {t.id})")
            seen[t.id] = t
            trials.append(t)
    # every (algo, env) pair's hyperparameters, checked once
    checked = set()
    names = {var: space[var][1] for var in ("algo", "env_id") if var in space}
    if engine == "tune" and names:  # Tune samples these later: check each choice with every grid point
        for combo in combos:
            for vals in itertools.product(*names.values()):
                trials.append(_trial(src, ("search", "space"), base, {**combo, **dict(zip(names, vals))}))
    for t in trials:
        if (t.algo, t.env_id) not in checked:
            checked.add((t.algo, t.env_id))
            _check_hyperparams(src, t)
    if engine == "tune":
        tune = {"src": src, "base": base, "grid": grid, "space": space, "num_samples": n, "seed": sseed}
        return Sweep(name, [], swept, list(space), metric, mode, dict(spec), notes, engine, tune)
    return Sweep(name, trials, swept, list(space), metric, mode, dict(spec), notes)


def _check_space(src: str, space: Any, grid: Mapping[str, Any]) -> dict[str, tuple[str, list]]:
    space = _check_keys(src, ("search", "space"), space, SWEEP_VARS)
    if not space:
        raise ConfigError(f"{src}: search.space: expected at least one variable to sample")
    out = {}
    for var, d in space.items():
        where = ("search", "space", var)
        if var in grid:
            raise ConfigError(f"{_where(src, *where)}: {var!r} is in the grid too; sweep it in one of the two")
        if var == "seed":
            raise ConfigError(f"{_where(src, *where)}: seeds are replicates, not a search variable: put them in grid")
        d = _check_keys(src, where, d, DISTRIBUTIONS)
        if len(d) != 1:
            raise ConfigError(f"{_where(src, *where)}: expected one of {list(DISTRIBUTIONS)} but found {sorted(d)}")
        ((dist, args),) = d.items()
        where = (*where, dist)
        if dist == "choice":
            if not isinstance(args, list) or not args:
                raise ConfigError(f"{_where(src, *where)}: expected a non-empty list but found {args!r}")
        else:
            if not isinstance(args, list) or len(args) != 2:
                raise ConfigError(f"{_where(src, *where)}: expected [low, high] but found {args!r}")
            if var in ("algo", "env_id"):
                raise ConfigError(f"{_where(src, *where)}: {var} is a name; sample it with choice")
            lo, hi = args
            if dist == "randint":
                for i, v in enumerate(args):
                    _int(src, (*where, i), v, -(2**62))
                if lo > hi:
                    raise ConfigError(f"{_where(src, *where)}: expected low <= high but found {args!r}")
            else:
                for v in args:
                    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                        raise ConfigError(f"{_where(src, *where)}: expected finite numbers but found {args!r}")
                if not lo < hi:
                    raise ConfigError(f"{_where(src, *where)}: expected low < high but found {args!r}")
                if dist == "loguniform" and lo <= 0:
                    raise ConfigError(f"{_where(src, *where)}: expected 0 < low but found {args!r}")
        out[var] = (dist, list(args))
    return out


def sample_space(space: Mapping[str, tuple[str, list]], n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` points of ``space``, drawn from ``SeedSequence([SEARCH_TAG, seed])`` (the same on every call).

    ``choice`` picks uniformly from its list, ``uniform`` and ``loguniform`` draw from [low, high),
    ``randint`` from low..high inclusive. Floats are rounded to 6 significant digits so that they
    read back from the result files unchanged.
    """
    rng = np.random.default_rng([SEARCH_TAG, int(seed)])
    points = []
    for _ in range(n):
        p: dict[str, Any] = {}
        for var, (dist, args) in space.items():
            if dist == "choice":
                p[var] = args[int(rng.integers(len(args)))]
            elif dist == "randint":
                p[var] = int(rng.integers(args[0], args[1], endpoint=True))
            elif dist == "uniform":
                p[var] = float(f"{rng.uniform(args[0], args[1]):.6g}")
            else:
                p[var] = float(f"{math.exp(rng.uniform(math.log(args[0]), math.log(args[1]))):.6g}")
        points.append(p)
    return points


def tune_param_space(sweep: Sweep) -> dict[str, Any]:
    """The Tune ``param_space`` of an ``engine: tune`` sweep: the grid as ``tune.grid_search``, the
    space as Tune's distributions (``choice`` samples an index into its list, so values keep their
    types; ``randint`` is inclusive of its high end, as in the random engine)."""
    from ray import tune

    assert sweep.tune is not None
    ps: dict[str, Any] = {var: tune.grid_search(list(values)) for var, values in sweep.tune["grid"].items()}
    for var, (dist, args) in sweep.tune["space"].items():
        if dist == "choice":
            ps[var] = tune.choice(list(range(len(args))))
        elif dist == "randint":
            ps[var] = tune.randint(args[0], args[1] + 1)
        elif dist == "uniform":
            ps[var] = tune.uniform(args[0], args[1])
        else:
            ps[var] = tune.loguniform(args[0], args[1])
    return ps


def tune_trial(sweep: Sweep, config: Mapping[str, Any]) -> Trial:
    """The trial of one Tune config: the same parameters (grid first, then the space), values and id
    as the random engine would give that point (floats rounded to 6 significant digits)."""
    assert sweep.tune is not None
    params: dict[str, Any] = {var: config[var] for var in sweep.tune["grid"]}
    for var, (dist, args) in sweep.tune["space"].items():
        v = config[var]
        if dist == "choice":
            params[var] = args[int(v)]
        elif dist == "randint":
            params[var] = int(v)
        else:
            params[var] = float(f"{float(v):.6g}")
    values = ", ".join(f"{k}={params[k]!r}" for k in sweep.swept)
    return _trial(sweep.tune["src"], (f"search trial ({values})",), sweep.tune["base"], params)


def _trial(src: str, where: tuple, base: Mapping[str, Any], params: Mapping[str, Any], check_only=False) -> Trial:
    """Build (and so validate) one trial from the defaults and its swept values."""
    from .train import MAX_TRAIN_SEED

    t = dict(base)
    platoon = _check_keys(src, ("trial", "platoon"), t.pop("platoon"), [f.name for f in _fields(PlatoonConfig)])
    from coalenv.episode import EnvOptions

    env = _check_keys(src, ("trial", "env"), t.pop("env"), [f.name for f in _fields(EnvOptions)])
    for var, v in params.items():
        dest = SWEEP_VARS[var]
        if dest == "trial":
            t[var] = v
        elif dest == "platoon":
            platoon[var] = v
        elif var == "noise":
            env["process_noise"] = env["measurement_noise"] = v
        else:
            env[var] = v
    here = _where(src, *where) if where else src
    if t.get("algo") not in ALGOS:
        near = difflib.get_close_matches(str(t.get("algo")), ALGOS, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise ConfigError(f"{here}: algo: expected one of {list(ALGOS)} but found {t.get('algo')!r}{hint}")
    if t["env_id"] not in ENV_IDS:
        near = difflib.get_close_matches(str(t["env_id"]), ENV_IDS, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise ConfigError(f"{here}: env_id: expected one of {list(ENV_IDS)} but found {t['env_id']!r}{hint}")
    if t["algo"] == "dqn" and t["env_id"] == MULTI_AGENT_ID:
        raise ConfigError(f"{here}: algo 'dqn' needs a Discrete action space; the multi-agent env is MultiBinary")
    if "timesteps" not in t:
        raise ConfigError(f"{src}: trial.timesteps: required (env steps of training per trial)")
    t["timesteps"] = _int(here, ("timesteps",), t["timesteps"], 1)
    t["seed"] = _int(here, ("seed",), t["seed"], 0, MAX_TRAIN_SEED)
    if t["n_envs"] is not None:
        t["n_envs"] = _int(here, ("n_envs",), t["n_envs"], 1, MAX_ENVS)
    # one evaluation episode is allowed: its statistics have no interval (ci95 None)
    for k in ("eval_episodes", "eval_freq", "checkpoint_freq"):
        t[k] = _int(here, (k,), t[k], 1)
    t["eval_seed"] = _int(here, ("eval_seed",), t["eval_seed"], 0)
    if not isinstance(t["plots"], bool):
        raise ConfigError(f"{here}: plots: expected true or false but found {t['plots']!r}")
    policies = _check_policies(here, t["policies"])
    hp = t["hyperparams"]
    if hp is not None:
        hp = _check_keys(src, ("trial", "hyperparams"), hp, ALGOS)
        for a, v in hp.items():
            if not isinstance(v, Mapping):
                raise ConfigError(f"{src}: trial.hyperparams.{a}: expected a mapping of hyperparameters")
        hp = dict(hp.get(t["algo"]) or {}) or None
    try:
        run = RunConfig.from_mapping({"env_id": t["env_id"], "platoon": platoon, "env": env})
    except ConfigError as exc:
        raise type(exc)(f"{here}: {exc}") from None
    if check_only:
        return None  # type: ignore[return-value]
    trial = Trial(
        id="",
        params=dict(params),
        algo=t["algo"],
        seed=t["seed"],
        env_id=t["env_id"],
        timesteps=t["timesteps"],
        n_envs=t["n_envs"],
        hyperparams=hp,
        eval_episodes=t["eval_episodes"],
        eval_seed=t["eval_seed"],
        eval_freq=t["eval_freq"],
        checkpoint_freq=t["checkpoint_freq"],
        policies=policies,
        plots=t["plots"],
        run=run.to_dict(),
    )
    return Trial(**{**asdict(trial), "id": trial_id(trial), "policies": policies})


def _fields(cls):
    import dataclasses

    return dataclasses.fields(cls)


def _check_policies(here: str, policies: Any) -> tuple[str, ...]:
    from .evaluate import BUILTIN

    if not isinstance(policies, list) or not all(isinstance(p, str) for p in policies):
        raise ConfigError(f"{here}: policies: expected a list of policy names but found {policies!r}")
    for p in policies:
        if p not in BUILTIN and not re.fullmatch(r"oracle:[1-9]\d*", p):
            near = difflib.get_close_matches(p, BUILTIN, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"{here}: policies: unknown policy {p!r}{hint} Valid: {list(BUILTIN)} or oracle:DEPTH")
    # the LMI switcher is always scored: it is the reference of the paired difference
    return ("lmi", *dict.fromkeys(p for p in policies if p != "lmi"))


def _check_hyperparams(src: str, t: Trial) -> None:
    """The trial's hyperparameters (the shipped ones updated by ``trial.hyperparams``), as `coalenv train`
    will check them, before Ray starts."""
    from .train import load_hyperparams

    hp = load_hyperparams(t.algo, t.env_id, n_envs=t.n_envs)
    if t.hyperparams:
        check_hyperparams(
            t.algo,
            {**hp, **t.hyperparams},
            f"{src}: trial.hyperparams.{t.algo}",
            n_envs=t.n_envs,
            multi_agent=t.env_id == MULTI_AGENT_ID,
        )


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def trial_id(t: Trial) -> str:
    """``ALGO-s0-N3-c2.4-...-HASH``: the swept values, readable, and a hash of the whole definition."""
    text = json.dumps(t.definition(), sort_keys=True, separators=(",", ":"))
    digest = hashlib.sha256(text.encode()).hexdigest()[:10]
    parts = [t.algo]
    for var, v in t.params.items():
        if var == "algo":
            continue
        if var == "env_id":
            parts.append(str(v).split("/")[-1])
        else:
            parts.append(f"{SHORT.get(var, var)}{_fmt(v)}")
    name = "-".join(parts)
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", name)[:100]
    return f"{name}-{digest}"


# --------------------------------------------------------------------------- one trial


def train_and_evaluate(trial: Trial, folder: Path) -> dict[str, Any]:
    """Train and evaluate ``trial`` into ``folder`` (the artifacts of `coalenv train` and
    `coalenv evaluate`); returns its metrics and timings."""
    from coalenv.config import DesignOptions
    from coalenv.gains import design_gains

    from .evaluate import evaluate, write_outputs
    from .train import train

    run = trial.run_config()
    write_text(folder / "run_config.yml", yaml.safe_dump(run.to_dict(), sort_keys=False))
    hp_path = None
    if trial.hyperparams:
        hp_text = yaml.safe_dump({trial.env_id: trial.hyperparams}, sort_keys=False)
        hp_path = write_text(folder / "hyperparams.yml", hp_text)
    t0 = time.perf_counter()
    # design (or load) the gains in this process: a trial has one CPU, and the cached table is
    # what the envs then load (the cache key does not depend on the number of processes)
    design_gains(run.platoon, DesignOptions(processes=1))
    t_design = time.perf_counter() - t0
    train_cmd = ["coalenv", "train", "--algo", trial.algo, "--env", trial.env_id, "--timesteps", str(trial.timesteps)]
    train_cmd += ["--seed", str(trial.seed), "--config", "run_config.yml", "--out", "train", "--no-progress"]
    train_cmd += ["--eval-freq", str(trial.eval_freq), "--checkpoint-freq", str(trial.checkpoint_freq)]
    if trial.n_envs is not None:
        train_cmd += ["--n-envs", str(trial.n_envs)]
    if hp_path is not None:
        train_cmd += ["--hyperparams", "hyperparams.yml"]
    model = train(
        trial.algo,
        trial.env_id,
        trial.timesteps,
        trial.seed,
        folder / "train",
        n_envs=trial.n_envs,
        config=folder / "run_config.yml",
        hyperparams=hp_path,
        progress=False,
        eval_freq=trial.eval_freq,
        checkpoint_freq=trial.checkpoint_freq,
        argv=train_cmd,
    )
    t1 = time.perf_counter()
    doc = evaluate([str(model.parent), *trial.policies], run, episodes=trial.eval_episodes, seed=trial.eval_seed)
    eval_cmd = ["coalenv", "evaluate", "--policies", ",".join(["./train", *trial.policies])]
    eval_cmd += ["--episodes", str(trial.eval_episodes), "--seed", str(trial.eval_seed), "--config", "run_config.yml"]
    eval_cmd += ["--json", "evaluate/eval.json"] + (["--plots", "evaluate/plots"] if trial.plots else [])
    write_outputs(doc, folder / "evaluate" / "eval.json", folder / "evaluate" / "plots" if trial.plots else None)
    t2 = time.perf_counter()
    write_text(
        folder / "commands.txt",
        "# run from this folder to redo the trial\n" + shlex.join(train_cmd) + "\n" + shlex.join(eval_cmd) + "\n",
    )
    label = next(iter(doc["policies"]))  # the trained model comes first
    entry = doc["policies"][label]
    metrics: dict[str, Any] = {m: entry[m]["mean"] for m in ("total", "J_x", "J_e", "comm", "links_mean", "switches")}
    metrics["total_std"] = entry["total"]["std"]
    metrics["vs_lmi"] = entry["vs_lmi"]["relative"]
    metrics["vs_lmi_mean"] = entry["vs_lmi"]["mean"]
    metrics["vs_lmi_ci95"] = entry["vs_lmi"]["ci95"]
    metrics["baselines"] = {n: e["total"]["mean"] for n, e in doc["policies"].items() if n != label}
    metrics["episodes"] = doc["episodes"]
    return {"metrics": metrics, "timings": {"design_s": t_design, "train_s": t1 - t0 - t_design, "eval_s": t2 - t1}}


TrialFn = Callable[[Trial, Path], dict[str, Any]]


def run_trial(trial: Trial, attempt: int, fn: TrialFn | None = None, env: Mapping[str, str] | None = None) -> dict:
    """Run one attempt of ``trial`` in a fresh temporary folder, on one thread.

    Never raises for an error of the trial itself: the outcome says ``ok`` or carries the error
    and its traceback; either way it carries the folder as a ``.tar.gz`` archive (bytes).
    """
    for k, v in (env or {}).items():
        os.environ[k] = v
    for k in THREAD_VARS:
        os.environ[k] = "1"
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # reported by train() with the install hint
        pass
    fn = fn or train_and_evaluate
    t0, started = time.perf_counter(), time.time()
    tmp = Path(tempfile.mkdtemp(prefix="coalenv-trial-"))
    folder = tmp / trial.id
    folder.mkdir()
    out: dict[str, Any] = {"ok": False, "attempt": attempt, "host": socket.gethostname(), "pid": os.getpid()}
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


# --------------------------------------------------------------------------- the driver


def check_address(address: str, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Fail fast (within ``timeout`` s) when a cluster's ``host:port`` does not answer.

    Ray's own connect retries for minutes; this opens one TCP connection first. ``auto``
    (a cluster started on this machine with `ray start`) is left to Ray, which fails at once.
    """
    if address == "auto":
        return
    m = re.fullmatch(r"(?:ray://)?(\[[^\]]+\]|[^:/]+):(\d+)/?", address)
    if not m:
        raise SweepError(f"--address: expected HOST:PORT, ray://HOST:PORT or auto but found {address!r}")
    host, port = m.group(1).strip("[]"), int(m.group(2))
    t0 = time.perf_counter()
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:
        raise SweepError(
            f"--address {address}: no Ray cluster answers there ({exc.strerror or exc}, after "
            f"{time.perf_counter() - t0:.1f} s); start one with `ray start --head` and pass the address it prints"
        ) from None


def _import_ray():
    try:
        import ray
    except ImportError:
        raise SweepError(
            "sweeps run on Ray, an optional extra: pip install 'coalenv[ray]' (or pip install -e '.[ray]')"
        ) from None
    return ray


@contextlib.contextmanager
def ray_session(address: str | None = None, workers: int | None = None):
    """Join the cluster at ``address``, or start a local Ray instance with ``workers`` CPUs
    (default: all of them); an instance already started in this process is used as it is."""
    ray = _import_ray()
    if ray.is_initialized():
        if address is not None or workers is not None:
            raise SweepError("Ray is already initialised in this process: pass neither an address nor workers")
        yield ray
        return
    env_vars = {k: "1" for k in THREAD_VARS}
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "runtime_env": {"env_vars": env_vars}}
    if address is not None:
        if workers is not None:
            raise SweepError("--workers sets the size of a local Ray instance; with --address the cluster decides")
        check_address(address)
        try:
            ray.init(address=address, **kwargs)
        except ConnectionError as exc:
            hint = ""
            if os.environ.get("RAY_AUTH_MODE") != "token":
                hint = (
                    "; if the cluster uses token authentication (`ray start` turns it on since Ray 2.59), set "
                    "RAY_AUTH_MODE=token and the cluster's token (`ray get-auth-token` on the head node: "
                    "RAY_AUTH_TOKEN or ~/.ray/auth_token) here"
                )
            raise SweepError(f"--address {address}: cannot join the Ray cluster ({exc}){hint}") from None
    else:
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise SweepError(f"--workers: expected an integer >= 1 but found {workers!r}")
        ray.init(address="local", num_cpus=workers, **kwargs)
    try:
        yield ray
    finally:
        ray.shutdown()


def _write_json(path: Path, doc: Any) -> None:
    write_json(path, doc, default=str)


def _result_path(out: Path, t: Trial) -> Path:
    return out / "trials" / t.id / "result.json"


def load_result(out: Path, t: Trial) -> dict[str, Any] | None:
    p = _result_path(out, t)
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _unpack(out: Path, t: Trial, archive: bytes | None) -> None:
    """Replace the trial's folder with the one that came back from the worker."""
    dest = out / "trials" / t.id
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    if archive:
        with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
            if hasattr(tarfile, "data_filter"):
                tar.extractall(dest, filter="data")
            else:  # pragma: no cover - Python < 3.10.12
                tar.extractall(dest)


@dataclass
class SweepResult:
    out: Path
    results: dict[str, dict[str, Any]]
    """result.json of every trial, by id."""
    ran: list[str]
    """Ids of the trials run by this call (the others were finished before: resume)."""
    written: list[Path]

    @property
    def failed(self) -> list[str]:
        return [i for i, r in self.results.items() if r["status"] != "finished"]


def _holds_sweep(out: Path) -> bool:
    return out.is_dir() and any(p.name != LOCK_NAME for p in out.iterdir())


def _check_sweep_folder(out: Path, resume: bool) -> None:
    """Before Ray starts: the folder can be written, no live sweep holds it, and without
    ``resume`` it holds no sweep. Creates nothing."""
    check_output_folder(out, "--out")
    check_folder_free(out, "--out")
    if not resume and _holds_sweep(out):
        raise RunFolderError(f"{out}: holds a sweep already; continue it with --resume or choose another --out")


@contextlib.contextmanager
def _claim_sweep_folder(out: Path, resume: bool):
    """Hold ``out`` for the sweep (`claim_folder`); a sweep that finished into it meanwhile is
    still refused without ``resume``."""
    with claim_folder(out, "--out") as claim:
        if not resume and _holds_sweep(out):
            raise RunFolderError(f"{out}: holds a sweep already; continue it with --resume or choose another --out")
        yield claim


def run_sweep(
    spec: Mapping[str, Any] | str | Path,
    out: str | Path | None = None,
    *,
    address: str | None = None,
    workers: int | None = None,
    resume: bool = False,
    trial_fn: TrialFn | None = None,
    log: Callable[[str], None] = print,
) -> SweepResult:
    """Validate ``spec``, run its trials on Ray, gather the table; see the module docstring.

    ``trial_fn(trial, folder)`` replaces `train_and_evaluate` (tests use it to make trials fail).
    """
    src = str(spec) if not isinstance(spec, Mapping) else "sweep spec"
    sweep = load_sweep(spec, src)
    out = Path(out) if out is not None else Path("sweeps") / sweep.name
    if out.exists() and not out.is_dir():
        raise SweepError(f"{out}: exists and is not a folder")
    _check_sweep_folder(out, resume)
    if sweep.engine == "tune":
        return _run_sweep_tune(sweep, out, address, workers, resume, trial_fn, log)
    done: dict[str, dict[str, Any]] = {}
    if resume:
        for t in sweep.trials:
            r = load_result(out, t)
            if r is not None and r.get("status") == "finished" and r.get("id") == t.id:
                done[t.id] = r
    pending = [t for t in sweep.trials if t.id not in done]
    for note in sweep.notes:
        log(note)
    results = dict(done)
    with contextlib.ExitStack() as stack:
        # Ray first: a bad address or a missing extra leaves no half-made sweep folder behind
        ray = stack.enter_context(ray_session(address, workers)) if pending else None
        stack.enter_context(_claim_sweep_folder(out, resume))
        (out / "trials").mkdir(parents=True, exist_ok=True)
        write_text(out / "spec.yml", yaml.safe_dump(sweep.spec, sort_keys=False))
        planned = [{"id": t.id, "params": t.params} for t in sweep.trials]
        _write_json(out / "sweep.json", {"name": sweep.name, "swept": sweep.swept, "trials": planned})
        log(
            f"sweep {sweep.name}: {len(sweep.trials)} trials"
            + (f", {len(done)} finished before (resume), {len(pending)} to run" if resume else "")
            + f"; writing {out}"
        )
        if pending:
            cache = {k: os.environ[k] for k in ("COALENV_CACHE_DIR",) if k in os.environ}
            results.update(_run_on_ray(ray, pending, out, trial_fn, cache, log))
    ordered = {t.id: results[t.id] for t in sweep.trials}
    written = gather(sweep, ordered, out)
    res = SweepResult(out, ordered, [t.id for t in pending], written)
    for p in written:
        log(f"wrote {p}")
    if res.failed:
        log(f"{len(res.failed)} of {len(ordered)} trials failed (see the failures in {out / 'results.md'})")
    return res


def _run_on_ray(ray, pending: list[Trial], out: Path, trial_fn, env, log) -> dict[str, dict[str, Any]]:
    task = ray.remote(num_cpus=1, max_retries=0)(run_trial)
    by_ref: dict[Any, tuple[Trial, int, float]] = {}
    state: dict[str, dict[str, Any]] = {t.id: {"errors": [], "timings": []} for t in pending}
    results: dict[str, dict[str, Any]] = {}

    def submit(t: Trial, attempt: int) -> None:
        by_ref[task.remote(t, attempt, trial_fn, env)] = (t, attempt, time.time())

    for t in pending:
        submit(t, 1)
    n, k = len(pending), 0
    try:
        while by_ref:
            ready, _ = ray.wait(list(by_ref), num_returns=1)
            ref = ready[0]
            t, attempt, submitted = by_ref.pop(ref)
            try:
                outcome = ray.get(ref)
            except ray.exceptions.RayError as exc:  # the worker died, or the task could not run
                outcome = {"ok": False, "attempt": attempt, "error": f"{type(exc).__name__}: {exc}".strip()}
                outcome["traceback"] = str(exc)
            res = _record_attempt(out, t, attempt, outcome, state[t.id], submitted)
            if res is None:
                first = outcome["error"].splitlines()[0]
                log(f"  trial {t.id} failed (attempt {attempt} of {MAX_ATTEMPTS}), retrying: {first}")
                submit(t, attempt + 1)
                continue
            k += 1
            results[t.id] = res
            if outcome["ok"]:
                wall = outcome["timings"].get("wall_s", 0.0)
                log(f"[{k}/{n}] {t.id}: total cost {outcome['metrics']['total']:.1f} ({wall:.1f} s)")
            else:
                log(f"[{k}/{n}] {t.id}: FAILED after {attempt} attempts: {outcome['error'].splitlines()[0]}")
    except KeyboardInterrupt:
        for ref in by_ref:
            ray.cancel(ref, force=True)
        log(f"interrupted: {len(results)} trials recorded; continue with --resume")
        raise
    return results


def _import_tune():
    try:
        from ray import tune
    except ImportError:
        raise SweepError(
            "search.engine 'tune' runs on Ray Tune, which the ray extra installs (ray[tune]): "
            "pip install 'coalenv[ray]' (or pip install -e '.[ray]')"
        ) from None
    return tune


def _run_sweep_tune(sweep: Sweep, out: Path, address, workers, resume, trial_fn, log) -> SweepResult:
    """``engine: tune``: one Tune trial per sampled point (crossed with the grid), each running
    `run_trial` with one retry and writing ``OUT/trials/ID`` itself (the driver's file system)."""
    assert sweep.tune is not None
    tune = _import_tune()
    from ray.tune.search import BasicVariantGenerator

    out = out.resolve()
    done_before: set[str] = set()
    if resume:
        for p in out.glob("trials/*/result.json"):
            with contextlib.suppress(OSError, ValueError):
                r = json.loads(p.read_text())
                if r.get("status") == "finished" and r.get("id") == p.parent.name:
                    done_before.add(p.parent.name)
    for note in sweep.notes:
        log(note)
    with ray_session(address, workers), _claim_sweep_folder(out, resume):
        (out / "trials").mkdir(parents=True, exist_ok=True)
        write_text(out / "spec.yml", yaml.safe_dump(sweep.spec, sort_keys=False))
        storage = out / "tune"
        storage.mkdir(exist_ok=True)
        name = f"{sweep.name}-{len(list(storage.glob(sweep.name + '-*'))) + 1}"
        n = sweep.tune["num_samples"]
        log(
            f"sweep {sweep.name}: Ray Tune, {n} samples x {max(1, math.prod(map(len, sweep.tune['grid'].values())))}"
            f" grid points"
            + (f", {len(done_before)} trials finished before (resume)" if resume else "")
            + f"; writing {out} (Tune's files in {storage / name})"
        )
        cache = {k: os.environ[k] for k in ("COALENV_CACHE_DIR",) if k in os.environ}
        searcher = BasicVariantGenerator(
            constant_grid_search=True, random_state=np.random.default_rng([SEARCH_TAG, sweep.tune["seed"]])
        )
        tuner = tune.Tuner(
            tune.with_resources(_tune_trainable(sweep, out, trial_fn, cache), {"cpu": 1}),
            param_space=tune_param_space(sweep),
            tune_config=tune.TuneConfig(metric=sweep.metric, mode=sweep.mode, num_samples=n, search_alg=searcher),
            run_config=tune.RunConfig(
                name=name, storage_path=str(storage), failure_config=tune.FailureConfig(max_failures=1), verbose=0
            ),
        )
        grid = tuner.fit()
    trials: dict[str, Trial] = {}
    results: dict[str, dict[str, Any]] = {}
    for r in grid:
        t = tune_trial(sweep, r.config)
        if t.id in trials:
            continue
        trials[t.id] = t
        res = load_result(out, t)
        if r.error is not None or res is None or res.get("status") not in ("finished", "failed"):
            # the trainable itself died (twice: Tune restarts it once) before it could record the trial
            err = f"{type(r.error).__name__}: {r.error}".strip() if r.error is not None else "no result recorded"
            st = {"errors": [{"attempt": MAX_ATTEMPTS, "error": err, "traceback": str(r.error)}], "timings": []}
            res = _result(t, "failed", MAX_ATTEMPTS, st, {"ok": False, "error": err})
            _result_path(out, t).parent.mkdir(parents=True, exist_ok=True)
            _write_json(_result_path(out, t), res)
        results[t.id] = res
    if len(trials) < len(grid):
        log(f"search: {len(grid)} Tune trials gave {len(trials)} distinct points; each is run once")
    sweep = replace(sweep, trials=list(trials.values()))
    planned = [{"id": t.id, "params": t.params} for t in sweep.trials]
    _write_json(out / "sweep.json", {"name": sweep.name, "swept": sweep.swept, "trials": planned, "engine": "tune"})
    for k, (tid, r) in enumerate(results.items(), 1):
        if r["status"] == "finished":
            log(f"[{k}/{len(results)}] {tid}: total cost {r['metrics']['total']:.1f}")
        else:
            log(f"[{k}/{len(results)}] {tid}: FAILED after {r['attempts']} attempts: {r['error'].splitlines()[0]}")
    written = gather(sweep, results, out)
    res = SweepResult(out, results, [i for i in results if i not in done_before], written)
    for p in written:
        log(f"wrote {p}")
    if res.failed:
        log(f"{len(res.failed)} of {len(results)} trials failed (see the failures in {out / 'results.md'})")
    return res


def _tune_trainable(sweep: Sweep, out: Path, trial_fn: TrialFn | None, env: Mapping[str, str]):
    """Tune's function trainable: build the trial of its config, run it (`_run_or_reuse`), report."""

    def coalenv_trial(config: dict[str, Any]) -> None:
        from ray import tune

        t = tune_trial(sweep, config)
        res = _run_or_reuse(t, out, trial_fn, env)
        metrics = res.get("metrics") or {}
        report = {"coalenv_id": t.id, "status": res["status"], "attempts": res["attempts"]}
        report.update({m: float(metrics[m]) if m in metrics else math.nan for m in METRICS})
        tune.report(report)

    return coalenv_trial


def _run_or_reuse(t: Trial, out: Path, trial_fn: TrialFn | None, env: Mapping[str, str]) -> dict[str, Any]:
    """The stored result of ``t`` if it finished before (resume, or a duplicate sample), else run it
    with one retry. A lock per trial id keeps two Tune trials of the same point from both running it."""
    import fcntl

    locks = out / "tune" / "locks"
    locks.mkdir(parents=True, exist_ok=True)
    with open(locks / f"{t.id}.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        r = load_result(out, t)
        if r is not None and r.get("status") == "finished" and r.get("id") == t.id:
            return r
        st: dict[str, Any] = {"errors": [], "timings": []}
        for attempt in range(1, MAX_ATTEMPTS + 1):
            submitted = time.time()
            res = _record_attempt(out, t, attempt, run_trial(t, attempt, trial_fn, env), st, submitted)
            if res is not None:
                return res
    raise AssertionError("unreachable: the last attempt always records a result")


def _record_attempt(out: Path, t: Trial, attempt: int, outcome: dict, st: dict, submitted: float) -> dict | None:
    """Unpack an attempt's folder into ``OUT/trials/ID`` and write its result.json; returns the
    result, or None when the attempt failed and another one is due (result.json says retrying)."""
    st["timings"].append({"attempt": attempt, **outcome.get("timings", {})})
    _unpack(out, t, outcome.pop("archive", None))
    if not outcome["ok"]:
        st["errors"].append({"attempt": attempt, "error": outcome["error"], "traceback": outcome["traceback"]})
    if not outcome["ok"] and attempt < MAX_ATTEMPTS:
        _write_json(_result_path(out, t), _result(t, "retrying", attempt, st, outcome))
        return None
    res = _result(t, "finished" if outcome["ok"] else "failed", attempt, st, outcome)
    res["submitted"], res["recorded"] = submitted, time.time()
    _write_json(_result_path(out, t), res)
    return res


def _result(t: Trial, status: str, attempts: int, st: dict, outcome: dict) -> dict[str, Any]:
    return {
        "id": t.id,
        "status": status,
        "attempts": attempts,
        "params": t.params,
        "metrics": outcome.get("metrics") if outcome.get("ok") else None,
        "error": None if outcome.get("ok") else outcome.get("error"),
        "errors": st["errors"],
        "timings": st["timings"],
        "host": outcome.get("host"),
        "pid": outcome.get("pid"),
        "trial": t.definition(),
    }


# --------------------------------------------------------------------------- gathering


def _mean_std(xs: list[float]) -> tuple[float, float | None]:
    a = np.asarray(xs, dtype=float)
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
        groups.setdefault(tuple(_fmt(t.params.get(v)) for v in sweep.group_vars), []).append(t)
    rows = []
    for trials in groups.values():
        ok = [results[t.id] for t in trials if results[t.id]["status"] == "finished"]
        row: dict[str, Any] = dict(zip(sweep.group_vars, (trials[0].params[v] for v in sweep.group_vars)))
        row["seeds"] = [t.seed for t in trials if results[t.id]["status"] == "finished"]
        row["trials"] = len(trials)
        row["failed"] = [t.id for t in trials if results[t.id]["status"] != "finished"]
        for m, *_ in TABLE_METRICS:
            if ok:
                row[m], row[m + "_std"] = _mean_std([r["metrics"][m] for r in ok])
            else:
                row[m] = row[m + "_std"] = None
        row["lmi_total"] = _mean_std([r["metrics"]["baselines"]["lmi"] for r in ok])[0] if ok else None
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
        cells = [_fmt(r[v]) for v in sweep.group_vars] + [seeds]
        cells += [_pm(r[m], r[m + "_std"], sc, f) for m, _, sc, f in TABLE_METRICS]
        cells += ["-" if r["lmi_total"] is None else f"{r['lmi_total']:.1f}"]
        cells += ["-" if r["train_s"] is None else f"{r['train_s']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    b = best_row(sweep, rows)
    if b is not None:
        where = ", ".join(f"{v}={_fmt(b[v])}" for v in sweep.group_vars) or "the only group"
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
            [t.id, *(t.params[v] for v in sweep.swept), r["status"], r["attempts"], *(m.get(c) for c in cols)]
            + [r["error"] or ""]
        )
    head = ["id", *sweep.swept, "status", "attempts", *cols, "error"]
    written.append(write_csv(out / "trials.csv", head, per_trial))
    written += plot_sweep(sweep, rows, out / "plots")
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
            lines.setdefault(tuple(_fmt(r[o]) for o in others), []).append(r)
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


__all__ = ["Sweep", "SweepError", "SweepResult", "Trial", "load_sweep", "run_sweep", "run_trial", "train_and_evaluate"]
