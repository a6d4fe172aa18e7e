"""Stable-Baselines3 hyperparameters, checked before any training starts.

A hyperparameter file (or a sweep's ``trial.hyperparams``) gives keyword
arguments of an SB3 algorithm's constructor. `check_hyperparams` refuses,
with one line that names the key:

* keys that the algorithm's constructor does not take (read from its
  signature with `inspect`, so it follows the installed SB3), and those
  that ``coalenv train`` sets itself (``seed``, ``env``, ``device``, ...);
* a ``policy`` other than ``MlpPolicy`` (coalenv's observations are flat
  vectors: no images for ``CnnPolicy``, no dicts for ``MultiInputPolicy``);
* values of the wrong kind or out of range (`RULES`): ``n_steps: abc``,
  ``batch_size: 0``, ``learning_rate: 0``, ``gamma: 1.5``, ``use_sde: true``
  (coalenv's actions are discrete), ...;
* anything else SB3's constructor refuses, found by building the model on
  a small stand-in env with the same kind of spaces (a few milliseconds).
"""

from __future__ import annotations

import difflib
import inspect
import warnings
from collections.abc import Callable, Mapping
from typing import Any

from coalenv.errors import ConfigError, ConfigTypeError, UnknownKeyError
from coalenv.validate import flag, integer, mapping, plain, real, shown

#: Constructor arguments that `coalenv train` sets itself and a hyperparameter file may not.
RESERVED = {"self", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model"}
#: The policies SB3 offers for coalenv's flat vector observations.
POLICIES = ("MlpPolicy",)
#: Most parallel envs of one training run.
MAX_ENVS = 1024


def _probability(name: str, v: Any) -> float:
    return real(name, v, 0.0, 1.0)


def _positive(name: str, v: Any) -> float:
    return real(name, v, 0.0, low_open=True)


def _nonneg(name: str, v: Any) -> float:
    return real(name, v, 0.0)


def _int_from(low: int, high: int | None = None) -> Callable[[str, Any], int]:
    return lambda name, v: integer(name, v, low, high)


def _or_none(rule: Callable[[str, Any], Any]) -> Callable[[str, Any], Any]:
    return lambda name, v: None if v is None else rule(name, v)


def _mapping_or_none(name: str, v: Any) -> dict | None:
    return None if v is None else plain(mapping(name, v, none_ok=False))


def _none_only(name: str, v: Any) -> None:
    if v is not None:
        raise ConfigError(
            f"{name}: expected null (a class cannot be given in a hyperparameter file) but found {shown(v)}"
        )


def _no_sde(name: str, v: Any) -> bool:
    if flag(name, v):
        raise ConfigError(
            f"{name}: generalized state-dependent exploration needs continuous actions; coalenv's are discrete"
        )
    return False


def _gradient_steps(name: str, v: Any) -> int:
    n = integer(name, v, -1)
    if n == 0:
        raise ConfigError(f"{name}: expected -1 (as many as env steps) or an integer >= 1 but found 0")
    return n


def _net_arch(name: str, v: Any) -> Any:
    def layers(where: str, x: Any) -> list[int]:
        if not isinstance(x, (list, tuple)):
            raise ConfigTypeError(f"{where}: expected a list of layer sizes but found {shown(x)}")
        return [integer(f"{where}[{i}]", n, 1) for i, n in enumerate(x)]

    if isinstance(v, Mapping):
        bad = sorted(set(v) - {"pi", "vf", "qf"}, key=str)
        if bad:
            raise UnknownKeyError(f"{name}: unknown key(s) {bad}; valid keys are ['pi', 'vf', 'qf']")
        return {k: layers(f"{name}.{k}", x) for k, x in v.items()}
    return layers(name, v)


def _policy_kwargs(name: str, v: Any) -> dict | None:
    d = _mapping_or_none(name, v)
    if d and "net_arch" in d:
        d["net_arch"] = _net_arch(f"{name}.net_arch", d["net_arch"])
    return d


#: Per-key checks (each returns the value in plain Python form); keys without one are left
#: to the trial construction.
RULES: dict[str, Callable[[str, Any], Any]] = {
    "n_envs": _int_from(1, MAX_ENVS),
    "learning_rate": _positive,
    "n_steps": _int_from(1),
    "batch_size": _int_from(1),
    "n_epochs": _int_from(1),
    "gamma": _probability,
    "gae_lambda": _probability,
    "clip_range": _positive,
    "clip_range_vf": _or_none(_positive),
    "normalize_advantage": flag,
    "ent_coef": _nonneg,
    "vf_coef": _nonneg,
    "max_grad_norm": _positive,
    "use_sde": _no_sde,
    "sde_sample_freq": _int_from(-1),
    "rollout_buffer_class": _none_only,
    "rollout_buffer_kwargs": _mapping_or_none,
    "target_kl": _or_none(_positive),
    "stats_window_size": _int_from(1),
    "policy_kwargs": _policy_kwargs,
    "rms_prop_eps": _positive,
    "use_rms_prop": flag,
    "buffer_size": _int_from(1),
    "learning_starts": _int_from(0),
    "tau": _probability,
    "train_freq": _int_from(1),  # SB3's (n, "episode") needs a tuple, which YAML cannot write
    "gradient_steps": _gradient_steps,
    "replay_buffer_class": _none_only,
    "replay_buffer_kwargs": _mapping_or_none,
    "optimize_memory_usage": flag,
    "target_update_interval": _int_from(1),
    "exploration_fraction": _probability,
    "exploration_initial_eps": _probability,
    "exploration_final_eps": _probability,
}


def valid_keys(algo: str) -> set[str]:
    """The hyperparameters ``algo`` takes: its SB3 constructor's arguments (less `RESERVED`) and ``n_envs``."""
    from .train import algo_class

    return (set(inspect.signature(algo_class(algo).__init__).parameters) - RESERVED) | {"n_envs"}


def check_hyperparams(
    algo: str, hp: Mapping[str, Any], src: str, n_envs: int | None = None, multi_agent: bool = False
) -> dict[str, Any]:
    """``hp`` checked for ``algo`` and in plain Python form; errors start with ``src`` and name the key.

    ``n_envs`` (the command line's, when it overrides ``hp``'s) and ``multi_agent`` (the PettingZoo
    env's per-car ``MultiDiscrete`` actions) shape the stand-in env that SB3 builds the model on.
    """
    hp = mapping(src, hp)
    valid = valid_keys(algo)
    unknown = sorted((k for k in hp if k not in valid), key=str)
    if unknown:
        near = {k: difflib.get_close_matches(str(k), sorted(valid), n=1) for k in unknown}
        hints = [f"{k!r}: did you mean {v[0]!r}?" for k, v in near.items() if v]
        hints += [f"{k!r} is set by coalenv train itself" for k in unknown if k in RESERVED]
        raise UnknownKeyError(
            f"{src}: unknown hyperparameter(s) {unknown} for {algo}"
            + (f" ({'; '.join(hints)})" if hints else "")
            + f"; valid: {sorted(valid)}"
        )
    out: dict[str, Any] = {}
    for key, value in hp.items():
        name = f"{src}: {key}"
        if key == "policy":
            if not (isinstance(value, str) and value in POLICIES):
                raise ConfigError(
                    f"{name}: expected one of {list(POLICIES)} (coalenv's observations are flat vectors) "
                    f"but found {shown(value)}"
                )
            out[key] = str(value)
        elif key in RULES:
            out[key] = RULES[key](name, value)
        else:
            out[key] = plain(value)
    if algo == "ppo" and out.get("batch_size", 2) < 2:
        raise ConfigError(f"{src}: batch_size: expected an integer >= 2 for ppo but found {out['batch_size']}")
    slots = n_envs if n_envs is not None else out.get("n_envs", 1)
    _build_once(algo, out, src, integer("n_envs", slots, 1, MAX_ENVS), multi_agent)
    return out


def _build_once(algo: str, hp: dict[str, Any], src: str, n_envs: int, multi_agent: bool) -> None:
    """Build the SB3 model on a stand-in env of ``n_envs`` copies: what its constructor refuses, refused here."""
    import copy

    import gymnasium as gym
    import numpy as np
    from stable_baselines3.common.vec_env import DummyVecEnv

    from .train import algo_class

    class StandIn(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float64)
        action_space = gym.spaces.MultiDiscrete([2, 2]) if multi_agent else gym.spaces.Discrete(4)

        def reset(self, *, seed=None, options=None):
            return np.zeros(4), {}

        def step(self, action):
            return np.zeros(4), 0.0, False, False, {}

    kwargs = {k: v for k, v in copy.deepcopy(hp).items() if k not in ("n_envs", "policy")}
    venv = DummyVecEnv([StandIn] * n_envs)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the real construction warns (e.g. a batch that does not divide)
            algo_class(algo)(hp.get("policy", "MlpPolicy"), venv, device="cpu", verbose=0, **kwargs)
    except (AssertionError, ValueError, TypeError, KeyError, MemoryError) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise ConfigError(f"{src}: Stable-Baselines3 refused these {algo} hyperparameters ({why})") from None
    finally:
        venv.close()


__all__ = ["MAX_ENVS", "POLICIES", "RESERVED", "RULES", "check_hyperparams", "valid_keys"]
