"""The sweep spec: its validation and its expansion into trials, before any Ray.

A spec (YAML or JSON) names the trial defaults (``trial``), a ``grid`` of values to cross and,
optionally, a ``search``: ``num_samples`` points of a space, each crossed with the grid. The
search is a plain seeded random search (`sample_space`): the points are drawn before Ray starts,
so every trial is known, validated and given its id up front, and a rerun draws the same points.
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
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from coalenv.config import PlatoonConfig
from coalenv.errors import ConfigError
from coalenv.validate import integer, plain, shown

from ..common import ALGOS, MULTI_AGENT_ID, RunConfig, check_env_id, check_scenario, split_env_id
from ..hyperparameters import MAX_ENVS, check_hyperparams

#: Top-level keys of a spec.
SPEC_KEYS = ("name", "description", "trial", "variants", "grid", "search", "metric", "mode", "quick")
#: The ``algo`` of a trial that trains nothing and only evaluates its policies (a reference trial).
NO_TRAINING = "none"
#: Keys of the ``trial`` section (defaults of every trial).
TRIAL_KEYS = (
    "algo",
    "seed",
    "env_id",
    "scenario",
    "shield_budget",
    "timesteps",
    "n_envs",
    "hyperparams",
    "eval_episodes",
    "eval_seed",
    "eval_freq",
    "checkpoint_freq",
    "policies",
    "lmi_reference",
    "plots",
    "platoon",
    "env",
)
#: Variables a grid or a search may sweep, and where each one lands.
SWEEP_VARS = {
    "algo": "trial",
    "seed": "trial",
    "env_id": "trial",
    "scenario": "trial",
    "variant": "variant",  # a name of the spec's variants: its overrides
    "shield_budget": "trial",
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
#: How a search draws its points: ``random`` (`sample_space`), the only one; the key is accepted so
#: that a spec may say so.
ENGINES = ("random",)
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
    "scenario": "",
    "variant": "",
    "shield_budget": "B",
}
#: Keys of a variant beside the trial keys: ``only`` (grid variables mapped to the values the variant
#: is crossed with) and ``note`` (a line that the suite table prints about the variant).
VARIANT_KEYS = ("only", "note")
#: Variables whose values are names (a search draws them with ``choice`` only).
NAME_VARS = ("algo", "env_id", "scenario", "variant")
#: Tag of the random stream of a search: SeedSequence([SEARCH_TAG, search.seed]).
SEARCH_TAG = 0x5E_A4C4
DEFAULT_TRIAL: dict[str, Any] = {
    "seed": 0,
    "env_id": "coalenv/Platoon-v0",
    "scenario": None,  # the env id's scenario, else the paper's
    "shield_budget": 0.0,
    "n_envs": None,
    "hyperparams": None,
    "eval_episodes": 100,
    "eval_seed": 0,
    "eval_freq": 20_000,
    "checkpoint_freq": 20_000,
    "policies": ["lmi"],
    "lmi_reference": True,  # the LMI switcher scored in every trial (the reference of its paired difference)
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
        if d["run"].get("scenario") == "paper":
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
    spec = _check_keys(src, (), plain(spec), SPEC_KEYS)  # numpy values as Python ones
    if quick:
        spec = apply_quick(src, spec, name_default)
    elif "quick" in spec:
        _check_keys(src, ("quick",), spec["quick"], [k for k in SPEC_KEYS if k != "quick"])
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
    grid = _check_grid(src, spec.get("grid"))
    space, samples, notes = _search(src, spec, grid)
    variants = _check_variants(src, spec.get("variants"), grid, space)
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
            if _skipped(variants, params):
                continue
            if _variant_algo(base, variants, params) == NO_TRAINING:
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
            if _skipped(variants, params):
                continue
            if _variant_algo(base, variants, params) == NO_TRAINING:
                params.pop("seed", None)
            pairs.append(build_trial(src, ("search", "space"), base, params, variants))
    checked = set()
    for t in pairs:
        key = (t.algo, t.env_id, json.dumps(t.hyperparams, sort_keys=True))
        if t.trains and key not in checked:
            checked.add(key)
            _check_hyperparams(src, t)
    return Sweep(name, trials, swept, list(space), metric, mode, dict(spec), notes, variants, quick)


def _merged(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    """``b`` over ``a``, key by key: mappings are merged, anything else (lists too) replaced."""
    out = dict(a)
    for k, v in b.items():
        out[k] = _merged(out[k], v) if isinstance(out.get(k), Mapping) and isinstance(v, Mapping) else v
    return out


def apply_quick(src: str, spec: Mapping[str, Any], name_default: str = "sweep") -> dict[str, Any]:
    """The spec with its ``quick`` section merged over it (`_merged`: mappings key by key, lists
    and values replaced), named ``NAME-quick`` unless the section names it. A spec without one
    is a `ConfigError`."""
    if "quick" not in spec:
        raise ConfigError(f"{src}: --quick: the spec has no quick section (overrides of a smaller run)")
    quick = _check_keys(src, ("quick",), spec["quick"], [k for k in SPEC_KEYS if k != "quick"])
    out = {k: v for k, v in spec.items() if k != "quick"}
    out = _merged(out, quick)
    if "name" not in quick:
        out["name"] = f"{spec.get('name', name_default)}-quick"
    return out


def _check_variants(src: str, variants: Any, grid: Mapping[str, Any], space: Mapping[str, Any]) -> dict[str, dict]:
    """The spec's ``variants``: names (as in trial ids) mapped to trial overrides, each key a
    ``trial`` key that no grid or search variable sets; swept by ``variant`` exactly when given."""
    swept = "variant" in grid or "variant" in space
    if variants is None:
        if swept:
            where = "grid.variant" if "variant" in grid else "search.space.variant"
            raise ConfigError(f"{src}: {where}: the spec has no variants section to take the names from")
        return {}
    if not isinstance(variants, Mapping) or not variants:
        raise ConfigError(f"{src}: variants: expected a mapping of names to trial overrides but found {variants!r}")
    out = {}
    for name, over in variants.items():
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name):
            raise ConfigError(f"{src}: variants: a name is letters, digits, '.', '_' or '-' but found {name!r}")
        over = _check_keys(src, ("variants", name), over, (*TRIAL_KEYS, *VARIANT_KEYS))
        if "only" in over:
            over["only"] = _check_only(src, name, over["only"], grid)
        if "note" in over and not isinstance(over["note"], str):
            raise ConfigError(f"{src}: variants.{name}.note: expected a line of text but found {over['note']!r}")
        for key in over:
            if key in grid or key in space:
                where = "grid" if key in grid else "search.space"
                raise ConfigError(f"{src}: variants.{name}.{key}: {where}.{key} sweeps it too; set it in one place")
        out[name] = over
    if not swept:
        raise ConfigError(f"{src}: variants: defined but never used; sweep them with grid.variant: {list(out)}")
    given = grid["variant"] if "variant" in grid else space["variant"][1]
    where = "grid.variant" if "variant" in grid else "search.space.variant.choice"
    for v in given:
        if v not in out:
            near = difflib.get_close_matches(str(v), list(out), n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"{src}: {where}: unknown variant {v!r}; valid names are {list(out)}{hint}")
    return out


def _check_only(src: str, name: str, only: Any, grid: Mapping[str, Any]) -> dict[str, list]:
    """A variant's ``only``: grid variables mapped to the values the variant is crossed with (a
    scenario's name, or one of the grid's values)."""
    where = f"variants.{name}.only"
    only = _check_keys(src, ("variants", name, "only"), only, [v for v in grid if v != "variant"])
    if not only:
        raise ConfigError(f"{src}: {where}: expected grid variables mapped to lists of their values")
    for var, values in only.items():
        if not isinstance(values, (list, tuple)) or not values:
            raise ConfigError(f"{src}: {where}.{var}: expected a non-empty list of values but found {values!r}")
        for v in values:
            if var == "scenario":  # any scenario's name: the grid may sweep some of them
                try:
                    check_scenario(v)
                except ConfigError as exc:
                    raise type(exc)(f"{src}: {where}.{var}: {exc}") from None
            elif v not in grid[var]:
                raise ConfigError(f"{src}: {where}.{var}: {v!r} is not one of grid.{var}'s values {grid[var]}")
    return {var: list(values) for var, values in only.items()}


def _skipped(variants: Mapping[str, Any], params: Mapping[str, Any]) -> bool:
    """Whether the variant of ``params`` is not crossed with them (its ``only`` leaves them out)."""
    only = (variants.get(params.get("variant")) or {}).get("only") or {}
    return any(params.get(var) not in values for var, values in only.items())


def _variant_algo(base: Mapping[str, Any], variants: Mapping[str, Any], params: Mapping[str, Any]) -> Any:
    """The algorithm of the trial of ``params``: swept, else its variant's, else the default."""
    if "algo" in params:
        return params["algo"]
    return (variants.get(params.get("variant")) or {}).get("algo", base.get("algo"))


def _with_variant(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """The trial defaults with a variant's overrides: ``platoon`` and ``env`` merged key by key,
    ``hyperparams`` per algorithm, every other key replaced."""
    t = dict(base)
    for k, v in over.items():
        if k in VARIANT_KEYS:
            continue  # which trials the variant has, or a remark: not what they are
        if k in ("platoon", "env") and isinstance(v, Mapping) and isinstance(t.get(k), Mapping):
            t[k] = {**t[k], **v}
        elif k == "hyperparams" and isinstance(v, Mapping) and isinstance(t.get(k), Mapping):
            hp = {a: dict(x) for a, x in t[k].items() if isinstance(x, Mapping)}
            for a, x in v.items():
                hp[a] = {**hp.get(a, {}), **x} if isinstance(x, Mapping) else x
            t[k] = hp
        else:
            t[k] = v
    return t


def _check_grid(src: str, grid: Any) -> dict[str, list]:
    grid = _check_keys(src, ("grid",), grid, SWEEP_VARS)
    for var, values in grid.items():
        if not isinstance(values, (list, tuple)) or not values:
            raise ConfigError(f"{_where(src, 'grid', var)}: expected a non-empty list of values but found {values!r}")
        grid[var] = values = list(values)
        dup = [v for i, v in enumerate(values) if v in values[:i]]
        if dup:
            raise ConfigError(f"{_where(src, 'grid', var)}: value {dup[0]!r} is given twice")
    return grid


def _search(
    src: str, spec: Mapping[str, Any], grid: Mapping[str, Any]
) -> tuple[dict[str, tuple[str, list]], list[dict[str, Any]], list[str]]:
    """The spec's ``search``: its space, its distinct points (``[{}]`` without a search) and notes."""
    if "search" not in spec:
        return {}, [{}], []
    search = _check_keys(src, ("search",), spec["search"], SEARCH_KEYS)
    engine = search.get("engine", "random")
    if engine not in ENGINES:
        near = difflib.get_close_matches(str(engine), ENGINES, n=1)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        if engine == "tune":  # sweeps do not run on Ray Tune: docs/choices.md, section 9
            hint = "; sweeps run their trials as Ray tasks, with this seeded random search"
        raise ConfigError(f"{src}: search.engine: expected one of {list(ENGINES)} but found {engine!r}{hint}")
    space = _check_space(src, search.get("space"), grid)
    n = _int(src, ("search", "num_samples"), search.get("num_samples", 1), 1, 100_000)
    seed = _int(src, ("search", "seed"), search.get("seed", 0), 0)
    drawn = sample_space(space, n, seed)
    samples = [dict(p) for p in dict.fromkeys(tuple(p.items()) for p in drawn)]
    notes = []
    if len(samples) < n:
        notes.append(f"search: {n} samples gave {len(samples)} distinct points; each is run once")
    return space, samples, notes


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
            if var in NAME_VARS:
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
    """The search: ``n`` independent points of ``space``, drawn from ``SeedSequence([SEARCH_TAG, seed])``.

    A plain random search, the same on every call (so a resumed sweep finds the same trials):
    ``choice`` picks uniformly from its list, ``uniform`` draws from [low, high), ``loguniform``
    draws its logarithm uniformly from [log low, log high), and ``randint`` picks from
    low..high inclusive; the variables are drawn in the order of the space, point after point.
    Floats are rounded to 6 significant digits so that they read back from the result files
    unchanged.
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
    t = _with_variant(base, (variants or {})[variant]) if variant is not None else dict(base)
    platoon = _check_keys(
        src, ("trial", "platoon"), t.pop("platoon"), [f.name for f in dataclasses.fields(PlatoonConfig)]
    )
    env = _check_keys(src, ("trial", "env"), t.pop("env"), [f.name for f in dataclasses.fields(EnvOptions)])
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
    here = _where(src, *where) if where else src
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
    if not isinstance(t["lmi_reference"], bool):
        raise ConfigError(f"{here}: lmi_reference: expected true or false but found {t['lmi_reference']!r}")
    policies = _check_policies(here, t["policies"], t["lmi_reference"])
    if not trains and not policies:
        raise ConfigError(f"{here}: policies: a trial that trains nothing evaluates at least one policy")
    hp = t["hyperparams"]
    if hp is not None:
        hp = _check_keys(src, ("trial", "hyperparams"), hp, ALGOS)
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
