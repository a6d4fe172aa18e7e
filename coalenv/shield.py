"""The certificate shield: let an agent choose only topologies that keep the paper's guarantee.

The paper's stability argument needs the index ``r_Λ`` not to increase at a
switch: the topology chosen at a decision must have ``r`` no larger than the
topology that was active. Staying always qualifies, so the shield replaces
an action that breaks the rule by the current topology (and says so in
``info["shielded"]``). A learned switcher behind the shield inherits the
paper's guarantee.

With a budget ``B > 0`` (``shield_budget``) the shield also admits switches
that raise ``r``, as long as the increases of the episode add up to at most
``B · r(0)``, ``r(0)`` being the index of the topology that is active at
reset (`coalenv.switching.budget_allows`); once the budget is spent the
paper's rule holds. What this guarantees is derived in
``docs/certificate_budget.md``.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from .errors import ConfigTypeError
from .switching import budget_allows, check_budget
from .topology import mask_to_action

#: Keys the shield adds to every reset's and step's info.
SHIELD_INFO_KEYS = ("shielded", "shield_r0", "shield_budget_spent", "shield_budget_left")


class CertificateShield(gym.Wrapper):
    """Wrap a `PlatoonEnv`; topologies the (budgeted) certificate refuses are replaced by the current one.

    Parameters
    ----------
    env : PlatoonEnv
        The env to shield.
    budget : float
        ``B >= 0``: the increases of ``r`` that switches may add up to, in
        units of ``r(0)``. ``0`` (default) is the paper's rule; ``inf``
        admits every certified topology (no certificate constraint; a
        topology that the design dropped is still replaced).

    ``info["shielded"]`` is True when the agent's choice was replaced, and
    ``info["requested_topology"]`` is what it asked for (both at reset too:
    False and the current topology). ``info["shield_r0"]`` is ``r(0)``,
    ``info["shield_budget_spent"]`` the increases of ``r`` admitted so far
    and ``info["shield_budget_left"]`` what is left of ``B · r(0)``
    (``inf`` when ``B = inf``), all in the units of ``r``.
    """

    def __init__(self, env: gym.Env, budget: float = 0.0) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not hasattr(base, "certificate_bounds"):
            raise ConfigTypeError("env: CertificateShield expects a coalenv PlatoonEnv")
        self.budget = check_budget(budget)
        self._r0 = math.nan
        self._spent = 0.0

    @property
    def r0(self) -> float:
        """``r(0)``: the index of the topology that was active at the last reset."""
        return self._r0

    @property
    def budget_spent(self) -> float:
        """Sum of the increases of ``r`` admitted since the last reset (units of ``r``)."""
        return self._spent

    @property
    def budget_left(self) -> float:
        """``B · r(0)`` minus what is spent (``inf`` when ``B = inf``)."""
        if self.budget == math.inf:
            return math.inf
        return self.budget * self._r0 - self._spent

    def safe_topologies(self) -> np.ndarray:
        """Masks the certificate admits at the current decision (always includes the current one)."""
        base = self.env.unwrapped
        r = base.certificate_bounds()
        r_now = float(r[base.state["topology"]])
        ok = [budget_allows(r_now, float(v), self._spent, self.budget, self._r0)[0] for v in r]
        return np.flatnonzero(ok)

    def _add_info(self, info: dict[str, Any], shielded: bool) -> dict[str, Any]:
        info["shielded"] = shielded
        info["shield_r0"] = self._r0
        info["shield_budget_spent"] = self._spent
        info["shield_budget_left"] = self.budget_left
        return info

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        base = self.env.unwrapped
        self._r0 = float(base.certificate_bounds()[base.state["topology"]])
        self._spent = 0.0
        return obs, self._add_info(info, False)

    def step(self, action: Any):
        base = self.env.unwrapped
        requested = base.topology_of(action)
        r = base.certificate_bounds()
        current = base.state["topology"]
        safe, spent = budget_allows(float(r[current]), float(r[requested]), self._spent, self.budget, self._r0)
        applied = requested if safe else current
        act = mask_to_action(applied, base.action_format, base.config.n_links)
        obs, reward, terminated, truncated, info = self.env.step(act)
        self._spent = spent
        info["requested_topology"] = requested
        return obs, reward, terminated, truncated, self._add_info(info, not safe)


def make_shielded(shield_budget: float = 0.0, **kwargs: Any) -> gym.Env:
    """Entry point of ``coalenv/PlatoonShielded-v0``: ``shield_budget`` is the shield's ``B``,
    every other keyword goes to `PlatoonEnv`."""
    from .env import PlatoonEnv

    budget = check_budget(shield_budget)  # before the env is built: a bad budget fails fast
    return CertificateShield(PlatoonEnv(**kwargs), budget)
