"""The certificate shield: let an agent choose only topologies that keep the paper's guarantee.

The paper's stability argument needs the index ``r_Λ`` not to increase at a
switch: the topology chosen at a decision must have ``r`` no larger than the
topology that was active. Staying always qualifies, so the shield replaces
an action that breaks the rule by the current topology (and says so in
``info["shielded"]``). A learned switcher behind the shield inherits the
paper's guarantee.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from .errors import ConfigTypeError


class CertificateShield(gym.Wrapper):
    """Wrap a `PlatoonEnv`; unsafe topologies are replaced by the current one.

    ``info["shielded"]`` is True when the agent's choice was replaced, and
    ``info["requested_topology"]`` is what it asked for (both at reset too:
    False and the current topology).
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not hasattr(base, "certificate_bounds"):
            raise ConfigTypeError("env: CertificateShield expects a coalenv PlatoonEnv")

    def safe_topologies(self) -> np.ndarray:
        """Masks that keep the certificate at the current decision (always includes the current one)."""
        base = self.env.unwrapped
        r = base.certificate_bounds()
        return np.flatnonzero(r <= r[base.state["topology"]])

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        info["shielded"] = False
        return obs, info

    def step(self, action: Any):
        base = self.env.unwrapped
        requested = base.topology_of(action)
        r = base.certificate_bounds()
        current = base.state["topology"]
        safe = bool(r[requested] <= r[current])
        applied = requested if safe else current
        if base.action_format == "multibinary":
            act: Any = ((applied >> np.arange(base.config.n_links)) & 1).astype(np.int8)
        else:
            act = int(applied)
        obs, reward, terminated, truncated, info = self.env.step(act)
        info["shielded"] = not safe
        info["requested_topology"] = requested
        return obs, reward, terminated, truncated, info


def make_shielded(**kwargs: Any) -> gym.Env:
    """Entry point of ``coalenv/PlatoonShielded-v0``."""
    from .env import PlatoonEnv

    return CertificateShield(PlatoonEnv(**kwargs))
