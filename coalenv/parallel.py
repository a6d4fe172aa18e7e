"""PettingZoo ``ParallelEnv``: every car asks for its own links.

Built on `PlatoonEnv` (same dynamics, gains, disturbances and episode), with
the topology assembled from the cars' requests: a link is on when both of
its cars ask for it (``link_rule="both"``, default) or when either does
(``"either"``).
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .config import PlatoonConfig
from .env import EnvOptions, PlatoonEnv
from .gains import GainTable
from .observation import RHO_SCALE, U_SCALE, X_SCALE

LINK_RULES = ("both", "either")
REWARDS = ("team", "local")


class PlatoonParallelEnv(ParallelEnv):
    r"""The platoon as N agents ``car_1..car_N``, each deciding its own links.

    ## Action Space

    ``MultiBinary(D)`` per car, ``D`` the largest number of links at one car
    (2 on the chain): entry ``j`` asks for the car's ``j``-th link in the order
    of ``config.links``; entries beyond the car's own links are ignored.

    ## Observation Space

    ``Box(float64)`` of the same size for every car (parameter sharing):

    | slice | size | content |
    |---|---|---|
    | own | 4 | own ``x̂_i`` (× 1/4) and ``u_i`` (× 1/8) |
    | ρ, log ρ, time | 3 | the error-ellipsoid bound as in Platoon-v0, and ``k / horizon`` |
    | coalition | 4N | ``x̂_j, u_j`` of every car j in the car's coalition, 0 elsewhere |
    | members | N | 1 for the cars in the car's coalition |
    | id | N | one-hot of the car |
    | links | D | own links on (1) or off (0), padded with 0 |

    ## Rewards

    ``reward="team"`` (default): every car gets Platoon-v0's reward.
    ``reward="local"``: ``-(own stage cost over the period + half the cost of
    each own link on) / reward_scale``; the local rewards sum to the team reward.

    ## Episode End, Starting State, Disturbances

    As `coalenv.env.PlatoonEnv`; all agents end together.

    ## Version History

    * v0: initial version (coalenv 0.1).
    """

    metadata = {"name": "coalenv_platoon_v0", "render_modes": ["rgb_array", "human"], "is_parallelizable": True}

    def __init__(
        self,
        config: PlatoonConfig | None = None,
        options: EnvOptions | dict | None = None,
        gain_table: GainTable | None = None,
        link_rule: str = "both",
        reward: str = "team",
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        if link_rule not in LINK_RULES:
            raise ValueError(f"link_rule: expected one of {LINK_RULES} but found {link_rule!r}")
        if reward not in REWARDS:
            raise ValueError(f"reward: expected one of {REWARDS} but found {reward!r}")
        kwargs["action_format"] = "discrete"
        self._env = PlatoonEnv(config=config, options=options, gain_table=gain_table, render_mode=render_mode, **kwargs)
        self.render_mode = render_mode
        self.config = self._env.config
        self.gain_table = self._env.gain_table
        self.link_rule = link_rule
        self.reward_mode = reward
        cfg = self.config
        n = cfg.n_cars
        self.possible_agents = [f"car_{i}" for i in range(1, n + 1)]
        self.agents: list[str] = []
        self._own_links = [[k for k, p in enumerate(cfg.links) if i in p] for i in range(1, n + 1)]
        self.max_degree = max([1] + [len(v) for v in self._own_links])
        # which (car, slot) requests each link: link k = {a, b}
        self._slots = []
        for k, (a, b) in enumerate(cfg.links):
            self._slots.append(((a - 1, self._own_links[a - 1].index(k)), (b - 1, self._own_links[b - 1].index(k))))
        self._slot_list = [(1 << k, sa, sb) for k, (sa, sb) in enumerate(self._slots)]
        self._build_observation_maps()
        self._env.replace_observation_map(self._maps)
        m = self._env.model
        owner = m.owner
        self._car_weights = [np.where(owner == i, m.stage_weights, 0.0) for i in range(n)]
        self._own_link_count = np.array(
            [[sum(mask >> k & 1 for k in own) for own in self._own_links] for mask in range(self._env.n_topologies)],
            dtype=float,
        )

    # ------------------------------------------------------------ spaces
    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo expects
    def observation_space(self, agent: str) -> spaces.Box:
        self._agent_index(agent)
        return spaces.Box(self._obs_low, self._obs_high, dtype=np.float64)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.MultiBinary:
        self._agent_index(agent)
        return spaces.MultiBinary(self.max_degree)

    def _agent_index(self, agent: str) -> int:
        try:
            return self.possible_agents.index(agent)
        except ValueError:
            raise KeyError(f"agent: expected one of {self.possible_agents} but found {agent!r}") from None

    def _build_observation_maps(self) -> None:
        """Per topology, the linear map ξ -> every car's observation (N, d), plus constants."""
        cfg = self.config
        n, nx, nu = cfg.n_cars, cfg.n_x, cfg.n_u
        nxi = 2 * nx + nu
        d = 4 + 3 + 4 * n + n + n + self.max_degree
        self.obs_size = d
        env = self._env
        m_all = env.n_topologies
        maps = np.zeros((m_all, nxi, n * d))
        const = np.zeros((m_all, n, d))
        for mask in range(m_all):
            lab = np.zeros(n, dtype=int)
            for ci, group in enumerate(env.model.coalitions[mask]):
                for car in group:
                    lab[car - 1] = ci
            for i in range(n):
                base = i * d

                def put_car(j: int, col0: int, i_base: int = base, mask: int = mask) -> None:
                    for s in range(3):  # x̂_j = x_j + e_j
                        maps[mask, 3 * j + s, i_base + col0 + s] = X_SCALE
                        maps[mask, nx + nu + 3 * j + s, i_base + col0 + s] = X_SCALE
                    maps[mask, nx + j, i_base + col0 + 3] = U_SCALE

                put_car(i, 0)
                for j in range(n):
                    if lab[j] == lab[i]:
                        put_car(j, 7 + 4 * j)
                        const[mask, i, 7 + 4 * n + j] = 1.0
                const[mask, i, 7 + 5 * n + i] = 1.0
                for slot, k in enumerate(self._own_links[i]):
                    const[mask, i, 7 + 6 * n + slot] = float(mask >> k & 1)
        self._maps = maps
        self._const = const
        b = env.options.diverge_bound
        low = np.zeros(d)
        high = np.ones(d)
        xs = [*range(0, 3), *range(7, 7 + 4 * n)]
        for c in xs:
            is_u = (c == 3) or (c >= 7 and (c - 7) % 4 == 3)
            lim = b * U_SCALE if is_u else 2 * b * X_SCALE
            low[c], high[c] = -lim, lim
        low[3], high[3] = -b * U_SCALE, b * U_SCALE
        box = env.observation_space
        sl = env.observation_layout.slices
        low[4], high[4] = box.low[sl["rho"]][0], box.high[sl["rho"]][0]
        low[5], high[5] = box.low[sl["log_rho"]][0], box.high[sl["log_rho"]][0]
        high[6] = box.high[sl["time"]][0]
        self._obs_low, self._obs_high = low, high

    # ------------------------------------------------------------- helpers
    def _observations(self, linear: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Every car's observation; ``linear`` is ``ξ @ maps[mask]`` when the step computed it."""
        env = self._env
        mask = env._topology
        if linear is None:
            linear = env._xi @ self._maps[mask]
        o = linear.reshape(self.config.n_cars, self.obs_size)
        o += self._const[mask]
        rho = env._rho
        o[:, 4:7] = (rho * RHO_SCALE, math.log(rho + 1e-12) / 16.0, env._k / env.horizon_steps)
        return dict(zip(self.possible_agents, o))

    def topology_of(self, actions: dict[str, Any]) -> int:
        """The link bitmask the cars' requests give under ``link_rule``."""
        try:
            rows = [actions[a] for a in self.possible_agents]
        except KeyError as exc:
            raise ValueError(f"actions: missing an action for {exc.args[0]}") from None
        if len(actions) != len(rows):
            extra = sorted(set(actions) - set(self.possible_agents))
            raise ValueError(f"actions: unknown agent(s) {extra}; agents are {self.possible_agents}")
        d = self.max_degree
        r = []
        ok = True
        for row in rows:
            x = row.tolist() if type(row) is np.ndarray else row
            if type(x) is not list or len(x) != d or not (x.count(0) + x.count(1) == d):
                ok = False
                break
            r.append(x)
        if not ok:
            for agent, row in zip(self.possible_agents, rows):
                a = np.asarray(row)
                if a.shape != (d,) or not np.all((a == 0) | (a == 1)):
                    raise ValueError(
                        f"actions[{agent!r}]: expected an element of {self.action_space(agent)} but found {row!r}"
                    )
            r = [np.asarray(row).astype(int).tolist() for row in rows]
        mask = 0
        if self.link_rule == "both":
            for bit, (ca, sa), (cb, sb) in self._slot_list:
                if r[ca][sa] and r[cb][sb]:
                    mask |= bit
        else:
            for bit, (ca, sa), (cb, sb) in self._slot_list:
                if r[ca][sa] or r[cb][sb]:
                    mask |= bit
        return mask

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None):
        if options:
            known = {"initial_state", "initial_estimate"}
            unknown = sorted(set(options) - known)
            if unknown:
                # PettingZoo's API test passes arbitrary options; warn rather than fail
                warnings.warn(f"reset options: ignoring unknown key(s) {unknown}; valid: {sorted(known)}", stacklevel=2)
            options = {k: v for k, v in options.items() if k in known}
        _, info = self._env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        return self._observations(), {a: dict(info) for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        mask = self.topology_of(actions)
        env = self._env
        mask, requested = env._applied(mask)
        xi0 = env._xi
        linear, reward, term, trunc, info = env._advance(mask)
        if requested is not None:
            info["action_replaced"] = True
            info["requested_topology"] = requested
        obs = self._observations(linear)
        agents = self.agents
        if self.reward_mode == "team":
            rewards = dict.fromkeys(agents, reward)
        else:
            rewards = self._local_rewards(xi0, mask, info)
        terms = dict.fromkeys(agents, term)
        truncs = dict.fromkeys(agents, trunc)
        infos = dict.fromkeys(agents, info)  # one info dict, shared by every car
        if term or trunc:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def _local_rewards(self, xi0: np.ndarray, mask: int, info: dict) -> dict[str, float]:
        """Own stage cost over the period + half of each own link's cost, scaled."""
        env = self._env
        cfg = self.config
        scale = env.options.reward_scale
        if info["diverged"]:
            share = info["cost"]["total"] / cfg.n_cars
            return {a: -share / scale for a in self.agents}
        m = env.model
        if env._fast:
            own = np.einsum("i,cij,j->c", xi0, m.gram_car[mask], xi0)
        else:
            # the disturbed period was already drawn and run by env.step; the per-car split of
            # its stage cost is recorded there
            own = env._last_car_costs
        link_half = 0.5 * cfg.link_cost * cfg.period_steps * self._own_link_count[mask]
        return {a: -float(own[i] + link_half[i]) / scale for i, a in enumerate(self.agents)}

    def render(self):
        return self._env.render()

    def close(self) -> None:
        self._env.close()

    def state(self) -> np.ndarray:
        """The global observation (Platoon-v0's)."""
        return self._env._obs()
