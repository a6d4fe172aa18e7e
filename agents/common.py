"""Shared pieces of `coalenv train` and `coalenv evaluate`: names, seeds, configs, envs."""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from coalenv.config import PlatoonConfig, check_keys
from coalenv.episode import EnvOptions, sample_initial_state
from coalenv.errors import ConfigError, ConfigTypeError, UnknownKeyError
from coalenv.validate import mapping, read_mapping, shown, unknown_keys

ALGOS = ("ppo", "a2c", "dqn")
#: The multi-agent (PettingZoo) env: registered in PettingZoo's registry by ``import coalenv``.
MULTI_AGENT_ID = "coalenv/PlatoonMA-v1"
ENV_IDS = ("coalenv/Platoon-v0", "coalenv/PlatoonShielded-v0", MULTI_AGENT_ID)
HYPERPARAMS_DIR = Path(__file__).with_name("hyperparams")
#: Keys of a run config file.
RUN_KEYS = ("env_id", "scenario", "platoon", "env", "shield_budget")
SHIELDED_ID = "coalenv/PlatoonShielded-v0"
SINGLE_AGENT_ID = "coalenv/Platoon-v0"
#: The scenario of a run that names none (`coalenv.scenarios`).
DEFAULT_SCENARIO = "paper"

#: Tags of the random streams behind the validation and held-out initial states. Training
#: seeds its envs with plain integers (SeedSequence(seed)); these streams are
#: SeedSequence([tag, seed]), which no integer seed reproduces.
VALIDATION_TAG = 0x56A1_1D
HELDOUT_TAG = 0x7E57_5E7
VALIDATION_EPISODES = 20


def _near_hint(name: Any, valid: list[str]) -> str:
    """``"; did you mean 'X'?"`` for the valid name nearest to ``name``, or ``""``."""
    near = difflib.get_close_matches(name, valid, n=1, cutoff=0.4) if isinstance(name, str) else []
    return f"; did you mean {near[0]!r}?" if near else ""


def unknown_name_error(kind: str, name: Any, valid: Iterable[str]) -> ConfigError:
    valid = list(valid)
    return ConfigError(f"unknown {kind} {shown(name)}: valid names are {valid}{_near_hint(name, valid)}")


def check_name(kind: str, name: Any, valid: Iterable[str]) -> str:
    valid = list(valid)
    if not isinstance(name, str) or name not in valid:
        raise unknown_name_error(kind, name, valid)
    return str(name)


def scenario_env_ids() -> dict[str, tuple[str, str]]:
    """Every scenario's Gymnasium and PettingZoo id, mapped to (the base env id, the scenario name)."""
    from coalenv.scenarios import SCENARIOS

    out = {}
    for s in SCENARIOS.values():
        out[s.gym_id] = (SINGLE_AGENT_ID, s.name)
        out[s.pettingzoo_id] = (MULTI_AGENT_ID, s.name)
    return out


def split_env_id(env_id: str) -> tuple[str, str | None]:
    """``(base env id, scenario name)`` of an env id: a scenario's id names both
    (``coalenv/PlatoonMA-Hetero-v1`` is ``(coalenv/PlatoonMA-v1, "hetero")``); a base id no scenario."""
    return scenario_env_ids().get(env_id, (env_id, None))


def check_env_id(env_id: Any) -> str:
    """A base env id (`ENV_IDS`) or a scenario's id, as given; else a `ConfigError` with the nearest."""
    ids = scenario_env_ids()
    if isinstance(env_id, str) and (env_id in ENV_IDS or env_id in ids):
        return env_id
    raise ConfigError(
        f"unknown env {shown(env_id)}: valid names are {list(ENV_IDS)} or a scenario's id "
        f"(coalenv/Platoon-<Tag>-v0, coalenv/PlatoonMA-<Tag>-v1){_near_hint(env_id, [*ENV_IDS, *ids])}"
    )


def scenario_platoon_fields(name: str) -> dict[str, Any]:
    """The `PlatoonConfig` fields that scenario ``name`` sets: those that differ from
    ``PlatoonConfig(n_cars=N)`` at its own N, and N itself when it is not the paper's. The fields
    that follow from N (the chain, per-car values) are left to it, so ``platoon: {n_cars: 6}``
    over the paper's scenario is the 6-car chain."""
    import dataclasses

    from coalenv import scenarios

    cfg = scenarios.get(name).config
    base = PlatoonConfig(n_cars=cfg.n_cars)
    out = {"n_cars": cfg.n_cars} if cfg.n_cars != PlatoonConfig().n_cars else {}
    values = cfg.to_dict()
    for f in dataclasses.fields(PlatoonConfig):
        if getattr(cfg, f.name) != getattr(base, f.name):
            out[f.name] = values[f.name]
    return out


def check_scenario(name: Any) -> str:
    """The name of the scenario ``name`` (`coalenv.scenarios.get`: its name, tag or ids, any case);
    an unknown one is `coalenv.errors.UnknownScenarioError`, listing the names."""
    from coalenv import scenarios

    return scenarios.get(name).name


def run_scenario(env_id: str, given: Any = None, asked: Any = None) -> str:
    """The scenario of a run: ``asked`` (the command line's), else ``given`` (the run config's),
    else the one ``env_id`` names, else the paper's. Raises `ConfigError` when two of them differ."""
    if asked is not None and given is not None and check_scenario(asked) != check_scenario(given):
        raise ConfigError(
            f"scenario: {check_scenario(asked)!r} was asked for but the run config says {check_scenario(given)!r}"
        )
    named = split_env_id(env_id)[1]
    scenario = check_scenario(next((x for x in (asked, given, named) if x is not None), DEFAULT_SCENARIO))
    if named is not None and named != scenario:
        raise ConfigError(f"scenario: {env_id} is the scenario {named!r} but the run config says scenario {scenario!r}")
    return scenario


@dataclass(frozen=True)
class RunConfig:
    """What a run is made of: the env, the scenario, the platoon and the env options (``config.yml``).

    ``platoon`` and ``env`` default to the scenario's (`coalenv.scenarios`); a scenario's
    Gymnasium or PettingZoo id as ``env_id`` is the base env on that scenario.
    """

    env_id: str = SINGLE_AGENT_ID
    platoon: PlatoonConfig = None  # type: ignore[assignment]  # None: the scenario's
    env: EnvOptions = None  # type: ignore[assignment]  # None: the scenario's
    shield_budget: float = 0.0
    """``B`` of ``coalenv/PlatoonShielded-v0`` (0: the paper's rule); only for that env."""
    scenario: str = None  # type: ignore[assignment]  # None: the env id's, else the paper's
    """The `coalenv.scenarios` name the platoon and env options start from (explicit ones override it)."""

    def __post_init__(self) -> None:
        from coalenv import scenarios
        from coalenv.switching import check_budget

        scenario = run_scenario(self.env_id, self.scenario)
        object.__setattr__(self, "env_id", split_env_id(self.env_id)[0])
        object.__setattr__(self, "scenario", scenario)
        s = scenarios.get(scenario)
        if self.platoon is None:
            object.__setattr__(self, "platoon", s.config)
        elif not isinstance(self.platoon, PlatoonConfig):
            raise ConfigTypeError(f"platoon: expected a PlatoonConfig but found {type(self.platoon).__name__}")
        if self.env is None:
            object.__setattr__(self, "env", s.options)
        elif not isinstance(self.env, EnvOptions):
            raise ConfigTypeError(f"env: expected EnvOptions but found {type(self.env).__name__}")
        object.__setattr__(self, "shield_budget", check_budget(self.shield_budget))
        if self.shield_budget != 0.0 and self.env_id != SHIELDED_ID:
            raise ConfigError(
                f"shield_budget: only {SHIELDED_ID} has a shield but the env is {self.env_id} "
                f"(found shield_budget = {self.shield_budget!r})"
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], env_id: str | None = None, scenario: str | None = None) -> RunConfig:
        """A run config from its mapping; ``env_id`` and ``scenario`` (the command line's
        ``--env`` and ``--scenario``) replace the mapping's. The scenario's platoon and env
        options are the defaults that the mapping's ``platoon`` and ``env`` keys update."""
        from coalenv import scenarios

        data = mapping("run config", data, none_ok=False)
        unknown = unknown_keys(data, RUN_KEYS)
        if unknown:
            raise UnknownKeyError(f"run config: unknown key(s) {unknown}; valid keys are {list(RUN_KEYS)}")
        env_opts = mapping("env", data.get("env"))
        check_keys(EnvOptions, env_opts)
        platoon = mapping("platoon", data.get("platoon"))
        check_keys(PlatoonConfig, platoon)
        eid = check_env_id(env_id or data.get("env_id", SINGLE_AGENT_ID))
        name = run_scenario(eid, data.get("scenario"), scenario)
        s = scenarios.get(name)
        return cls(
            eid,
            PlatoonConfig.from_dict({**scenario_platoon_fields(name), **platoon}),
            EnvOptions(**{**s.env_options, **env_opts}),
            data.get("shield_budget", 0.0),
            name,
        )

    @classmethod
    def from_file(cls, path: str | Path | None, env_id: str | None = None, scenario: str | None = None) -> RunConfig:
        """The run config of file ``path`` (None: the defaults), with ``env_id`` and ``scenario``
        replacing the file's (`from_mapping`)."""
        data = {} if path is None else read_mapping(path, "run config")
        return cls.from_mapping(data, env_id, scenario)

    def to_dict(self) -> dict[str, Any]:
        """The mapping `from_mapping` reads back into this config (the platoon and options in full)."""
        import dataclasses

        out = {
            "env_id": self.env_id,
            "scenario": self.scenario,
            "platoon": self.platoon.to_dict(),
            "env": dataclasses.asdict(self.env),
        }
        if self.env_id == SHIELDED_ID:
            out["shield_budget"] = self.shield_budget
        return out

    def env_kwargs(self, **overrides: Any) -> dict[str, Any]:
        import dataclasses

        shield = {"shield_budget": self.shield_budget} if self.env_id == SHIELDED_ID else {}
        return {"config": self.platoon, **dataclasses.asdict(self.env), **shield, **overrides}

    def make_env(self, **overrides: Any) -> gym.Env:
        """One single-agent env (the multi-agent id gives the underlying Platoon env)."""
        eid = "coalenv/Platoon-v0" if self.multi_agent else self.env_id
        return gym.make(eid, **self.env_kwargs(**overrides))

    @property
    def multi_agent(self) -> bool:
        """Whether the run's env is a PettingZoo one (from PettingZoo's registry)."""
        import pettingzoo

        return self.env_id in pettingzoo.parallel_registry

    def make_parallel_env(self, **overrides: Any):
        """The run's PettingZoo env, made through PettingZoo's registry."""
        import pettingzoo

        return pettingzoo.make("parallel", self.env_id, **self.env_kwargs(**overrides))


class FixedInitialStates(gym.Wrapper):
    """Every reset starts from the next of a fixed list of ``(x0, xhat0)`` (cycling)."""

    def __init__(self, env: gym.Env, states: list[tuple[np.ndarray, np.ndarray]]) -> None:
        super().__init__(env)
        self.states = states
        self._i = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        x0, xhat0 = self.states[self._i % len(self.states)]
        self._i += 1
        return self.env.reset(seed=seed, options={"initial_state": x0, "initial_estimate": xhat0})


def initial_states(tag: int, seed: int, n: int, run: RunConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` initial conditions from the env's distribution, drawn from ``SeedSequence([tag, seed])``."""
    rng = np.random.default_rng([tag, int(seed)])
    return [sample_initial_state(rng, run.platoon, run.env) for _ in range(n)]


def heldout_initial_states(run: RunConfig, episodes: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The held-out test set of `coalenv evaluate`: ``episodes`` draws of the env's initial
    distribution from ``SeedSequence([HELDOUT_TAG, seed])``, a stream training never uses."""
    return initial_states(HELDOUT_TAG, seed, episodes, run)


def validation_initial_states(run: RunConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """The fixed validation set of the training EvalCallback (20 episodes, seed 0)."""
    return initial_states(VALIDATION_TAG, 0, VALIDATION_EPISODES, run)


def check_spaces(model: Any, env: gym.Env | Any, what: str, hint: str = "") -> None:
    """A model must have been made for this env's observation layout and actions."""
    for name in ("observation_space", "action_space"):
        ms, es = getattr(model, name), getattr(env, name)
        if ms != es:
            shape = f"shape {ms.shape} against {es.shape}" if ms.shape != es.shape else "same shape, other bounds"
            raise ConfigError(
                f"{what}: made for another env or observation layout ({name}: model and env differ, {shape})"
                + (f"; {hint}" if hint else "")
            )


__all__ = [
    "ALGOS",
    "DEFAULT_SCENARIO",
    "ENV_IDS",
    "FixedInitialStates",
    "RunConfig",
    "check_env_id",
    "check_name",
    "check_scenario",
    "run_scenario",
    "scenario_env_ids",
    "scenario_platoon_fields",
    "split_env_id",
    "heldout_initial_states",
    "validation_initial_states",
]
