"""The sweep spec: its validation and its expansion into trials, before any Ray.

A spec (YAML or JSON) names the trial defaults (``trial``), a ``grid`` of values to cross and,
optionally, a ``search``: ``num_samples`` points of a space, each crossed with the grid (the
grid, the search, the variants and ``quick`` are checked in `agents.sweep.space`; the keys are
`agents.sweep.keys`).
`load_sweep` checks every key, value and trial (platoon, env options, hyperparameters) and
returns the `Sweep`; any error is a `ConfigError` naming the field and the trial.

Named ``variants`` are sets of trial overrides (``ppo: {algo: ppo}``, ``mappo: {algo: ppo,
env_id: coalenv/PlatoonMA-v1}``) that the ``variant`` variable sweeps like any other (``only:
{scenario: [...]}`` crosses a variant with some of the grid's values alone); a variant
with ``algo: none`` trains nothing and only evaluates its ``policies`` (the reference policies
of a scenario), once: the seed grid does not apply to it. A ``quick`` section is merged over the
spec by ``load_sweep(..., quick=True)`` (``coalenv sweep SPEC --quick``): a smaller run of the
same study. Why: docs/choices.md ("The scenario suite").
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import itertools
import json
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from coalenv.config import PlatoonConfig
from coalenv.errors import ConfigError
from coalenv.validate import plain

from ..common import ALGOS, DEFAULT_SCENARIO, MULTI_AGENT_ID, RunConfig, check_env_id, split_env_id
from ..hyperparameters import MAX_ENVS, check_hyperparams
from .keys import (  # noqa: F401  (the spec's vocabulary is part of this module's interface)
    DEFAULT_TRIAL,
    DISTRIBUTIONS,
    ENGINES,
    METRICS,
    MODES,
    NAME_VARS,
    NO_TRAINING,
    SEARCH_KEYS,
    SEARCH_TAG,
    SHORT,
    SPEC_KEYS,
    SWEEP_VARS,
    TRIAL_KEYS,
    VARIANT_KEYS,
    check_keys,
    field_path,
    int_in,
)
from .space import (  # noqa: F401  (sample_space and apply_quick are part of this module's interface)
    apply_quick,
    check_grid,
    check_only,
    check_search,
    check_space,
    check_variants,
    merged,
    sample_space,
    skipped,
    variant_algo,
    with_variant,
)

# --------------------------------------------------------------------------- the spec


@dataclass(frozen=True)
class Trial:
    """One train-plus-evaluate run: everything it needs, as plain data (sent to a Ray worker)."""

    id: str
    params: dict[str, Any]
    """The swept variables and their values for this trial (seed included, unless it trains nothing)."""
    algo: str
    """An algorithm of `agents.common.ALGOS`, or ``"none"``: the trial only evaluates its policies."""
    seed: int | None
    """The training seed (None when the trial trains nothing)."""
    env_id: str
    timesteps: int | None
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
    """`RunConfig.to_dict()` of the trial's scenario, platoon and env options."""
    variant: str | None = None
    """The name of the spec's variant the trial belongs to (None: the spec has none)."""
    lmi_reference: bool = True
    """Whether the LMI switcher is scored beside the policies, as the reference of the trial's
    paired difference (``vs_lmi``); false where one reference trial per setting scores it."""

    def run_config(self) -> RunConfig:
        return RunConfig.from_mapping(self.run)

    @property
    def scenario(self) -> str:
        return self.run["scenario"]

    @property
    def trains(self) -> bool:
        """Whether the trial trains a model (``algo`` is not ``"none"``)."""
        return self.algo != NO_TRAINING

    def definition(self) -> dict[str, Any]:
        """Everything that makes the trial, as plain data (hashed into its id). The fields added
        with scenarios and variants are left out at their defaults, so that a spec that uses
        neither keeps the trial ids it had."""
        d = asdict(self)
        d.pop("id")
        d["policies"] = list(self.policies)
        if d["variant"] is None:
            d.pop("variant")
        if d["lmi_reference"]:
            d.pop("lmi_reference")
        if d["run"].get("scenario") == DEFAULT_SCENARIO:
            d["run"] = {k: v for k, v in d["run"].items() if k != "scenario"}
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
    """The spec as run (with ``--quick``: the ``quick`` section merged in)."""
    notes: list[str] = field(default_factory=list)
    """Remarks for the user (e.g. duplicate search samples, which are run once)."""
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    """The spec's named variants (their overrides), in the spec's order."""
    quick: bool = False
    """Whether the spec's ``quick`` section was applied."""

    @property
    def group_vars(self) -> list[str]:
        return [v for v in self.swept if v != "seed"]


def read_spec(path: str | Path) -> dict[str, Any]:
    """The spec file as a mapping (YAML or JSON), with errors that name the file."""
    from coalenv.config import read_mapping

    return read_mapping(path, "sweep spec")


def load_sweep(spec: Mapping[str, Any] | str | Path, src: str | None = None, quick: bool = False) -> Sweep:
    """Validate a spec (a mapping or a file) and expand it into trials; raises `ConfigError`.

    ``quick`` merges the spec's ``quick`` section over it first (`apply_quick`)."""
    if not isinstance(spec, Mapping):
        src = src or str(spec)
        name_default = Path(spec).stem
        spec = read_spec(spec)
    else:
        src = src or "sweep spec"
        name_default = "sweep"
    spec = check_keys(src, (), plain(spec), SPEC_KEYS)  # numpy values as Python ones
    if quick:
        spec = apply_quick(src, spec, name_default)
    elif "quick" in spec:
        check_keys(src, ("quick",), spec["quick"], [k for k in SPEC_KEYS if k != "quick"])
    name = spec.get("name", name_default)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name):
        raise ConfigError(f"{src}: name: expected letters, digits, '.', '_' or '-' but found {name!r}")
    metric = spec.get("metric", "total")
    if metric not in METRICS:
        raise ConfigError(f"{src}: metric: expected one of {list(METRICS)} but found {metric!r}")
    mode = spec.get("mode", "min")
    if mode not in MODES:
        raise ConfigError(f"{src}: mode: expected one of {list(MODES)} but found {mode!r}")
    base = check_keys(src, ("trial",), spec.get("trial"), TRIAL_KEYS)
    base = {**DEFAULT_TRIAL, **base}
    grid = check_grid(src, spec.get("grid"))
    space, samples, notes = check_search(src, spec, grid)
    variants = check_variants(src, spec.get("variants"), grid, space)
    if "noise" in grid or "noise" in space:
        both = ("process_noise", "measurement_noise")
        if any(v in grid or v in space or v in (base.get("env") or {}) for v in both):
            raise ConfigError(
                f"{src}: 'noise' sets both process_noise and measurement_noise; sweep either 'noise' or those two"
            )
    swept = list(grid) + [v for v in space if v not in grid]
    has_algo = "algo" in grid or "algo" in space or "algo" in base
    if not has_algo and not (variants and all("algo" in v for v in variants.values())):
        raise ConfigError(f"{src}: no algorithm: set trial.algo or sweep grid.algo (one of {list(ALGOS)})")
    # the bounds of every distribution must be valid values too, even those no sample hits
    for var, (dist, args) in space.items():
        for i, v in enumerate(args if dist == "choice" else args[:2]):
            if var != "variant":  # a variant's trials are all built below, with the grid
                point = {var: v, "variant": next(iter(variants))} if variants else {var: v}
                _trial_fields(src, ("search", "space", var, dist, i), base, point, variants)
    combos = [dict(zip(grid, vals)) for vals in itertools.product(*grid.values())] if grid else [{}]
    trials, seen = [], {}
    for sample in samples:
        for combo in combos:
            params = {**combo, **sample}
            values = ", ".join(f"{k}={params[k]!r}" for k in swept)
            where = (f"{'search' if sample else 'grid'} trial ({values})",)
            if skipped(variants, params):
                continue
            if variant_algo(base, variants, params) == NO_TRAINING:
                params.pop("seed", None)  # a trial that trains nothing runs once, whatever the seeds
            t = build_trial(src, where, base, params, variants)
            if t.id in seen:
                if not t.trains:
                    continue  # the same reference trial, from another seed of the grid
                raise ConfigError(f"{src}: two trials have the same parameters {params} (trial {t.id})")
            seen[t.id] = t
            trials.append(t)
    once = sorted({t.variant or t.algo for t in trials if not t.trains and "seed" in swept})
    if once:
        notes.append(f"{', '.join(once)}: train nothing (algo none), so each runs once per setting, not once per seed")
    # every (algo, env) pair's hyperparameters, checked once, with each choice of a sampled name
    # crossed with the grid (a choice that no sample drew is still part of the spec)
    names = {var: space[var][1] for var in ("algo", "env_id", "variant") if var in space}
    pairs = list(trials)
    for combo in combos if names else []:
        for vals in itertools.product(*names.values()):
            params = {**combo, **dict(zip(names, vals))}
            if skipped(variants, params):
                continue
            if variant_algo(base, variants, params) == NO_TRAINING:
                params.pop("seed", None)
            pairs.append(build_trial(src, ("search", "space"), base, params, variants))
    checked = set()
    for t in pairs:
        key = (t.algo, t.env_id, json.dumps(t.hyperparams, sort_keys=True))
        if t.trains and key not in checked:
            checked.add(key)
            _check_hyperparams(src, t)
    return Sweep(name, trials, swept, list(space), metric, mode, dict(spec), notes, variants, quick)


def build_trial(
    src: str,
    where: tuple,
    base: Mapping[str, Any],
    params: Mapping[str, Any],
    variants: Mapping[str, Mapping[str, Any]] | None = None,
) -> Trial:
    """The trial of the defaults ``base`` with the swept values ``params``, validated, with its id;
    a ``variant`` among ``params`` brings its overrides from ``variants``."""
    trial = Trial(id="", **_trial_fields(src, where, base, params, variants))
    return replace(trial, id=trial_id(trial))


def _trial_fields(
    src: str,
    where: tuple,
    base: Mapping[str, Any],
    params: Mapping[str, Any],
    variants: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Validate the defaults with the swept values; the fields of their `Trial`, its id aside.
    ``where`` names the trial in errors."""
    from coalenv.episode import EnvOptions

    from ..train import MAX_TRAIN_SEED

    variant = params.get("variant")
    t = with_variant(base, (variants or {})[variant]) if variant is not None else dict(base)
    platoon = check_keys(
        src, ("trial", "platoon"), t.pop("platoon"), [f.name for f in dataclasses.fields(PlatoonConfig)]
    )
    env = check_keys(src, ("trial", "env"), t.pop("env"), [f.name for f in dataclasses.fields(EnvOptions)])
    for var, v in params.items():
        dest = SWEEP_VARS[var]
        if dest == "variant":
            continue  # its overrides are in t already
        if dest == "trial":
            t[var] = v
        elif dest == "platoon":
            platoon[var] = v
        elif var == "noise":
            env["process_noise"] = env["measurement_noise"] = v
        else:
            env[var] = v
    here = field_path(src, *where) if where else src
    algos = (*ALGOS, NO_TRAINING)
    if t.get("algo") not in algos:
        near = difflib.get_close_matches(str(t.get("algo")), algos, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise ConfigError(f"{here}: algo: expected one of {list(algos)} but found {t.get('algo')!r}{hint}")
    try:
        check_env_id(t["env_id"])
    except ConfigError as exc:
        raise ConfigError(f"{here}: env_id: {exc}") from None
    if t["algo"] == "dqn" and split_env_id(t["env_id"])[0] == MULTI_AGENT_ID:
        raise ConfigError(f"{here}: algo 'dqn' needs a Discrete action space; the multi-agent env is MultiBinary")
    trains = t["algo"] != NO_TRAINING
    if trains and "timesteps" not in t:
        raise ConfigError(f"{src}: trial.timesteps: required (env steps of training per trial)")
    if trains:
        t["timesteps"] = int_in(here, ("timesteps",), t["timesteps"], 1)
        t["seed"] = int_in(here, ("seed",), t["seed"], 0, MAX_TRAIN_SEED)
    if t["n_envs"] is not None:
        t["n_envs"] = int_in(here, ("n_envs",), t["n_envs"], 1, MAX_ENVS)
    # one evaluation episode is allowed: its statistics have no interval (ci95 None)
    for k in ("eval_episodes", "eval_freq", "checkpoint_freq"):
        t[k] = int_in(here, (k,), t[k], 1)
    t["eval_seed"] = int_in(here, ("eval_seed",), t["eval_seed"], 0)
    if not isinstance(t["plots"], bool):
        raise ConfigError(f"{here}: plots: expected true or false but found {t['plots']!r}")
    if not isinstance(t["lmi_reference"], bool):
        raise ConfigError(f"{here}: lmi_reference: expected true or false but found {t['lmi_reference']!r}")
    policies = _check_policies(here, t["policies"], t["lmi_reference"])
    if not trains and not policies:
        raise ConfigError(f"{here}: policies: a trial that trains nothing evaluates at least one policy")
    hp = t["hyperparams"]
    if hp is not None:
        hp = check_keys(src, ("trial", "hyperparams"), hp, ALGOS)
        for a, v in hp.items():
            if not isinstance(v, Mapping):
                raise ConfigError(f"{src}: trial.hyperparams.{a}: expected a mapping of hyperparameters")
        hp = dict(hp.get(t["algo"]) or {}) or None
    data = {"env_id": t["env_id"], "platoon": platoon, "env": env}
    if t["scenario"] is not None:
        data["scenario"] = t["scenario"]
    if t["shield_budget"] != 0.0:
        data["shield_budget"] = t["shield_budget"]
    try:
        run = RunConfig.from_mapping(data)
    except ConfigError as exc:
        raise type(exc)(f"{here}: {exc}") from None
    checked = ("algo", "seed", "timesteps", "n_envs", "eval_episodes", "eval_seed", "eval_freq")
    fields = {k: t[k] for k in (*checked, "checkpoint_freq", "plots")}  # each one checked above
    fields["env_id"] = run.env_id  # a scenario's id is the base env on the scenario (in run)
    if not trains:  # nothing of the training makes the trial: a change of it keeps the trial's id
        fields.update(seed=None, timesteps=None, n_envs=None, eval_freq=None, checkpoint_freq=None)
        hp = None
    return {
        **fields,
        "params": dict(params),
        "hyperparams": hp,
        "policies": policies,
        "run": run.to_dict(),
        "variant": variant,
        "lmi_reference": t["lmi_reference"],
    }


def _check_policies(here: str, policies: Any, lmi_reference: bool = True) -> tuple[str, ...]:
    from ..evaluate import BUILTIN, hindsight_certificate

    if not isinstance(policies, list) or not all(isinstance(p, str) for p in policies):
        raise ConfigError(f"{here}: policies: expected a list of policy names but found {policies!r}")
    named = [*BUILTIN, "lmi:box", "lmi:ellipsoid", "hindsight", "hindsight:paper"]
    for p in policies:
        if p.startswith("hindsight:"):
            try:
                hindsight_certificate(p)  # hindsight:paper or hindsight:B with a valid budget
            except ConfigError as exc:
                raise type(exc)(f"{here}: {exc}") from None
        elif p not in named and not re.fullmatch(r"oracle:[1-9]\d*", p):
            near = difflib.get_close_matches(p, named, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ConfigError(
                f"{here}: policies: unknown policy {p!r}{hint} Valid: {named}, oracle:DEPTH or hindsight:B"
            )
    # the LMI switcher is scored first unless the spec says otherwise: the reference of the paired difference
    if not lmi_reference:
        return tuple(dict.fromkeys(policies))
    return ("lmi", *dict.fromkeys(p for p in policies if p != "lmi"))


def _check_hyperparams(src: str, t: Trial) -> None:
    """The trial's hyperparameters (the shipped ones updated by ``trial.hyperparams``), as `coalenv train`
    will check them, before Ray starts."""
    from ..train import load_hyperparams

    hp = load_hyperparams(t.algo, t.env_id, n_envs=t.n_envs)
    if t.hyperparams:
        check_hyperparams(
            t.algo,
            {**hp, **t.hyperparams},
            f"{src}: trial.hyperparams.{t.algo}",
            n_envs=t.n_envs,
            multi_agent=t.env_id == MULTI_AGENT_ID,
        )


def format_value(v: Any) -> str:
    """A swept value as trial ids, tables and plots show it (floats in ``%g``)."""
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
            parts.append(f"{SHORT.get(var, var)}{format_value(v)}")
    name = "-".join(parts)
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", name)[:100]
    return f"{name}-{digest}"
