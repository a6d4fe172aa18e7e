"""``coalenv/Platoon-v0``: one agent picks the communication topology every period."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .config import ConfigError, PlatoonConfig, _check_keys
from .gains import GainTable, design_gains
from .model import observer_matrix
from .observation import ObservationLayout
from .simulation import EnvModel

LEADER_PROFILES = ("none", "brake", "sine", "random")
ACTION_FORMATS = ("discrete", "multibinary")
OBSERVE = ("estimate", "true")
INITIAL = ("random", "paper")

#: Per-car half-widths of the default initial box: the largest |x| of the paper's cars.
INIT_HALF_WIDTHS = (5.0, 4.5, 4.5)


@dataclass(frozen=True)
class EnvOptions:
    """Options of the platoon envs (everything but the plant, which is `PlatoonConfig`)."""

    horizon_s: float = 20.0
    """Episode length [s]; truncated at the first decision at or after it."""
    action_format: str = "discrete"
    """``"discrete"``: Discrete(2^L) link bitmask; ``"multibinary"``: one bit per link."""
    observe: str = "estimate"
    """``"estimate"``: what the agents know; ``"true"``: also the true state (privileged)."""
    reward_scale: float = 1000.0
    """reward = -(Σ ℓ + c |Λ| over the period) / reward_scale."""
    initial: str = "random"
    """``"random"``: uniform box, ±accel_error on every a_i; ``"paper"``: the paper's run."""
    init_scale: float = 1.0
    """Scale of the initial box (half-widths 5 m, 4.5 m/s, 4.5 m/s² per car at 1.0)."""
    accel_error: float = 10.0
    """Initial estimation error on every a_i [m/s²], random sign (``initial="random"``)."""
    leader: str = "none"
    """Leader acceleration a_0(t): none, brake (and recover), sine, random (per period)."""
    leader_amplitude: float = 2.0
    """a_0 amplitude [m/s²]: braking level, sine amplitude, or random range ±."""
    leader_period_s: float = 8.0
    """Sine period [s]; for brake: braking lasts period/4 from t = period/4, recovery as long at half."""
    process_noise: float = 0.0
    """Std of Gaussian noise added to every state each plant step."""
    measurement_noise: float = 0.0
    """Std of Gaussian noise on every measured output each plant step."""
    integrator: str = "auto"
    """``"auto"``: closed-form jump when undisturbed; ``"steps"``: always step by step."""
    diverge_bound: float = 1e4
    """An episode ends (diverged) when ‖ξ‖₂ = ‖[x; u; e]‖₂ exceeds this or is not finite."""
    diverge_penalty: float = 1e9
    """Cost charged (before scaling) on the step that diverges."""
    info_certificate: bool = False
    """Add r_Λ of every topology and whether the choice keeps the certificate to info."""
    uncertified_action: str = "error"
    """An action for a topology the design dropped: ``"error"`` (default) raises with the
    reason; ``"keep"`` applies the current topology instead and says so in
    ``info["action_replaced"]`` and ``info["requested_topology"]`` (for learners whose
    ``Discrete(2^L)`` space includes dropped topologies)."""
    worst_case: str = "auto"
    """How ``r_Λ`` (info, the shield) takes the worst case: ``"box"`` (the paper's, N <= 6),
    ``"ellipsoid"`` (exact and tighter) or ``"auto"`` (box up to N = 6)."""

    def __post_init__(self) -> None:
        def choice(name: str, valid: tuple[str, ...]) -> None:
            if getattr(self, name) not in valid:
                raise ConfigError(f"{name}: expected one of {valid} but found {getattr(self, name)!r}")

        choice("action_format", ACTION_FORMATS)
        choice("observe", OBSERVE)
        choice("initial", INITIAL)
        choice("leader", LEADER_PROFILES)
        choice("integrator", ("auto", "steps"))
        from .switching import WORST_CASE_METHODS

        choice("worst_case", WORST_CASE_METHODS)
        choice("uncertified_action", ("error", "keep"))
        for name in ("horizon_s", "reward_scale", "leader_period_s", "diverge_bound", "diverge_penalty"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name}: expected a finite value > 0 but found {v!r}")
        for name in ("init_scale", "accel_error", "leader_amplitude", "process_noise", "measurement_noise"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name}: expected a finite value >= 0 but found {v!r}")

    @property
    def disturbed(self) -> bool:
        return self.leader != "none" or self.process_noise > 0 or self.measurement_noise > 0


def make_options(options: EnvOptions | dict | None, kwargs: dict) -> EnvOptions:
    if not isinstance(options, EnvOptions):
        _check_keys(EnvOptions, options or {})
    base = options if isinstance(options, EnvOptions) else EnvOptions(**(options or {}))
    if kwargs:
        _check_keys(EnvOptions, kwargs)
        import dataclasses

        base = dataclasses.replace(base, **kwargs)
    return base


def draw_initial_uniforms(rng: np.random.Generator, config: PlatoonConfig) -> np.ndarray:
    """The one draw behind a random initial state: ``4N`` uniforms on [0, 1)."""
    return rng.random(4 * config.n_cars)


def initial_from_uniforms(u: np.ndarray, config: PlatoonConfig, opts: EnvOptions) -> tuple[np.ndarray, np.ndarray]:
    """``(x0, xhat0)`` from uniforms ``(..., 4N)``: x0 uniform in the box, ±accel_error on every a_i."""
    n = config.n_cars
    hw = np.tile(INIT_HALF_WIDTHS, n) * opts.init_scale
    x0 = (2.0 * u[..., : 3 * n] - 1.0) * hw
    xhat0 = x0.copy()
    xhat0[..., 2::3] += opts.accel_error * np.where(u[..., 3 * n :] < 0.5, -1.0, 1.0)
    return x0, xhat0


def sample_initial_state(
    rng: np.random.Generator, config: PlatoonConfig, opts: EnvOptions
) -> tuple[np.ndarray, np.ndarray]:
    """``(x0, xhat0)`` from the env's distribution (the one function all envs use)."""
    if opts.initial == "paper":
        from .experiment import paper_initial_condition

        return paper_initial_condition(config)
    return initial_from_uniforms(draw_initial_uniforms(rng, config), config, opts)


def leader_profile(opts: EnvOptions, t: np.ndarray) -> np.ndarray:
    """Deterministic a_0(t) of the ``brake`` and ``sine`` profiles (0 for the others)."""
    amp, per = opts.leader_amplitude, opts.leader_period_s
    if opts.leader == "sine":
        return amp * np.sin(2 * np.pi * t / per)
    if opts.leader == "brake":
        q = per / 4
        return np.where((t >= q) & (t < 2 * q), -amp, np.where((t >= 2 * q) & (t < 3 * q), amp, 0.0))
    return np.zeros_like(t)


def draw_disturbance(
    rng: np.random.Generator, config: PlatoonConfig, opts: EnvOptions, k0: int
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Leader input ``(T,)``, process noise ``(T, nx)``, measurement noise ``(T, ny)`` of one period.

    Draws, in this order: the random leader level, the process noise, the
    measurement noise (each only when active), so single and vector envs agree.
    """
    T = config.period_steps
    if opts.leader == "random":
        a0 = np.full(T, rng.uniform(-opts.leader_amplitude, opts.leader_amplitude))
    else:
        a0 = leader_profile(opts, (k0 + np.arange(T)) * config.ts)
    w = rng.normal(0.0, opts.process_noise, size=(T, config.n_x)) if opts.process_noise > 0 else None
    v = rng.normal(0.0, opts.measurement_noise, size=(T, config.n_y)) if opts.measurement_noise > 0 else None
    return a0, w, v


def check_reset_options(options: dict | None, config: PlatoonConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """Validated ``(x0, xhat0)`` from ``reset(options=...)``, or None to sample."""
    if not options:
        return None
    unknown = sorted(set(options) - {"initial_state", "initial_estimate"})
    if unknown:
        raise ValueError(f"reset options: unknown key(s) {unknown}; valid: ['initial_state', 'initial_estimate']")
    if "initial_state" not in options:
        raise ValueError("reset options: 'initial_estimate' needs 'initial_state' too")
    out = []
    for key in ("initial_state", "initial_estimate"):
        if key not in options:
            out.append(out[0].copy())
            continue
        try:
            arr = np.array(options[key], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{key}: expected {config.n_x} numbers but found {options[key]!r}") from None
        if arr.shape != (config.n_x,):
            raise ValueError(f"{key}: expected shape ({config.n_x},) but found {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{key}: expected finite values but found {arr}")
        out.append(arr)
    return out[0], out[1]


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
    ``MultiBinary(L)``, one bit per link. A topology that the design dropped
    cannot be chosen (the step raises).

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
    ``ℓ = xᵀQ_x x + uᵀR u + eᵀQ_e e`` and ``e = x̂ - x``. ``info["cost"]`` has
    ``J_x``, ``J_e``, ``comm`` and ``total`` of the step, unscaled.
    ``info`` also has ``topology``, ``coalitions`` (tuples of 1-based cars),
    ``rho`` and ``diverged``; with ``info_certificate=True`` (about 0.1 ms a
    step), ``r`` (the LMI bound ``r_Λ`` of every topology at the decision,
    ``np.inf`` for dropped ones) and ``keeps_certificate`` (``r`` of the
    choice does not exceed ``r`` of the topology that was active).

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

    ## Version History

    * v0: initial version (coalenv 0.1).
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
        self.config = config or PlatoonConfig.paper()
        if not isinstance(self.config, PlatoonConfig):
            raise TypeError(f"config: expected a PlatoonConfig but found {type(self.config).__name__}")
        self.options = make_options(options, kwargs)
        from .switching import resolve_method

        resolve_method(self.options.worst_case, self.config.n_x)  # box beyond N = 6: an error that says why
        table = gain_table if gain_table is not None else design_gains(self.config)
        if gain_table is not None and gain_table.fingerprint != design_fingerprint(self.config, table):
            raise ValueError("gain_table: made for another config (fingerprints differ)")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: expected one of {self.metadata['render_modes']} but found {render_mode!r}")
        self.render_mode = render_mode
        self.gain_table = table
        self.model = EnvModel.for_table(table)
        cfg = self.config
        self.n_topologies = 1 << cfg.n_links
        self.horizon_steps = int(math.ceil(round(self.options.horizon_s / cfg.ts, 9)))
        self.n_decisions = int(math.ceil(self.horizon_steps / cfg.period_steps))
        self.observation_layout = ObservationLayout.for_config(
            cfg, self.horizon_steps, privileged=self.options.observe == "true"
        )
        self.action_format = self.options.action_format
        if self.action_format == "discrete":
            self.action_space = spaces.Discrete(self.n_topologies)
        else:
            self.action_space = spaces.MultiBinary(cfg.n_links)
        self._pbold = observer_matrix(cfg)
        last_k = self.n_decisions * cfg.period_steps
        self.observation_space = observation_box(
            self.observation_layout, self._pbold, self.options, last_k / self.horizon_steps
        )
        self._weights = 1 << np.arange(cfg.n_links)
        self._build_fast_paths()
        self._bound2 = self.options.diverge_bound**2
        self._info_certificate = self.options.info_certificate
        self._reward_scale = self.options.reward_scale
        self._period = cfg.period_steps
        self._discrete = self.action_format == "discrete"
        self._obs_replaced = False
        self._coal = self.model.coalitions
        self._rule = None
        self._xi = None
        self._done = True
        self._history: list[int] = []

    # ----------------------------------------------------------- helpers
    def _mask_of(self, action: Any, check: bool = True) -> int:
        if self.action_format == "discrete":
            if isinstance(action, (int, np.integer)) and not isinstance(action, bool):
                a = int(action)
            else:
                arr = np.asarray(action)
                if arr.shape != () or arr.dtype.kind not in "iu":
                    raise ValueError(f"action: expected an element of {self.action_space} but found {action!r}")
                a = int(arr)
            if not 0 <= a < self.n_topologies:
                raise ValueError(f"action: expected an element of {self.action_space} but found {action!r}")
        else:
            arr = np.asarray(action)
            if (
                arr.shape != (self.config.n_links,)
                or arr.dtype.kind not in "iub"
                or not np.all((arr == 0) | (arr == 1))
            ):
                raise ValueError(f"action: expected an element of {self.action_space} but found {action!r}")
            a = int(arr.astype(np.int64) @ self._weights)
        if check and not self._valid[a]:
            raise ValueError(
                f"action: topology {a} was dropped by the design ({self.gain_table.dropped.get(a, '?')}); "
                f"certified topologies: {self.gain_table.masks}; uncertified_action='keep' applies the "
                "current topology instead"
            )
        return a

    def _applied(self, mask: int) -> tuple[int, int | None]:
        """``(mask to apply, requested mask or None)``: a dropped topology raises, or with
        ``uncertified_action="keep"`` gives way to the current one."""
        if self._valid[mask]:
            return mask, None
        if self.options.uncertified_action != "keep":
            self._mask_of(mask)  # raises with the reason the topology was dropped
        return self._topology, mask

    def _build_fast_paths(self) -> None:
        """Precompute the linear part of the observation and the fused jump matrices."""
        from .observation import RHO_SCALE, U_SCALE, X_SCALE

        cfg = self.config
        nx, nu = cfg.n_x, cfg.n_u
        lay = self.observation_layout
        sl = lay.slices
        m_obs = np.zeros((2 * nx + nu, lay.size))
        for j in range(nx):  # x̂ = x + e
            m_obs[j, sl["xhat"].start + j] = X_SCALE
            m_obs[nx + nu + j, sl["xhat"].start + j] = X_SCALE
            if lay.privileged:
                m_obs[j, sl["x"].start + j] = X_SCALE
        for j in range(nu):
            m_obs[nx + j, sl["u"].start + j] = U_SCALE
        self._m_obs = m_obs
        base = np.zeros((self.n_topologies, lay.size))
        base[:, sl["topology"]] = self.model.bits
        self._obs_base = base
        self._i_rho = sl["rho"].start
        self._i_logrho = sl["log_rho"].start
        self._i_time = sl["time"].start
        self._rho_scale = RHO_SCALE
        m = self.model
        # ξ0 @ [Gx | Ge | ΦᵀΦ | Φᵀ | Φᵀ M_obs]: both costs' rows, ‖ξ_T‖²'s row, the next
        # state and the linear part of the next observation, in one product
        phi_phi = np.einsum("mij,mkj->mik", m.phi_t, m.phi_t)
        self._fused = np.concatenate([m.gram[:, 0], m.gram[:, 1], phi_phi, m.phi_t, m.phi_t @ m_obs], axis=2)
        self._nxi = m.n_xi
        self._fast = not (self.options.disturbed or self.options.integrator == "steps")

        self._bit_lists = [row.tolist() for row in self.model.bits]
        assert self._i_logrho == self._i_rho + 1 and self._i_time == self._i_rho + 2
        assert sl["topology"].start == self._i_rho + 3 and sl["topology"].stop == lay.size
        self._rho_a = m.rho_a.tolist()
        self._rho_b = m.rho_b.tolist()
        self._comm = m.link_cost_period.tolist()
        self._valid = m.valid.tolist()

    def replace_observation_map(self, maps: np.ndarray) -> None:
        """Make `_advance` return ``ξ_T @ maps[mask]`` instead of this env's observation.

        For wrappers whose observations are linear in the next state (the
        PettingZoo env): the map rides in the step's one matrix product.
        ``maps`` has shape ``(2^L, nξ, E)``.
        """
        n = self._nxi
        extra = np.einsum("mij,mjk->mik", self.model.phi_t, maps)
        self._fused = np.concatenate([self._fused[:, :, : 4 * n], extra], axis=2)
        self._obs_replaced = True

    def _obs(self) -> np.ndarray:
        obs = self._xi @ self._m_obs
        obs += self._obs_base[self._topology]
        rho = self._rho
        obs[self._i_rho] = rho * self._rho_scale
        obs[self._i_logrho] = math.log(rho + 1e-12) / 16.0
        obs[self._i_time] = self._k / self.horizon_steps
        return obs

    @property
    def state(self) -> dict[str, Any]:
        """The true state ``x``, estimate ``x̂``, input ``u``, ``ρ``, topology and step (copies)."""
        nx, nu = self.config.n_x, self.config.n_u
        xi = self._xi
        return {
            "x": xi[:nx].copy(),
            "xhat": (xi[:nx] + xi[nx + nu :]).copy(),
            "u": xi[nx : nx + nu].copy(),
            "rho": self._rho,
            "topology": self._topology,
            "k": self._k,
        }

    # --------------------------------------------------------------- API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        cfg = self.config
        given = check_reset_options(options, cfg)
        x0, xhat0 = given if given is not None else sample_initial_state(self.np_random, cfg, self.options)
        e0 = xhat0 - x0
        self._xi = np.concatenate([x0, np.zeros(cfg.n_u), e0])
        if not float(self._xi @ self._xi) <= self.options.diverge_bound**2:
            raise ValueError(
                f"reset: the initial ‖[x; u; e]‖ = {float(np.sqrt(self._xi @ self._xi)):.4g} exceeds "
                f"diverge_bound = {self.options.diverge_bound:g}"
            )
        self._rho = float(e0 @ self._pbold @ e0)
        self._topology = self.n_topologies - 1
        self._k = 0
        self._done = False
        self._history = []
        return self._obs(), {"topology": self._topology, "rho": self._rho}

    def step(self, action: Any):
        if self._done:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        fast = self._discrete and type(action) is int and 0 <= action < self.n_topologies
        mask, requested = self._applied(action if fast else self._mask_of(action, check=False))
        obs, reward, diverged, truncated, info = self._advance(mask)
        if requested is not None:
            info["action_replaced"] = True
            info["requested_topology"] = requested
        if obs is None or self._obs_replaced:
            obs = self._obs()
        else:  # ρ, log ρ, time and the link bits are the contiguous tail
            rho = self._rho
            obs[self._i_rho :] = [
                rho * self._rho_scale,
                math.log(rho + 1e-12) / 16.0,
                self._k / self.horizon_steps,
                *self._bit_lists[mask],
            ]
        return obs, reward, diverged, truncated, info

    def _advance(self, mask: int):
        """Advance one period with a valid topology; the observation is left to the caller.

        Returns ``(obs_linear_part or None, reward, terminated, truncated, info)``.
        """
        cert = None
        if self._info_certificate:
            r = self.certificate_bounds()
            cert = (r, bool(r[mask] <= r[self._topology]))
        xi0 = self._xi
        if self._fast:
            n = self._nxi
            y = xi0 @ self._fused[mask]
            jx, je, norm2 = np.dot(y[: 3 * n].reshape(3, n), xi0).tolist()
            xi = y[3 * n : 4 * n]
            obs = y[4 * n :]
            rho = self._rho_a[mask] * self._rho + self._rho_b[mask]
        else:
            xi, jx, je, rho = self._period_steps(xi0, mask)
            norm2 = float(xi @ xi)
            obs = None
        comm = self._comm[mask]
        k = self._k + self._period
        self._k = k
        self._topology = mask
        self._history.append(mask)
        total = jx + je + comm
        # ‖ξ‖ beyond the bound, or not finite (NaN fails every comparison)
        diverged = not (norm2 <= self._bound2 and total < math.inf)
        if diverged:  # the penalty replaces the step's cost: J_x carries it, J_e and comm are 0
            total = self.options.diverge_penalty
            jx, je, comm = total, 0.0, 0.0
            xi = np.where(np.isfinite(xi), xi, 0.0)
            obs = None
        self._xi = xi
        self._rho = rho
        truncated = k >= self.horizon_steps and not diverged
        self._done = diverged or truncated
        info = {
            "cost": {"J_x": jx, "J_e": je, "comm": comm, "total": total},
            "topology": mask,
            "coalitions": self._coal[mask],
            "rho": rho,
            "diverged": diverged,
        }
        if cert is not None:
            info["r"], info["keeps_certificate"] = cert
        return obs, -total / self._reward_scale, diverged, truncated, info

    def _period_steps(self, xi0: np.ndarray, mask: int):
        """One period step by step with the disturbances drawn from ``np_random``."""
        m = self.model
        cfg = self.config
        a0, w, v = draw_disturbance(self.np_random, cfg, self.options, self._k)
        xi, acc = m.steps_weighted(xi0, mask, a0, w, v)
        nxu = cfg.n_x + cfg.n_u
        jx, je = float(acc[:nxu].sum()), float(acc[nxu:].sum())
        self._last_car_costs = np.bincount(m.owner, weights=acc, minlength=cfg.n_cars)
        rho = self._rho
        beta, sigma = float(m.beta[mask]), float(m.sigma[mask])
        for _ in range(cfg.period_steps):
            rho = beta * rho + sigma
        return xi, jx, je, rho

    def certificate_bounds(self) -> np.ndarray:
        """``r_Λ`` of every topology at the current decision (``inf`` for dropped ones)."""
        from .switching import SwitchingRule

        if self._rule is None:
            self._rule = SwitchingRule(self.gain_table, self.options.worst_case)
        st = self.state
        r = np.full(self.n_topologies, np.inf)
        r[self._rule.masks] = self._rule.costs(st["xhat"], st["u"], st["rho"])
        return r

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from .render import render_platoon

        return render_platoon(self, self.render_mode)

    def close(self) -> None:
        from .render import close_figure

        close_figure(self)


def observation_box(
    layout: ObservationLayout, pbold: np.ndarray, opts: EnvOptions, time_high: float = 1.0
) -> spaces.Box:
    """Finite bounds that hold while ‖[x; u; e]‖ ≤ diverge_bound (every non-diverged step).

    |x̂_j| ≤ |x_j| + |e_j| ≤ 2 B, |u_j| ≤ B, and ρ never exceeds
    max(ρ(0), σ/(1-β)) ≤ λ_max(𝐏) B² + 1 for the designed (β, σ).
    """
    from .observation import RHO_SCALE, U_SCALE, X_SCALE

    b = opts.diverge_bound
    sl = layout.slices
    rho_max = float(np.linalg.eigvalsh(pbold)[-1]) * b * b + 1.0
    low = np.zeros(layout.size)
    high = np.zeros(layout.size)
    for name, lim in (("xhat", 2 * b * X_SCALE), ("u", b * U_SCALE)):
        low[sl[name]], high[sl[name]] = -lim, lim
    low[sl["rho"]], high[sl["rho"]] = 0.0, rho_max * RHO_SCALE
    low[sl["log_rho"]], high[sl["log_rho"]] = math.log(1e-12) / 16.0, math.log(rho_max + 1e-12) / 16.0
    low[sl["topology"]], high[sl["topology"]] = 0.0, 1.0
    # the episode ends at the first decision at or after the horizon: k / horizon can pass 1
    low[sl["time"]], high[sl["time"]] = 0.0, max(1.0, time_high)
    if layout.privileged:
        low[sl["x"]], high[sl["x"]] = -b * X_SCALE, b * X_SCALE
    return spaces.Box(low, high, dtype=np.float64)


def design_fingerprint(config: PlatoonConfig, table: GainTable) -> str:
    from .config import fingerprint

    return fingerprint(config, table.options)
