"""What an episode of the platoon envs is made of, shared by every env.

`EnvOptions` (horizon, reward scale, initial distribution, disturbances,
divergence, info), the initial-state distribution, the per-period
disturbance draws, the reset options, the observation bounds and the info
dict. The envs (`coalenv.env`, `coalenv.vector_env`, `coalenv.parallel`)
map these onto their own APIs; the simulation itself is `coalenv.core`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from gymnasium import spaces

from . import validate as v
from .config import PAPER_ACCEL_ERROR, PAPER_X0, PlatoonConfig, check_keys
from .core import Disturbance, PlatoonCore
from .errors import ConfigError, ConfigTypeError, UnknownKeyError
from .gains import GainTable
from .links import LinkChannel, certified_within, check_link_model, check_no_links_certified
from .observation import RHO_SCALE, U_SCALE, X_SCALE, ObservationLayout

LEADER_PROFILES = ("none", "brake", "sine", "random")
ACTION_FORMATS = ("discrete", "multibinary")
OBSERVE = ("estimate", "true")
INITIAL = ("random", "paper")

#: Keys of ``reset(options=...)``.
RESET_KEYS = ("initial_state", "initial_estimate")
#: Largest ``diverge_penalty`` (see `coalenv.validate.MAX_DIVERGE_BOUND`).
MAX_DIVERGE_PENALTY = 1e100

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
    link_loss: float = 0.0
    """Probability that a requested link is down in a period (`coalenv.links`): the topology
    applied is the certified one within the links that are up; the link cost is charged for
    the links requested. 0: reliable links."""
    link_burst: float = 1.0
    """Mean outage length of a link [periods]: 1 = independent failures every period; > 1 = a
    Gilbert–Elliott chain per link with the same long-run loss rate ``link_loss``."""

    def __post_init__(self) -> None:
        from .switching import WORST_CASE_METHODS

        set_ = object.__setattr__
        for name, valid in (
            ("action_format", ACTION_FORMATS),
            ("observe", OBSERVE),
            ("initial", INITIAL),
            ("leader", LEADER_PROFILES),
            ("integrator", ("auto", "steps")),
            ("worst_case", WORST_CASE_METHODS),
            ("uncertified_action", ("error", "keep")),
        ):
            set_(self, name, v.choice(name, getattr(self, name), valid))
        for name, high in (
            ("horizon_s", v.HUGE),
            ("reward_scale", v.HUGE),
            ("leader_period_s", v.HUGE),
            ("diverge_bound", v.MAX_DIVERGE_BOUND),
            ("diverge_penalty", MAX_DIVERGE_PENALTY),
        ):
            set_(self, name, v.positive(name, getattr(self, name), high, noun="finite value"))
        for name in ("init_scale", "accel_error", "leader_amplitude", "process_noise", "measurement_noise"):
            set_(self, name, v.nonneg(name, getattr(self, name), noun="finite value"))
        set_(self, "info_certificate", v.flag("info_certificate", self.info_certificate))

        set_(self, "link_loss", v.real("link_loss", self.link_loss, 0.0, 1.0, noun="probability"))
        set_(self, "link_burst", v.real("link_burst", self.link_burst, 1.0, v.HUGE, noun="mean outage length"))
        check_link_model(self.link_loss, self.link_burst)

    @property
    def disturbed(self) -> bool:
        return self.leader != "none" or self.process_noise > 0 or self.measurement_noise > 0


def make_options(options: EnvOptions | dict | None, kwargs: dict) -> EnvOptions:
    """The env's `EnvOptions` from ``options`` (an `EnvOptions`, a mapping of its fields or None)
    updated by the keyword arguments; unknown keys and bad values are refused by name."""
    if not isinstance(options, EnvOptions):
        if options is not None and not isinstance(options, Mapping):
            raise ConfigTypeError(
                f"options: expected an EnvOptions or a mapping of its fields but found {v.shown(options)}"
            )
        check_keys(EnvOptions, options or {})
    base = options if isinstance(options, EnvOptions) else EnvOptions(**(options or {}))
    if kwargs:
        check_keys(EnvOptions, kwargs)
        import dataclasses

        base = dataclasses.replace(base, **kwargs)
    return base


def draw_initial_uniforms(rng: np.random.Generator, config: PlatoonConfig, out: np.ndarray | None = None) -> np.ndarray:
    """The one draw behind a random initial state: ``4N`` uniforms on [0, 1) (into ``out``, shape ``(4N,)``,
    when given: the same numbers)."""
    if out is None:
        return rng.random(4 * config.n_cars)
    return rng.random(out=out)


@functools.lru_cache(maxsize=64)
def _half_widths(n_cars: int, init_scale: float) -> np.ndarray:
    """The half widths of the initial box of every variable of ``x`` (read-only)."""
    hw = np.tile(INIT_HALF_WIDTHS, n_cars) * init_scale
    hw.flags.writeable = False
    return hw


def initial_from_uniforms(u: np.ndarray, config: PlatoonConfig, opts: EnvOptions) -> tuple[np.ndarray, np.ndarray]:
    """``(x0, xhat0)`` from uniforms ``(..., 4N)``: x0 uniform in the box, ±accel_error on every a_i."""
    n = config.n_cars
    x0 = (2.0 * u[..., : 3 * n] - 1.0) * _half_widths(n, opts.init_scale)
    xhat0 = x0.copy()
    ae = opts.accel_error
    xhat0[..., 2::3] += np.where(u[..., 3 * n :] < 0.5, -ae, ae)
    return x0, xhat0


def sample_initial_state(
    rng: np.random.Generator, config: PlatoonConfig, opts: EnvOptions
) -> tuple[np.ndarray, np.ndarray]:
    """``(x0, xhat0)`` from the env's distribution (the one function all envs use)."""
    if opts.initial == "paper":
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
    options = v.mapping("reset options", options)
    unknown = v.unknown_keys(options, RESET_KEYS)
    if unknown:
        raise UnknownKeyError(f"reset options: unknown key(s) {unknown}; valid: {list(RESET_KEYS)}")
    if "initial_state" not in options:
        raise ConfigError("reset options: 'initial_estimate' needs 'initial_state' too")
    x0 = v.real_array("initial_state", options["initial_state"], (config.n_x,))
    xhat0 = (
        v.real_array("initial_estimate", options["initial_estimate"], (config.n_x,))
        if "initial_estimate" in options
        else x0.copy()
    )
    return x0, xhat0


def observation_box(
    layout: ObservationLayout, pbold: np.ndarray, opts: EnvOptions, time_high: float = 1.0
) -> spaces.Box:
    """Finite bounds that hold while ‖[x; u; e]‖ ≤ diverge_bound (every non-diverged step).

    |x̂_j| ≤ |x_j| + |e_j| ≤ 2 B, |u_j| ≤ B, and ρ never exceeds
    max(ρ(0), σ/(1-β)) ≤ λ_max(𝐏) B² + 1 for the designed (β, σ).
    """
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


def paper_initial_condition(config: PlatoonConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(x0, xhat0)``: the paper's state and the 10 m/s² error on every ``a_i``."""
    config = config or PlatoonConfig.paper()
    if config.n_cars != 4:
        raise ConfigError(f"n_cars: the paper's initial condition is for N = 4 but found N = {config.n_cars}")
    x0 = np.array(PAPER_X0, dtype=float).reshape(-1)
    e0 = np.zeros(12)
    e0[2::3] = PAPER_ACCEL_ERROR
    return x0, x0 + e0


def horizon_steps_of(config: PlatoonConfig, opts: EnvOptions) -> int:
    """The episode's horizon in plant steps (it ends at the first decision at or after it)."""
    steps = opts.horizon_s / config.ts
    if not steps <= v.MAX_HORIZON_STEPS:
        raise ConfigError(
            f"horizon_s: expected at most {v.MAX_HORIZON_STEPS:.0e} plant steps of ts = {config.ts:g} s "
            f"({v.MAX_HORIZON_STEPS * config.ts:g} s) but found {opts.horizon_s!r}"
        )
    return int(math.ceil(round(steps, 9)))


def make_core(
    table: GainTable,
    opts: EnvOptions,
    num_rows: int = 1,
    readout: np.ndarray | None = None,
    readout_bias: np.ndarray | None = None,
) -> PlatoonCore:
    """The simulation core of an env with these options."""
    return PlatoonCore(
        table,
        num_rows,
        horizon_steps=horizon_steps_of(table.config, opts),
        diverge_bound=opts.diverge_bound,
        diverge_penalty=opts.diverge_penalty,
        integrator=opts.integrator,
        readout=readout,
        readout_bias=readout_bias,
    )


def link_channel(opts: EnvOptions, valid: np.ndarray, n_links: int) -> tuple[LinkChannel | None, list[int]]:
    """An env's `LinkChannel` (None for reliable links) and, per link bitmask, the certified
    topology applied when only those links are up (`coalenv.links.certified_within`)."""
    if opts.link_loss <= 0:
        return None, []
    within = certified_within(valid)
    check_no_links_certified(within[0] >= 0, f"link_loss: links can fail ({opts.link_loss:g})")
    return LinkChannel(opts.link_loss, opts.link_burst, n_links), within.tolist()


def draw_period(
    rng: np.random.Generator,
    config: PlatoonConfig,
    opts: EnvOptions,
    k: int,
    mask: int,
    links: LinkChannel | None,
    within: list[int],
) -> tuple[Disturbance | None, int]:
    """One env's draws for the period starting at plant step ``k``, in their one order: the
    disturbance (None when undisturbed), then the links; returns it and the topology applied
    for the requested ``mask`` (the certified one within its links that are up)."""
    dist = disturbance_for([rng], config, opts, [k]) if opts.disturbed else None
    return dist, (mask if links is None else within[mask & links.draw(rng)])


def disturbance_for(rngs: list[np.random.Generator], config: PlatoonConfig, opts: EnvOptions, ks) -> Disturbance:
    """One period's `Disturbance` for several platoons, each drawn from its own generator."""
    draws = [draw_disturbance(rng, config, opts, int(k)) for rng, k in zip(rngs, ks)]
    a0 = np.stack([d[0] for d in draws])
    w = np.stack([d[1] for d in draws]) if opts.process_noise > 0 else None
    v = np.stack([d[2] for d in draws]) if opts.measurement_noise > 0 else None
    return Disturbance(a0, w, v)


#: Keys of every step's and reset's info dict (`step_info`); see the README's "Infos" table.
INFO_KEYS = (
    "cost_J_x",
    "cost_J_e",
    "cost_comm",
    "cost_total",
    "topology",
    "coalition",
    "rho",
    "diverged",
    "action_replaced",
    "requested_topology",
    "links_failed",
)
#: Added with ``info_certificate=True``.
CERTIFICATE_INFO_KEYS = ("r", "keeps_certificate")


def step_info(
    labels: np.ndarray,
    topology: int,
    rho: float,
    costs: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
    diverged: bool = False,
    requested: int | None = None,
    certificate: tuple[np.ndarray, bool] | None = None,
    links_failed: int = 0,
) -> dict[str, Any]:
    """The flat info dict of one step (or of a reset, with zero costs): numbers and fixed-shape arrays.

    ``labels`` are the coalition labels of every topology (`EnvModel.labels`, or a list of its rows);
    ``costs`` is ``(J_x, J_e, comm, total)`` of the step, unscaled; ``requested`` the
    topology asked for when the uncertified-action rule replaced it; ``links_failed`` the
    links asked for but not applied (down, or dropped to keep the topology certified).
    """
    info = {
        "cost_J_x": costs[0],
        "cost_J_e": costs[1],
        "cost_comm": costs[2],
        "cost_total": costs[3],
        "topology": topology,
        "coalition": labels[topology].copy(),
        "rho": rho,
        "diverged": diverged,
        "action_replaced": requested is not None,
        "requested_topology": (topology | links_failed) if requested is None else requested,
        "links_failed": links_failed,
    }
    if certificate is not None:
        info["r"], info["keeps_certificate"] = certificate
    return info


def certificate_bounds(rule, n_topologies: int, xhat: np.ndarray, u: np.ndarray, rho: float) -> np.ndarray:
    """``r_Λ`` of every topology (``inf`` for dropped ones) from what the agents know."""
    r = np.full(n_topologies, np.inf)
    r[rule.masks] = rule.costs(xhat, u, rho)
    return r


class EpisodeRealization(NamedTuple):
    """What the single env draws for one seeded episode: its initial condition, its disturbance and its links."""

    x0: np.ndarray
    """True initial state, ``(3N,)``."""
    xhat0: np.ndarray
    """Initial estimate, ``(3N,)``."""
    disturbance: Disturbance | None
    """The whole horizon's leader input ``(S,)``, process noise ``(S, 3N)`` and measurement noise
    ``(S, 2N)`` (None when off), ``S`` = periods x ``T``; None for an undisturbed episode."""
    links_up: tuple[int, ...] | None = None
    """Bitmask of the links that are up in every period (`coalenv.links.LinkChannel.draw`); the
    topology applied in period ``j`` for a request ``m`` is ``certified_within(valid)[m & links_up[j]]``.
    None for reliable links (``link_loss = 0``: every link is up and nothing is drawn)."""


def episode_realization(
    config: PlatoonConfig, options: EnvOptions | dict | None, seed: int, reset_options: dict | None = None
) -> EpisodeRealization:
    """The initial condition, disturbance and link failures that ``env.reset(seed=seed, options=reset_options)``
    and the env's steps draw.

    Reproduces the draws of ``gym.make("coalenv/Platoon-v0", config=config, options=options)``
    (and of ``coalenv/PlatoonShielded-v0``, which wraps it): the env's generator is seeded by
    ``seed``, the initial state is drawn from it unless ``reset_options`` set it, a bursty link
    channel draws its links' states (`coalenv.links.LinkChannel.reset`), then every period draws
    its disturbance and then which links are up (`draw_period`, the env's own function), in order.
    The draws do not depend on the actions, so one realization serves every schedule; the periods
    are those up to the horizon (an episode that diverges stops using them early).
    """
    from gymnasium.utils import seeding

    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: expected an integer >= 0 but found {seed!r}")
    opts = make_options(options, {})
    rng, _ = seeding.np_random(int(seed))
    given = check_reset_options(reset_options, config)
    x0, xhat0 = given if given is not None else sample_initial_state(rng, config, opts)
    x0, xhat0 = np.array(x0, dtype=float), np.array(xhat0, dtype=float)
    links = LinkChannel(opts.link_loss, opts.link_burst, config.n_links) if opts.link_loss > 0 else None
    if not opts.disturbed and links is None:
        return EpisodeRealization(x0, xhat0, None, None)
    if links is not None:
        links.reset(rng)
    T = config.period_steps
    periods = int(math.ceil(horizon_steps_of(config, opts) / T))
    every = (1 << config.n_links) - 1
    identity = list(range(every + 1))  # the mask applied is then the links up
    draws, up = [], []
    for j in range(periods):
        dist, applied = draw_period(rng, config, opts, j * T, every, links, identity)
        draws.append(dist)
        up.append(applied)
    links_up = tuple(up) if links is not None else None
    if not opts.disturbed:
        return EpisodeRealization(x0, xhat0, None, links_up)
    a0 = np.concatenate([d.leader[0] for d in draws])
    w = np.concatenate([d.process[0] for d in draws]) if opts.process_noise > 0 else None
    v = np.concatenate([d.measurement[0] for d in draws]) if opts.measurement_noise > 0 else None
    return EpisodeRealization(x0, xhat0, Disturbance(a0, w, v), links_up)
