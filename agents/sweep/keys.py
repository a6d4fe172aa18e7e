"""The sweep spec's vocabulary: its keys, the variables a grid may sweep, and the small checks
every part of the spec shares (`agents.sweep.spec` and `agents.sweep.space` use them)."""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from typing import Any

from coalenv.errors import ConfigError
from coalenv.validate import integer, shown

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


def field_path(src: str, *path: object) -> str:
    return src + ": " + ".".join(str(p) for p in path) if path else src


def check_keys(src: str, where: tuple, data: Any, valid: Iterable[str]) -> dict[str, Any]:
    valid = list(valid)
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{field_path(src, *where)}: expected a mapping but found {data!r}")
    for key in data:
        if key not in valid:
            near = difflib.get_close_matches(str(key), valid, n=1, cutoff=0.5)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            section = f"{'.'.join(map(str, where))} " if where else ""
            raise ConfigError(f"{src}: unknown {section}key {key!r}{hint} Valid keys are {valid}")
    return dict(data)


def int_in(src: str, where: tuple, v: Any, low: int, high: int | None = None) -> int:
    """An integer (Python, numpy or an integral float) in range, as an ``int``."""
    try:
        return integer("", v, low, high)
    except ConfigError as exc:
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise type(exc)(f"{field_path(src, *where)}: expected an integer {rng} but found {shown(v)}") from None
