"""Multi-agent training by parameter sharing: the PettingZoo env as a Stable-Baselines3 VecEnv.

Every car of every env copy is one slot of the VecEnv, so one shared policy
acts for all cars (the cars' observations carry a one-hot id). SuperSuit's
SB3 path is fragile across versions; this adapter is small and tested.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv


class ParallelEnvVecEnv(VecEnv):
    """``n_copies`` PettingZoo parallel envs, each car a VecEnv slot; episodes autoreset."""

    def __init__(self, make_env: Callable[[], Any], n_copies: int) -> None:
        self.envs = [make_env() for _ in range(n_copies)]
        e0 = self.envs[0]
        self.agents = list(e0.possible_agents)
        self.n_agents = len(self.agents)
        super().__init__(
            n_copies * self.n_agents, e0.observation_space(self.agents[0]), e0.action_space(self.agents[0])
        )
        self._actions: np.ndarray | None = None
        self._seeds_to_use: list[int | None] = [None] * n_copies

    # ------------------------------------------------------------ helpers
    def _stack(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.stack([obs[a] for a in self.agents])

    def seed(self, seed: int | None = None) -> list[int | None]:
        self._seeds_to_use = [None if seed is None else seed + j for j in range(len(self.envs))]
        return self._seeds_to_use

    # ----------------------------------------------------------- VecEnv API
    def reset(self) -> np.ndarray:
        # our own seed() fills _seeds_to_use; SB3 >= 2 keeps a list of Nones in _seeds otherwise
        seeds = self._seeds_to_use if any(x is not None for x in self._seeds_to_use) else None
        out = []
        for j, env in enumerate(self.envs):
            s = seeds[j] if seeds else None
            obs, _ = env.reset(seed=s)
            out.append(self._stack(obs))
        self._seeds_to_use = [None] * len(self.envs)
        if hasattr(self, "_reset_seeds"):
            self._reset_seeds()
        return np.concatenate(out)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        n = self.n_agents
        obs_all, rew_all, done_all, infos = [], [], [], []
        for j, env in enumerate(self.envs):
            acts = {a: self._actions[j * n + i] for i, a in enumerate(self.agents)}
            obs, rew, term, trunc, info = env.step(acts)
            stacked = self._stack(obs)
            done = any(term.values()) or any(trunc.values())
            step_infos = [dict(info[a]) for a in self.agents]
            if done:
                timeout = any(trunc.values()) and not any(term.values())
                for i, inf in enumerate(step_infos):
                    inf["terminal_observation"] = stacked[i]
                    inf["TimeLimit.truncated"] = timeout
                obs, _ = env.reset()
                stacked = self._stack(obs)
            obs_all.append(stacked)
            rew_all.extend(rew[a] for a in self.agents)
            done_all.extend([done] * n)
            infos.extend(step_infos)
        return np.concatenate(obs_all), np.array(rew_all, dtype=np.float32), np.array(done_all), infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self.envs[i // self.n_agents], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        for i in self._get_indices(indices):
            setattr(self.envs[i // self.n_agents], attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
        return [
            getattr(self.envs[i // self.n_agents], method_name)(*args, **kwargs) for i in self._get_indices(indices)
        ]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
