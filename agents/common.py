"""Shared pieces of `coalenv train` and `coalenv evaluate`: names, seeds, configs, envs."""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from coalenv.config import PlatoonConfig, check_keys
from coalenv.episode import EnvOptions, sample_initial_state
from coalenv.errors import ConfigError, UnknownKeyError
from coalenv.validate import mapping, read_mapping, shown, unknown_keys

ALGOS = ("ppo", "a2c", "dqn")
#: The multi-agent (PettingZoo) env: registered in PettingZoo's registry by ``import coalenv``.
MULTI_AGENT_ID = "coalenv/PlatoonMA-v1"
ENV_IDS = ("coalenv/Platoon-v0", "coalenv/PlatoonShielded-v0", MULTI_AGENT_ID)
HYPERPARAMS_DIR = Path(__file__).with_name("hyperparams")
#: Keys of a run config file.
RUN_KEYS = ("env_id", "platoon", "env", "shield_budget")
SHIELDED_ID = "coalenv/PlatoonShielded-v0"

#: Tags of the random streams behind the validation and held-out initial states. Training
#: seeds its envs with plain integers (SeedSequence(seed)); these streams are
#: SeedSequence([tag, seed]), which no integer seed reproduces.
VALIDATION_TAG = 0x56A1_1D
HELDOUT_TAG = 0x7E57_5E7
VALIDATION_EPISODES = 20


def unknown_name_error(kind: str, name: Any, valid: Iterable[str]) -> ConfigError:
    valid = list(valid)
    near = difflib.get_close_matches(name, valid, n=1, cutoff=0.4) if isinstance(name, str) else []
    hint = f"; did you mean {near[0]!r}?" if near else ""
    return ConfigError(f"unknown {kind} {shown(name)}: valid names are {valid}{hint}")


def check_name(kind: str, name: Any, valid: Iterable[str]) -> str:
    valid = list(valid)
    if not isinstance(name, str) or name not in valid:
        raise unknown_name_error(kind, name, valid)
    return str(name)


@dataclass(frozen=True)
class RunConfig:
    """What a run is made of: the platoon and the env options (``config.yml``)."""

    env_id: str = "coalenv/Platoon-v0"
    platoon: PlatoonConfig = field(default_factory=PlatoonConfig.paper)
    env: EnvOptions = field(default_factory=EnvOptions)
    shield_budget: float = 0.0
    """``B`` of ``coalenv/PlatoonShielded-v0`` (0: the paper's rule); only for that env."""

    def __post_init__(self) -> None:
        from coalenv.switching import check_budget

        object.__setattr__(self, "shield_budget", check_budget(self.shield_budget))
        if self.shield_budget != 0.0 and self.env_id != SHIELDED_ID:
            raise ConfigError(
                f"shield_budget: only {SHIELDED_ID} has a shield but the env is {self.env_id} "
                f"(found shield_budget = {self.shield_budget!r})"
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], env_id: str | None = None) -> RunConfig:
        data = mapping("run config", data, none_ok=False)
        unknown = unknown_keys(data, RUN_KEYS)
        if unknown:
            raise UnknownKeyError(f"run config: unknown key(s) {unknown}; valid keys are {list(RUN_KEYS)}")
        env_opts = mapping("env", data.get("env"))
        check_keys(EnvOptions, env_opts)
        eid = env_id or data.get("env_id", "coalenv/Platoon-v0")
        eid = check_name("env", eid, ENV_IDS)
        return cls(
            eid,
            PlatoonConfig.from_dict(mapping("platoon", data.get("platoon"))),
            EnvOptions(**env_opts),
            data.get("shield_budget", 0.0),
        )

    @classmethod
    def from_file(cls, path: str | Path | None, env_id: str | None = None) -> RunConfig:
        if path is None:
            return cls(check_name("env", env_id or "coalenv/Platoon-v0", ENV_IDS))
        return cls.from_mapping(read_mapping(path, "run config"), env_id)

    def to_dict(self) -> dict[str, Any]:
        import dataclasses

        out = {"env_id": self.env_id, "platoon": self.platoon.to_dict(), "env": dataclasses.asdict(self.env)}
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
    "ENV_IDS",
    "FixedInitialStates",
    "RunConfig",
    "check_name",
    "heldout_initial_states",
    "validation_initial_states",
]
