"""``coalenv/Platoon-v0``: one agent picks the communication topology every period.

A thin Gymnasium adapter over the simulation core (`coalenv.core`, one row):
it maps actions to link bitmasks and the core's state to the observation.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .config import PlatoonConfig
from .episode import (  # noqa: F401  (re-exported: the env's options and episode helpers)
    ACTION_FORMATS,
    INIT_HALF_WIDTHS,
    EnvOptions,
    certificate_bounds,
    check_reset_options,
    draw_disturbance,
    draw_initial_uniforms,
    draw_period,
    horizon_steps_of,
    initial_from_uniforms,
    leader_profile,
    link_channel,
    make_core,
    make_options,
    observation_box,
    sample_initial_state,
    step_info,
)
from .errors import ActionError, ConfigError, ConfigTypeError, NeedsResetError
from .gains import GainTable, check_table_matches, design_gains
from .observation import RHO_SCALE, U_SCALE, X_SCALE, ObservationLayout
from .simulation import EnvModel
from .validate import seed as check_seed


def observation_readout(layout: ObservationLayout) -> np.ndarray:
    """The linear part of the observation as a map of ``ξ = [x; u; e]``, shape ``(7N, size)``.

    It covers ``x̂ = x + e``, ``u`` and (privileged) ``x``; the link bits are its
    constant part (`observation_bias`), and ``ρ``, ``log ρ`` and time are filled in by the env.
    """
    n = layout.n_cars
    nx, nu = 3 * n, n
    sl = layout.slices
    m_obs = np.zeros((2 * nx + nu, layout.size))
    for j in range(nx):
        m_obs[j, sl["xhat"].start + j] = X_SCALE
        m_obs[nx + nu + j, sl["xhat"].start + j] = X_SCALE
        if layout.privileged:
            m_obs[j, sl["x"].start + j] = X_SCALE
    for j in range(nu):
        m_obs[nx + j, sl["u"].start + j] = U_SCALE
    return m_obs


def observation_bias(layout: ObservationLayout, bits: np.ndarray) -> np.ndarray:
    """The constant part of the observation per topology ``(2^L, size)``: the link bits."""
    bias = np.zeros((bits.shape[0], layout.size))
    bias[:, layout.slices["topology"]] = bits
    return bias


#: Integer types that take the fast path of `PlatoonEnv.topology_of` (what SB3, Tianshou and TorchRL pass).
_INT_TYPES = (int, np.int64, np.int32, np.intp)


def action_to_mask(action: Any, space: spaces.Space, weights: np.ndarray) -> int:
    """The link bitmask of an element of ``space`` (``Discrete`` or ``MultiBinary``), or ``ValueError``."""
    if not space.contains(action):
        raise ActionError(f"action: expected an element of {space} but found {action!r}")
    if isinstance(space, spaces.Discrete):
        if isinstance(action, (bool, np.bool_)):  # Discrete.contains(True) holds, but True is no action
            raise ActionError(f"action: expected an element of {space} but found {action!r}")
        return int(action)
    return int(np.asarray(action).astype(np.int64) @ weights)


class PlatoonEnv(gym.Env):
    r"""Topology-switching coalitional control of a vehicle platoon.

    A platoon of N cars (``PlatoonConfig``; the paper's N = 4 by default)
    follows a leader. Every car runs its designed observer and dynamic
    controller; the agent chooses, every switching period ``T`` (100 plant
    steps of 10 ms), which communication links are on. Enabled links split the
    cars into coalitions whose controller and observer gains were designed
    offline by LMIs and certified (``coalenv.design_gains``). One ``step`` is one
    period: the exact closed loop is advanced ``T`` plant steps with the chosen
    topology's gains.

    ## Action Space

    ``Discrete(2^L)``: the link bitmask (bit l on = link l on; for the chain,
    link 0 = {car 1, car 2}); with ``action_format="multibinary"``,
    ``MultiBinary(L)``, one bit per link. Every element that the space's
    ``contains`` accepts is a valid action (Python and numpy integers for
    ``Discrete``; integer, boolean or float 0/1 arrays and lists for
    ``MultiBinary``); anything else raises `ActionError` (a ``ValueError``). A topology that the
    design dropped raises too, or with ``uncertified_action="keep"`` gives way
    to the current one.

    ## Observation Space

    ``Box(float64)`` of size ``3N + N + 2 + L + 1`` (``+3N`` with ``observe="true"``),
    what every agent knows after the network-wide share (paper, Assumption 4).
    Its bounds hold while ``‖[x; u; e]‖ ≤ diverge_bound``, i.e. on every step
    but the one that diverges:

    | slice | size | content (scale) |
    |---|---|---|
    | x̂ | 3N | state estimate ``[Δd_i, Δv_i, a_i]`` per car (× 1/4) |
    | u | N | inputs (× 1/8) |
    | x | 3N | true state (× 1/4), only with ``observe="true"`` (privileged) |
    | ρ | 1 | bound of the estimation-error ellipsoid ``eᵀ𝐏e ≤ ρ`` (× 1/256) |
    | log ρ | 1 | ``ln(ρ + 1e-12) / 16`` |
    | time | 1 | ``k / horizon`` |
    | topology | L | link bits of the current topology |

    ## Rewards

    ``-(Σ_k ℓ(k) + c |Λ| T) / reward_scale`` over the period, with
    ``ℓ = xᵀQ_x x + uᵀR u + eᵀQ_e e`` and ``e = x̂ - x``.

    ## Info

    Reset and step give the same keys, each a number or a fixed-shape
    array (`coalenv.episode.step_info`): ``cost_J_x``, ``cost_J_e``,
    ``cost_comm``, ``cost_total`` (the step's costs, unscaled; 0 at reset),
    ``topology`` (applied link bitmask), ``coalition`` (shape ``(N,)``: every
    car's coalition, numbered from 0 by the coalition's first car), ``rho``,
    ``diverged``, ``action_replaced`` and ``requested_topology`` (see
    ``uncertified_action``). With ``info_certificate=True`` (about
    0.1 ms a step): ``r`` (the LMI bound ``r_Λ`` of every topology at the
    decision, ``np.inf`` for dropped ones) and ``keeps_certificate`` (``r`` of
    the choice does not exceed ``r`` of the topology that was active).

    ## Starting State

    ``initial="random"`` (default): ``x`` uniform in a box of half-widths
    ``(5 m, 4.5 m/s, 4.5 m/s²) × init_scale`` per car, and the estimate off by
    ``±accel_error`` (10 m/s², random sign) on every ``a_i``; ``u = 0``;
    ``ρ(0) = e(0)ᵀ𝐏e(0)``; the current topology is the one with every link on
    (the paper's Assumption 4: a switch is decided with all links enabled). ``initial="paper"`` is the paper's run.
    ``reset(options={"initial_state": x0, "initial_estimate": xhat0})`` sets
    both (arrays of length 3N).

    ## Episode End

    Truncated at the horizon (default 20 s = 20 decisions). Terminated when
    ``‖[x; u; e]‖₂`` exceeds ``diverge_bound`` or is not finite: ``info["diverged"] = True``
    and the step costs ``diverge_penalty``. A step after the end without a
    reset raises ``RuntimeError``.

    ## Disturbances

    Leader acceleration ``a_0(t)`` (``leader``: none, brake, sine, random),
    Gaussian process and measurement noise, all drawn from ``np_random``.
    Without them the period is one closed-form jump (``𝔸^T`` and Gramians);
    with them, or ``integrator="steps"``, it is simulated step by step.

    ## Gain Table

    ``gain_table`` gives the certified gains (default ``design_gains(config)``).
    Its config must equal the env's in every field, else a `GainTableError`
    names the fields (`coalenv.gains.check_table_matches`); without
    ``config`` the table's config is used.

    ## Version History

    * v0: initial version (coalenv 0.1). Infos are flat (numbers and fixed-shape
      arrays) with the same keys at reset and step; the dynamics, rewards and
      spaces are unchanged.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 4}

    def __init__(
        self,
        config: PlatoonConfig | None = None,
        options: EnvOptions | dict | None = None,
        gain_table: GainTable | None = None,
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        if config is None:  # a given table says which platoon it is for
            config = gain_table.config if isinstance(gain_table, GainTable) else PlatoonConfig.paper()
        self.config = config
        if not isinstance(self.config, PlatoonConfig):
            raise ConfigTypeError(f"config: expected a PlatoonConfig but found {type(self.config).__name__}")
        if gain_table is not None and not isinstance(gain_table, GainTable):
            raise ConfigTypeError(f"gain_table: expected a GainTable but found {type(gain_table).__name__}")
        self.options = opts = make_options(options, kwargs)
        from .switching import resolve_method

        resolve_method(opts.worst_case, self.config.n_x)  # box beyond N = 6: an error that says why
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode: expected one of {self.metadata['render_modes']} but found {render_mode!r}")
        if gain_table is not None:  # the core runs on the table's config: it must be this env's
            check_table_matches(gain_table, self.config)
        table = gain_table if gain_table is not None else design_gains(self.config)
        self.render_mode = render_mode
        self.gain_table = table
        cfg = self.config
        self.n_topologies = 1 << cfg.n_links
        self.horizon_steps = horizon_steps_of(cfg, opts)
        self.n_decisions = int(math.ceil(self.horizon_steps / cfg.period_steps))
        self.observation_layout = lay = ObservationLayout.for_config(
            cfg, self.horizon_steps, privileged=opts.observe == "true"
        )
        self.action_format = opts.action_format
        if self.action_format == "discrete":
            self.action_space = spaces.Discrete(self.n_topologies)
        else:
            self.action_space = spaces.MultiBinary(cfg.n_links)
        bias = observation_bias(lay, EnvModel.for_table(table).bits)
        self.core = make_core(table, opts, 1, readout=observation_readout(lay), readout_bias=bias)
        self.model = self.core.model
        last_k = self.n_decisions * cfg.period_steps
        self.observation_space = observation_box(lay, self.core.pbold, opts, last_k / self.horizon_steps)
        self._weights = 1 << np.arange(cfg.n_links)
        self._discrete = self.action_format == "discrete"
        self._i_rho = lay.slices["rho"].start
        self._i_log = lay.slices["log_rho"].start
        self._i_time = lay.slices["time"].start
        self._valid = self.model.valid.tolist()
        # every action of the discrete format that is a certified topology, by value (numpy integers hash alike)
        self._certified_action = {a: a for a in range(self.n_topologies) if self._valid[a]} if self._discrete else {}
        self._labels = list(self.model.labels)  # one row per topology: indexing a list is cheaper
        self._links, self._within = link_channel(opts, self.model.valid, cfg.n_links)
        self._draws = opts.disturbed or self._links is not None
        self._info_certificate = opts.info_certificate
        self._reward_scale = opts.reward_scale
        self._rule = None
        self._done = True
        self.topology_history: list[int] = []
        """Topologies applied in this episode, one per step."""

    # ----------------------------------------------------------- helpers
    def topology_of(self, action: Any) -> int:
        """The link bitmask of an action (any element of ``action_space``), or ``ValueError``."""
        if type(action) in _INT_TYPES and self._discrete:
            a = int(action)
            if 0 <= a < self.n_topologies:
                return a
        return action_to_mask(action, self.action_space, self._weights)

    def _applied(self, mask: int) -> tuple[int, int | None]:
        """``(mask to apply, requested mask or None)``: a dropped topology raises, or with
        ``uncertified_action="keep"`` gives way to the current one."""
        if self._valid[mask]:
            return mask, None
        if self.options.uncertified_action != "keep":
            raise ActionError(
                f"action: topology {mask} was dropped by the design ({self.gain_table.dropped.get(mask, '?')}); "
                f"certified topologies: {self.gain_table.masks}; uncertified_action='keep' applies the "
                "current topology instead"
            )
        return int(self.core.topology[0]), mask

    def _finish_obs(self, obs: np.ndarray, rho: float, k: int) -> np.ndarray:
        # the readout gave x̂, u (x) and the link bits; ρ, log ρ and time are not linear in the state
        obs[self._i_rho] = rho * RHO_SCALE
        obs[self._i_log] = math.log(rho + 1e-12) / 16.0
        obs[self._i_time] = k / self.horizon_steps
        return obs

    def _obs(self) -> np.ndarray:
        c = self.core
        return self._finish_obs(c.read(0), c.rho.item(0), c.k.item(0))

    @property
    def state(self) -> dict[str, Any]:
        """The true state ``x``, estimate ``x̂``, input ``u``, ``ρ``, topology and step (copies)."""
        return self.core.state_of(0)

    # --------------------------------------------------------------- API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=check_seed(seed))
        cfg = self.config
        given = check_reset_options(options, cfg)
        x0, xhat0 = given if given is not None else sample_initial_state(self.np_random, cfg, self.options)
        self.core.reset(0, x0, xhat0)
        if self._links is not None:
            self._links.reset(self.np_random)
        self._done = False
        self.topology_history = []
        c = self.core
        top, rho = c.topology.item(0), c.rho.item(0)
        cert = None
        if self.options.info_certificate:
            cert = (self.certificate_bounds(), True)
        info = step_info(self._labels, top, rho, certificate=cert)
        return self._obs(), info

    def step(self, action: Any):
        if self._done:
            raise NeedsResetError("step() called after the episode ended; call reset() first")
        # the common case first: a certified topology as a (numpy) integer of the discrete format
        mask = self._certified_action.get(action) if type(action) in _INT_TYPES else None
        requested = None
        if mask is None:
            mask = self.topology_of(action)
            mask, requested = (mask, None) if self._valid[mask] else self._applied(mask)
        c = self.core
        cert = None
        if self._info_certificate:
            r = self.certificate_bounds()
            cert = (r, bool(r[mask] <= r[c.topology[0]]))
        dist = None
        charged = None
        failed = 0
        if self._draws:
            dist, applied = draw_period(
                self.np_random, self.config, self.options, c.k.item(0), mask, self._links, self._within
            )
            if applied != mask:  # links were down: the requested ones are charged
                charged, failed, mask = mask, mask & ~applied, applied
        _, _, _, jx, je, comm, total, diverged, truncated, rho, k, outputs, _, _, _ = c.advance_one(
            mask, dist, charged=charged
        )
        obs = self._finish_obs(outputs, rho, k)
        self._done = diverged or truncated
        self.topology_history.append(mask)
        info = step_info(self._labels, mask, rho, (jx, je, comm, total), diverged, requested, cert, failed)
        return obs, -total / self._reward_scale, diverged, truncated, info

    def certificate_bounds(self) -> np.ndarray:
        """``r_Λ`` of every topology at the current decision (``inf`` for dropped ones)."""
        from .switching import SwitchingRule

        if self._rule is None:
            self._rule = SwitchingRule(self.gain_table, self.options.worst_case)
        c = self.core
        xi = c.xi[0]
        nx, nu = self.config.n_x, self.config.n_u
        return certificate_bounds(self._rule, self.n_topologies, c.xhat(0), xi[nx : nx + nu], float(c.rho[0]))

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from .render import render_platoon

        return render_platoon(self, self.render_mode)

    def close(self) -> None:
        from .render import close_figure

        close_figure(self)
