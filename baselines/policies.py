"""Classical switching policies with Stable-Baselines3's ``predict`` signature.

Every policy acts on the observation of `coalenv.observation` (what the
agents know: ``x̂``, ``u``, ``ρ``, the current topology, time), never on the
true state, and returns topology actions: a link bitmask per observation
(the ``Discrete(2^L)`` index) or, with ``action_format="multibinary"``, the
link bits.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from coalenv.config import PlatoonConfig
from coalenv.errors import ConfigError, ConfigTypeError
from coalenv.gains import GainTable
from coalenv.observation import ObservationLayout
from coalenv.switching import SwitchingRule
from coalenv.topology import check_mask, mask_to_action, n_topologies

ACTION_FORMATS = ("discrete", "multibinary")


class Policy:
    """Shared batching and action formatting."""

    def __init__(self, config: PlatoonConfig, layout: ObservationLayout, action_format: str) -> None:
        if action_format not in ACTION_FORMATS:
            raise ConfigError(f"action_format: expected one of {ACTION_FORMATS} but found {action_format!r}")
        if layout.n_cars != config.n_cars or layout.n_links != config.n_links:
            raise ConfigError(
                f"layout: expected N={config.n_cars}, L={config.n_links} but found "
                f"N={layout.n_cars}, L={layout.n_links}"
            )
        self.config = config
        self.layout = layout
        self.action_format = action_format

    @staticmethod
    def _env_parts(env: Any) -> tuple[GainTable, ObservationLayout, str]:
        base = getattr(env, "unwrapped", env)
        try:
            table = base.gain_table
            layout = base.observation_layout
        except AttributeError:
            raise ConfigTypeError(
                "from_env: expected a coalenv env with `gain_table` and `observation_layout`"
            ) from None
        fmt = getattr(base, "action_format", "discrete")
        return table, layout, fmt

    def _decide(self, fields: dict[str, np.ndarray], i: int) -> int:
        raise NotImplementedError

    def _format(self, masks: np.ndarray) -> np.ndarray:
        return mask_to_action(masks, self.action_format, self.config.n_links)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Actions for one observation ``(size,)`` or a batch ``(n, size)``; state is passed through."""
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        batch = obs[None, :] if single else obs
        if batch.ndim != 2:
            raise ConfigError(
                f"observation: expected shape ({self.layout.size},) or (n, {self.layout.size}) but found {obs.shape}"
            )
        fields = self.layout.decode(batch)
        masks = np.array([self._decide(fields, i) for i in range(batch.shape[0])], dtype=np.int64)
        actions = self._format(masks)
        return (actions[0] if single else actions), state


class LMISwitcher(Policy):
    """The paper's Algorithm: pick the topology with the smallest ``r_Λ``.

    ``r_Λ = max over the box around E(𝐏, x̂, ρ) of ξᵀ P_Λ ξ + κ c |Λ|``,
    computed exactly by split vertex enumeration (`coalenv.switching`).
    Ties keep the current topology.  ``worst_case="ellipsoid"`` takes the
    exact maximum over the ellipsoid instead of its box (a tighter bound on
    the same guarantee); ``"auto"`` (default) is the box up to N = 6 and the
    ellipsoid beyond, and ``"box"`` beyond N = 6 is an error.
    """

    def __init__(
        self,
        table: GainTable,
        layout: ObservationLayout,
        action_format: str = "discrete",
        worst_case: str = "auto",
    ) -> None:
        super().__init__(table.config, layout, action_format)
        self.table = table
        self.rule = SwitchingRule(table, worst_case)

    @classmethod
    def from_env(cls, env: Any, worst_case: str | None = None) -> LMISwitcher:
        """The switcher for ``env``; ``worst_case`` defaults to the env's own option."""
        table, layout, fmt = cls._env_parts(env)
        if worst_case is None:
            worst_case = getattr(getattr(getattr(env, "unwrapped", env), "options", None), "worst_case", "auto")
        return cls(table, layout, fmt, worst_case)

    def _decide(self, f: dict[str, np.ndarray], i: int) -> int:
        return self.rule.choose(f["xhat"][i], f["u"][i], float(f["rho"][i]), int(f["topology"][i]))


class FixedTopology(Policy):
    """Always the same topology: ``centralized`` (all links), ``decentralized`` (none), or any mask."""

    def __init__(
        self, config: PlatoonConfig, layout: ObservationLayout, mask: int, action_format: str = "discrete"
    ) -> None:
        super().__init__(config, layout, action_format)
        self.mask = check_mask(mask, config)

    @classmethod
    def centralized(cls, config: PlatoonConfig, layout: ObservationLayout, **kw: Any) -> FixedTopology:
        return cls(config, layout, n_topologies(config) - 1, **kw)

    @classmethod
    def decentralized(cls, config: PlatoonConfig, layout: ObservationLayout, **kw: Any) -> FixedTopology:
        return cls(config, layout, 0, **kw)

    @classmethod
    def from_env(cls, env: Any, mask: int | str = "centralized") -> FixedTopology:
        table, layout, fmt = cls._env_parts(env)
        if mask == "centralized":
            mask = n_topologies(table.config) - 1
        elif mask == "decentralized":
            mask = 0
        elif isinstance(mask, str):
            raise ConfigError(f"mask: expected 'centralized', 'decentralized' or an int but found {mask!r}")
        return cls(table.config, layout, int(mask), fmt)

    def _decide(self, f: dict[str, np.ndarray], i: int) -> int:
        return self.mask


class RandomTopology(Policy):
    """A certified topology drawn uniformly at every decision (seeded)."""

    def __init__(
        self,
        table: GainTable,
        layout: ObservationLayout,
        seed: int | None = None,
        action_format: str = "discrete",
    ) -> None:
        super().__init__(table.config, layout, action_format)
        self.masks = np.array(table.masks, dtype=np.int64)
        self.rng = np.random.default_rng(seed)

    @classmethod
    def from_env(cls, env: Any, seed: int | None = None) -> RandomTopology:
        table, layout, fmt = cls._env_parts(env)
        return cls(table, layout, seed, fmt)

    def _decide(self, f: dict[str, np.ndarray], i: int) -> int:
        return int(self.rng.choice(self.masks))
