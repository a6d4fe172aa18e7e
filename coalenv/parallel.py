"""PettingZoo ``ParallelEnv``: every car asks for its own links.

A thin adapter over the simulation core (`coalenv.core`, one row) with the
dynamics, gains, disturbances and episode of `PlatoonEnv`; the topology is
assembled from the cars' requests: a link is on when both of its cars ask
for it (``link_rule="both"``, default) or when either does (``"either"``).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .config import PlatoonConfig
from .env import PlatoonEnv
from .episode import (
    RESET_KEYS,
    EnvOptions,
    certificate_bounds,
    check_reset_options,
    draw_period,
    link_channel,
    make_core,
    sample_initial_state,
    step_info,
)
from .errors import ActionError, ConfigError, NeedsResetError, UnknownNameError
from .gains import GainTable
from .observation import RHO_SCALE, U_SCALE, X_SCALE, CarObservationLayout
from .validate import choice, mapping, shown
from .validate import seed as check_seed

LINK_RULES = ("both", "either")
REWARDS = ("team", "local")


#: Action row types that take `PlatoonParallelEnv.topology_of`'s lookup (what the clients pass).
_ROWS = (list, tuple)
_BITS = frozenset((0, 1))


class PlatoonParallelEnv(ParallelEnv):
    r"""The platoon as N agents ``car_1..car_N``, each deciding its own links.

    ## Action Space

    ``MultiDiscrete([2] * D)`` per car, ``D`` the largest number of links at
    one car (2 on the chain): entry ``j`` (0 or 1) asks for the car's ``j``-th
    link in the order of ``config.links``; entries beyond the car's own links
    are ignored. Every element the space's ``contains`` accepts is valid
    (integer arrays or lists).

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

    ## Infos and state

    Every car gets its own info dict, with `PlatoonEnv`'s flat keys (the
    team's costs ``cost_J_x`` ... ``cost_total``, ``topology``, ``coalition``,
    ``rho``, ...) plus ``own_cost`` (the car's own stage cost over the
    period, unscaled), the same keys at reset and step. ``state()`` is
    Platoon-v0's observation, in ``state_space``.

    ## Version History

    * v1: per-car actions ``MultiDiscrete([2] * D)`` (was ``MultiBinary(D)``);
      flat per-car infos; ``state_space``.
    * v0: initial version (coalenv 0.1).
    """

    metadata = {"name": "coalenv_platoon_v1", "render_modes": ["rgb_array", "human"], "is_parallelizable": True}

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
        link_rule = choice("link_rule", link_rule, LINK_RULES)
        reward = choice("reward", reward, REWARDS)
        kwargs["action_format"] = "discrete"
        # the single-agent env gives the validated options, the global observation and its space
        self._global = PlatoonEnv(config=config, options=options, gain_table=gain_table, **kwargs)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode: expected one of {self.metadata['render_modes']} but found {render_mode!r}")
        self.render_mode = render_mode
        g = self._global
        self.config = cfg = g.config
        self.options = g.options
        self.gain_table = g.gain_table
        self.horizon_steps = g.horizon_steps
        self.n_topologies = g.n_topologies
        self.link_rule = link_rule
        self.reward_mode = reward
        n = cfg.n_cars
        self.possible_agents = [f"car_{i}" for i in range(1, n + 1)]
        self.agents: list[str] = []
        self.own_links = [[k for k, p in enumerate(cfg.links) if i in p] for i in range(1, n + 1)]
        """Every car's links (indices into ``config.links``), in the order of its action entries."""
        self._own_links = self.own_links
        self.max_degree = max([1] + [len(v) for v in self._own_links])
        d = self.max_degree
        # the cars' requests in turn, d entries each: the two entries that ask for link k = {a, b}
        self._link_requests = [
            (1 << k, d * (a - 1) + self._own_links[a - 1].index(k), d * (b - 1) + self._own_links[b - 1].index(k))
            for k, (a, b) in enumerate(cfg.links)
        ]
        # every request seen -> link bitmask, when there are few enough to keep (at most 4096)
        self._mask_of_bits: dict[tuple, int] | None = {} if d * n <= 12 else None
        self.model = g.model
        readout, bias, index = self._build_observation_index()
        self._obs_index = list(index)  # one row per topology: indexing a list is cheaper
        self.core = make_core(self.gain_table, self.options, 1, readout=readout, readout_bias=bias)
        own_link_count = np.array(
            [[sum(mask >> k & 1 for k in own) for own in self._own_links] for mask in range(self.n_topologies)],
            dtype=float,
        )
        self._valid = self.model.valid.tolist()
        self._labels = list(self.model.labels)  # one row per topology: indexing a list is cheaper
        self._links, self._within = link_channel(self.options, self.model.valid, self.config.n_links)
        self._draws = self.options.disturbed or self._links is not None
        self._info_certificate = self.options.info_certificate
        self._n_cars = self.config.n_cars
        # half of each own link's cost over a period, per topology and car
        link_half = 0.5 * cfg.link_cost * cfg.period_steps * own_link_count
        self._link_half_rows = list(link_half)  # one row per topology: indexing a list is cheaper
        self._reward_scale = self.options.reward_scale
        self._rule = None
        self.np_random = np.random.default_rng()
        obs_space = spaces.Box(self._obs_low, self._obs_high, dtype=np.float64)
        act_space = spaces.MultiDiscrete([2] * self.max_degree)
        # one space object per agent, as PettingZoo expects
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self.state_space = g.observation_space
        self.topology_history: list[int] = []
        """Topologies applied in this episode, one per step."""
        self._render_view = _RenderView(self)

    # ------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[self._agent(agent)]

    def action_space(self, agent: str) -> spaces.MultiDiscrete:
        return self.action_spaces[self._agent(agent)]

    def _agent(self, agent: str) -> str:
        if agent not in self.observation_spaces:
            raise UnknownNameError(f"agent: expected one of {self.possible_agents} but found {agent!r}")
        return agent

    def _build_observation_index(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every car's observation as a gather from one short vector ``g``.

        ``g = [x̂ (× 1/4), u (× 1/8), ρ, log ρ, time, 0, 1]`` is the core's readout of the
        next state (a linear map of ξ and a constant; the three scalars are filled in
        per step). Returns the readout ``(7N, G)``, its constant ``(G,)`` and, per
        topology, the positions in ``g`` of every car's observation, ``(2^L, N, d)``; sets the
        observation layout's size and bounds.
        """
        cfg = self.config
        n, nx, nu = cfg.n_cars, cfg.n_x, cfg.n_u
        lay = CarObservationLayout(n, self.max_degree)
        sl = lay.slices
        d = self.obs_size = lay.size
        i_u, i_scalars = nx, nx + nu  # where u and the scalars start in g
        zero, one = i_scalars + 3, i_scalars + 4
        readout = np.zeros((2 * nx + nu, one + 1))
        for j in range(nx):  # x̂_j = x_j + e_j
            readout[j, j] = readout[nx + nu + j, j] = X_SCALE
        for j in range(nu):
            readout[nx + j, i_u + j] = U_SCALE
        bias = np.zeros(one + 1)
        bias[one] = 1.0
        m_all = self.n_topologies
        index = np.full((m_all, n, d), zero, dtype=np.intp)
        for mask in range(m_all):
            lab = self.model.labels[mask]
            for i in range(n):
                row = index[mask, i]

                def put_car(j: int, block: slice, row: np.ndarray = row) -> None:
                    row[block.start : block.start + 3] = range(3 * j, 3 * j + 3)
                    row[block.start + 3] = i_u + j

                put_car(i, sl["own"])
                row[lay.scalars] = range(i_scalars, i_scalars + 3)
                for j in range(n):
                    if lab[j] == lab[i]:
                        put_car(j, lay.car_block(j))
                        row[sl["members"].start + j] = one
                row[sl["id"].start + i] = one
                for slot, k in enumerate(self._own_links[i]):
                    if mask >> k & 1:
                        row[sl["links"].start + slot] = one
        b = self.options.diverge_bound
        low = np.zeros(d)
        high = np.ones(d)
        for block in [sl["own"], *(lay.car_block(j) for j in range(n))]:
            x_cols, u_col = slice(block.start, block.start + 3), block.start + 3
            low[x_cols], high[x_cols] = -2 * b * X_SCALE, 2 * b * X_SCALE
            low[u_col], high[u_col] = -b * U_SCALE, b * U_SCALE
        box = self._global.observation_space
        g_sl = self._global.observation_layout.slices
        for name in ("rho", "log_rho"):
            low[sl[name]], high[sl[name]] = box.low[g_sl[name]][0], box.high[g_sl[name]][0]
        high[sl["time"]] = box.high[g_sl["time"]][0]
        self._obs_low, self._obs_high = low, high
        self._i_scalars = i_scalars
        return readout, bias, index

    # ------------------------------------------------------------- helpers
    def _observations(self, g: np.ndarray, mask: int, rho: float, k: int) -> dict[str, np.ndarray]:
        """Every car's observation under topology ``mask``, from the readout ``g`` of the state
        (`_build_observation_index`) with ``ρ`` and step ``k``."""
        i = self._i_scalars
        g[i] = rho * RHO_SCALE
        g[i + 1] = math.log(rho + 1e-12) / 16.0
        g[i + 2] = k / self.horizon_steps
        return dict(zip(self.possible_agents, g[self._obs_index[mask]]))

    def topology_of(self, actions: dict[str, Any]) -> int:
        """The link bitmask the cars' requests give under ``link_rule``."""
        try:
            rows = [actions[a] for a in self.possible_agents]
        except KeyError as exc:
            raise ActionError(f"actions: missing an action for {exc.args[0]}") from None
        except (TypeError, IndexError):  # not a mapping (None, a list, an array)
            raise ActionError(
                f"actions: expected a dict of one action per agent {self.possible_agents} but found {shown(actions)}"
            ) from None
        if len(actions) != len(rows):
            extra = sorted(set(actions) - set(self.possible_agents), key=str)
            raise ActionError(f"actions: unknown agent(s) {extra}; agents are {self.possible_agents}")
        # the common case: every row a 0/1 sequence (or array) of length d, looked up by value
        d = self.max_degree
        flat: list[Any] = []
        try:
            for row in rows:
                bits = row.tolist() if type(row) is np.ndarray else row
                if type(bits) not in _ROWS or len(bits) != d:
                    return self._topology_of_rows(rows)
                flat += bits
            key = tuple(flat)
            seen = self._mask_of_bits
            mask = None if seen is None else seen.get(key)
            if mask is None:
                if not _BITS >= set(key):  # an entry other than 0 and 1
                    return self._topology_of_rows(rows)
                mask = self._mask_of_requests(key)
                if seen is not None:
                    seen[key] = mask
        except TypeError:  # a nested row: not hashable
            return self._topology_of_rows(rows)
        return mask

    def _topology_of_rows(self, rows: list[Any]) -> int:
        """`topology_of` for rows not given as 0/1 sequences of the right length: each is checked
        against its space (and refused by name), then converted."""
        for agent, row in zip(self.possible_agents, rows):
            if not self.action_spaces[agent].contains(row):
                raise ActionError(
                    f"actions[{agent!r}]: expected an element of {self.action_spaces[agent]} but found {row!r}"
                )
        return self._mask_of_requests(tuple(b for row in rows for b in np.asarray(row).astype(int).tolist()))

    def _mask_of_requests(self, bits: tuple[int, ...]) -> int:
        """The link bitmask of the cars' 0/1 requests ``bits`` (car i's d entries at ``d i``)."""
        both = self.link_rule == "both"
        mask = 0
        for bit, ia, ib in self._link_requests:
            ra, rb = bits[ia], bits[ib]
            if (ra and rb) if both else (ra or rb):
                mask |= bit
        return mask

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.np_random = np.random.default_rng(check_seed(seed))
        options = mapping("reset options", options)
        if options:
            known = set(RESET_KEYS)
            unknown = sorted(set(options) - known)
            if unknown:
                # PettingZoo's API test passes arbitrary options; warn rather than fail
                warnings.warn(f"reset options: ignoring unknown key(s) {unknown}; valid: {sorted(known)}", stacklevel=2)
            options = {k: v for k, v in options.items() if k in known}
        given = check_reset_options(options, self.config)
        x0, xhat0 = given if given is not None else sample_initial_state(self.np_random, self.config, self.options)
        c = self.core
        c.reset(0, x0, xhat0)
        if self._links is not None:
            self._links.reset(self.np_random)
        self.agents = list(self.possible_agents)
        self.topology_history = []
        top, rho = int(c.topology[0]), float(c.rho[0])
        cert = (self._certificate_bounds(), True) if self.options.info_certificate else None
        zeros = [0.0] * self.config.n_cars
        return self._observations(c.read(0), top, rho, int(c.k[0])), self._infos(
            step_info(self._labels, top, rho, certificate=cert), zeros
        )

    def _infos(self, shared: dict[str, Any], own: list[float]) -> dict[str, dict[str, Any]]:
        """One info dict per car: the team's keys and the car's own cost."""
        infos = {}
        for a, c in zip(self.agents, own):
            infos[a] = info = shared.copy()
            info["own_cost"] = c
        return infos

    def _certificate_bounds(self) -> np.ndarray:
        from .switching import SwitchingRule

        if self._rule is None:
            self._rule = SwitchingRule(self.gain_table, self.options.worst_case)
        c = self.core
        nx, nu = self.config.n_x, self.config.n_u
        return certificate_bounds(self._rule, self.n_topologies, c.xhat(0), c.xi[0, nx : nx + nu], float(c.rho[0]))

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise NeedsResetError("step() called after the episode ended; call reset() first")
        mask = self.topology_of(actions)
        c = self.core
        requested = None
        if not self._valid[mask]:
            if self.options.uncertified_action != "keep":
                raise ActionError(
                    f"actions: topology {mask} was dropped by the design ({self.gain_table.dropped.get(mask, '?')}); "
                    "uncertified_action='keep' applies the current topology instead"
                )
            mask, requested = int(c.topology[0]), mask
        cert = None
        if self._info_certificate:
            r = self._certificate_bounds()
            cert = (r, bool(r[mask] <= r[c.topology[0]]))
        dist = None
        charged = mask
        if self._draws:  # links that are down leave the requested ones charged
            dist, mask = draw_period(
                self.np_random, self.config, self.options, c.k.item(0), mask, self._links, self._within
            )
        res = c.advance_one(mask, dist, car_costs=True, charged=None if charged == mask else charged)
        _, _, _, jx, je, comm, total, diverged, truncated, rho, k, outputs, car, _, _ = res
        obs = self._observations(outputs, mask, rho, k)
        self.topology_history.append(mask)
        agents = self.agents
        # the divergence penalty is shared equally and charges no link cost
        own = (car if diverged else car + self._link_half_rows[charged]).tolist()
        if self.reward_mode == "team":
            rewards = dict.fromkeys(agents, -total / self._reward_scale)
        else:
            rewards = {a: -c / self._reward_scale for a, c in zip(agents, own)}
        terms = dict.fromkeys(agents, diverged)
        truncs = dict.fromkeys(agents, truncated)
        shared = step_info(self._labels, mask, rho, (jx, je, comm, total), diverged, requested, cert, charged & ~mask)
        infos = self._infos(shared, own)
        if diverged or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def render(self):
        if self.render_mode is None:
            warnings.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human'", stacklevel=2
            )
            return None
        from .render import render_platoon

        return render_platoon(self._render_view, self.render_mode)

    def close(self) -> None:
        from .render import close_figure

        close_figure(self._render_view)

    def state(self) -> np.ndarray:
        """The global observation: Platoon-v0's, in ``state_space``."""
        c = self.core
        lay = self._global.observation_layout
        nx, nu = self.config.n_x, self.config.n_u
        xi = c.xi[0]
        return lay.encode(
            c.xhat(0),
            xi[nx : nx + nu],
            float(c.rho[0]),
            int(c.topology[0]),
            int(c.k[0]),
            x=xi[:nx] if lay.privileged else None,
        )


class _RenderView:
    """What `coalenv.render` draws, for the PettingZoo env."""

    def __init__(self, env: PlatoonParallelEnv) -> None:
        self._env = env
        self.config = env.config
        self.model = env.model

    @property
    def topology_history(self) -> list[int]:
        return self._env.topology_history

    @property
    def state(self) -> dict[str, Any]:
        return self._env.core.state_of(0)
