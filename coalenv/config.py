"""Validated, frozen configuration of a platoon and of the gain design.

`PlatoonConfig` fixes the plant, the cost, the communication graph and the
observer set-up (the model of the paper's section 6).  `DesignOptions` fixes how the LMIs are
solved.  Both are frozen dataclasses; every field is checked in
``__post_init__`` (by `coalenv.validate`) and a bad value raises `ConfigError`
(a ``ValueError``; `ConfigTypeError` for a value of the wrong kind) naming the
field and its valid range.  ``from_dict`` rejects unknown keys with the list
of valid ones.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import validate as v
from .errors import ConfigError, ConfigTypeError, UnknownKeyError
from .validate import CONFIG_SUFFIXES, read_mapping  # noqa: F401  (re-exported: coalenv.config.read_mapping)

#: The paper's initial condition (section 6), car by car: [Δd_i, Δv_i, a_i].
PAPER_X0: tuple[tuple[float, float, float], ...] = (
    (5.0, 4.5, 2.5),
    (-3.5, -4.0, -4.5),
    (2.0, 2.5, 3.0),
    (-2.5, -3.0, -2.0),
)
#: The paper's initial estimation error on every acceleration a_i [m/s^2].
PAPER_ACCEL_ERROR = 10.0


def check_keys(cls: type, data: Mapping[str, Any], extra: Sequence[str] = ()) -> None:
    """Raise `UnknownKeyError` (a `TypeError`) naming every key of ``data`` that is not a field of ``cls``."""
    valid = [f.name for f in dataclasses.fields(cls)] + list(extra)
    unknown = sorted(set(data) - set(valid), key=str)
    if unknown:
        said = "; ".join(f"unexpected keyword argument {k!r}" for k in unknown)
        raise UnknownKeyError(f"{cls.__name__}: unknown key(s) {unknown}; valid keys are {valid} ({said})")


def chain_links(n_cars: int) -> tuple[tuple[int, int], ...]:
    """The paper's chain graph: links {1,2}, {2,3}, ..., {N-1,N} (cars 1-based)."""
    return tuple((i, i + 1) for i in range(1, n_cars))


@dataclass(frozen=True)
class PlatoonConfig:
    """A platoon of N cars following a leader, and how its cars may talk.

    Cars are numbered 1..N; car 0 is the leader with ``a_0 = u_0 = 0``.
    Every field is validated; tuples may be given as any sequence.
    """

    n_cars: int = 4
    """Number of follower cars N (>= 1)."""
    tau: float | tuple[float, ...] = 0.1
    """Engine time constant [s], one per car (a scalar is broadcast)."""
    headway: float = 0.7
    """Time headway h [s] of the spacing policy d_r = r + h v."""
    ts: float = 0.01
    """Sampling time Ts [s] of the exact zero-order-hold discretisation."""
    links: tuple[tuple[int, int], ...] | None = None
    """Communication links as pairs of 1-based car numbers; None = the chain."""
    q_x: float = 1.0
    """State weight: Q_x = q_x I."""
    r: float = 0.1
    """Input weight: R = r I."""
    q_e: float = 0.1
    """Estimation-error weight: Q_e = q_e I."""
    link_cost: float = 2.4
    """Cost c per enabled link per plant step."""
    kappa_steps: int = 100
    """κ in plant steps: the switching rule adds κ c |Λ|."""
    period_steps: int = 100
    """Switching period T in plant steps."""
    observer_p_block: tuple[tuple[float, float, float], ...] = (
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
    )
    """3x3 block of the common observer matrix 𝐏 = blkdiag(block, ..., block)."""
    omega_bound_state: tuple[float, float, float] = (10.0, 10.0, 15.0)
    """Half-widths of the box V_o on each car's [Δd, Δv, a] (m, m/s, m/s^2).

    Only ``a`` enters ``E ω`` (no car's dynamics depend on another car's Δd or
    Δv); 15 m/s² encloses the paper's runs (peak |a| 12.8, decentralized).
    """
    omega_bound_input: float = 70.0
    """Half-width of the box V_o on each input u_i [m/s^2] (peak |u| 62.1 in the paper's runs)."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        n = v.integer("n_cars", self.n_cars, 1, v.MAX_CARS)
        set_(self, "n_cars", n)
        tau = self.tau
        if isinstance(tau, np.ndarray) and tau.ndim == 0:
            tau = tau.item()
        if v.is_real(tau):
            taus = (tau,) * n
        else:
            if isinstance(tau, (str, bytes)) or v.is_bool(tau) or not hasattr(tau, "__iter__"):
                raise ConfigTypeError(f"tau: expected a number or {n} numbers (one per car) but found {v.shown(tau)}")
            taus = tuple(tau)  # type: ignore[arg-type]
            if len(taus) != n:
                raise ConfigError(f"tau: expected a scalar or {n} values (one per car) but found {len(taus)}")
        set_(self, "tau", tuple(v.positive(f"tau[{i}]", t) for i, t in enumerate(taus)))
        set_(self, "headway", v.nonneg("headway", self.headway))
        set_(self, "ts", v.positive("ts", self.ts))
        for name in ("q_x", "r", "q_e"):
            set_(self, name, v.positive(name, getattr(self, name)))
        set_(self, "link_cost", v.nonneg("link_cost", self.link_cost))
        set_(self, "kappa_steps", v.integer("kappa_steps", self.kappa_steps, 0, v.MAX_KAPPA_STEPS))
        set_(self, "period_steps", v.integer("period_steps", self.period_steps, 1, v.MAX_PERIOD_STEPS))
        set_(self, "links", _validate_links(self.links, n))
        rows = v.items("observer_p_block", self.observer_p_block, 3, "rows")
        blk = tuple(
            tuple(
                v.real(f"observer_p_block[{i}][{j}]", x, -v.HUGE, v.HUGE)
                for j, x in enumerate(v.items(f"observer_p_block[{i}]", row, 3, "numbers"))
            )
            for i, row in enumerate(rows)
        )
        b = np.array(blk)
        if not np.array_equal(b, b.T):
            raise ConfigError("observer_p_block: expected a finite symmetric 3x3 matrix")
        if np.linalg.eigvalsh(b).min() <= 0:
            raise ConfigError("observer_p_block: expected a positive definite matrix")
        set_(self, "observer_p_block", blk)
        osb = v.items("omega_bound_state", self.omega_bound_state, 3, "values for [Δd, Δv, a]")
        set_(
            self,
            "omega_bound_state",
            tuple(v.positive(f"omega_bound_state[{i}]", x) for i, x in enumerate(osb)),
        )
        set_(self, "omega_bound_input", v.positive("omega_bound_input", self.omega_bound_input))

    # ------------------------------------------------------------------ sizes
    @property
    def n_x(self) -> int:
        return 3 * self.n_cars

    @property
    def n_u(self) -> int:
        return self.n_cars

    @property
    def n_y(self) -> int:
        return 2 * self.n_cars

    @property
    def n_links(self) -> int:
        assert self.links is not None
        return len(self.links)

    # ---------------------------------------------------------- constructors
    @classmethod
    def paper(cls) -> PlatoonConfig:
        """The paper's setup: N = 4, τ = 0.1 s, h = 0.7, Ts = 0.01 s, chain links."""
        return cls()

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PlatoonConfig:
        """A config from a mapping of its fields (lists for tuples); unknown keys are refused."""
        d = v.mapping(cls.__name__, data, none_ok=False)
        check_keys(cls, d)
        return cls(**d)

    @classmethod
    def from_file(cls, path: str | Path) -> PlatoonConfig:
        """Read a config from a ``.json``, ``.yml`` or ``.yaml`` file."""
        return cls.from_dict(read_mapping(path, "PlatoonConfig"))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["tau"] = list(self.tau)  # type: ignore[arg-type]
        d["links"] = [list(p) for p in self.links]  # type: ignore[union-attr]
        d["observer_p_block"] = [list(r) for r in self.observer_p_block]
        d["omega_bound_state"] = list(self.omega_bound_state)
        return d

    def replace(self, **changes: Any) -> PlatoonConfig:
        return dataclasses.replace(self, **changes)


def _validate_links(links: Sequence[Sequence[int]] | None, n: int) -> tuple[tuple[int, int], ...]:
    if links is None:
        if n - 1 > v.MAX_LINKS:
            raise ConfigError(
                f"links: the chain of {n} cars has {n - 1} links, more than the {v.MAX_LINKS} coalenv accepts "
                f"(2^{v.MAX_LINKS} topologies); give fewer links"
            )
        return chain_links(n)
    out: list[tuple[int, int]] = []
    seen: set[frozenset[int]] = set()
    for k, pair in enumerate(v.items("links", links, None, "car pairs")):
        p = v.items(f"links[{k}]", pair, None, "car numbers")
        if len(p) != 2:
            raise ConfigError(f"links[{k}]: expected a pair of car numbers but found {v.shown(pair)}")
        i, j = (v.integer(f"links[{k}]", c, 1) for c in p)
        for c in (i, j):
            if c > n:
                raise ConfigError(f"links[{k}]: car {c} does not exist; cars are numbered 1..{n}")
        if i == j:
            raise ConfigError(f"links[{k}]: a link from car {i} to itself is not allowed")
        key = frozenset((i, j))
        if key in seen:
            raise ConfigError(f"links[{k}]: duplicate link {{{i}, {j}}}")
        seen.add(key)
        out.append((min(i, j), max(i, j)))  # a link is undirected: {2, 1} is stored as (1, 2)
    if len(out) > v.MAX_LINKS:
        raise ConfigError(
            f"links: expected at most {v.MAX_LINKS} links (2^{v.MAX_LINKS} topologies) but found {len(out)}"
        )
    return tuple(out)


OBSERVER_METHODS = ("split", "joint")
ANALYSIS_METHODS = ("auto", "sdp", "lyapunov")
#: Most Clarabel iterations per solve and most design worker processes.
MAX_SOLVER_ITERATIONS = 100_000
MAX_PROCESSES = 1024


@dataclass(frozen=True)
class DesignOptions:
    """How the three LMI problems of every topology are solved and checked."""

    scale: float = 1000.0
    """Design with Q/scale and multiply the certificates back (docs/choices.md, "Solver and scaling")."""
    epsilon: float = 0.01
    """Weight ε of β in the observer objective σ + ε β."""
    analysis_margin: float = 1e-3
    """Strictness of 𝔸ᵀP𝔸 - P ⪯ -(1 + margin) Q_Λ (relative to Q_Λ)."""
    controller_margin: float = 1e-4
    """Strictness of the controller LMI (absolute, in the scaled units of the solve)."""
    observer_margin: float = 1e-9
    """Strictness of the observer LMI (absolute, 𝐏 units)."""
    tol: float = 1e-9
    """Clarabel gap and feasibility tolerances."""
    max_iter: int = 200
    observer: str = "split"
    """Theorem 2 as ``"split"``: one LMI per independent block, exact and fast
    (`coalenv.design.observer_blocks`); or ``"joint"``: the paper's LMI at
    every vertex of V_o, ``2^(m-1)`` of them (N = 8 decentralized: 8192)."""
    analysis: str = "auto"
    """Analysis LMI: ``"sdp"`` always; ``"auto"`` = the exact discrete-Lyapunov
    solution where ``P_Λ`` has no structure (one coalition), the SDP elsewhere;
    ``"lyapunov"`` = the Lyapunov solution for every topology (``P`` not in
    ``M_Λ``: a tighter bound, without the paper's structure)."""
    processes: int = 2
    """Worker processes for the design (1 = in this process)."""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "scale", v.positive("scale", self.scale))
        set_(self, "epsilon", v.nonneg("epsilon", self.epsilon))
        for name in ("analysis_margin", "controller_margin", "observer_margin", "tol"):
            set_(self, name, v.positive(name, getattr(self, name)))
        set_(self, "max_iter", v.integer("max_iter", self.max_iter, 1, MAX_SOLVER_ITERATIONS))
        set_(self, "processes", v.integer("processes", self.processes, 1, MAX_PROCESSES))
        for name, valid in (("observer", OBSERVER_METHODS), ("analysis", ANALYSIS_METHODS)):
            set_(self, name, v.choice(name, getattr(self, name), valid))

    def solver_dict(self) -> dict[str, Any]:
        """The options that change the designed numbers (not ``processes``)."""
        d = dataclasses.asdict(self)
        d.pop("processes")
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DesignOptions:
        d = v.mapping(cls.__name__, data, none_ok=False)
        check_keys(cls, d)
        return cls(**d)


#: Version of the design algorithm; bump when the LMIs or their post-processing change.
DESIGN_VERSION = 2


#: The config fields that change the designed gains (costs c, κ and T do not).
DESIGN_FIELDS = (
    "n_cars",
    "tau",
    "headway",
    "ts",
    "links",
    "q_x",
    "r",
    "q_e",
    "observer_p_block",
    "omega_bound_input",
)
