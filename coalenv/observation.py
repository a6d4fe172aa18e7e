"""The observation every policy decides from: what the agents know at a decision.

After the network-wide share (Assumption 4) every agent knows the stacked
estimate ``x̂``, the inputs ``u``, the ellipsoid bound ``ρ`` on the
estimation error, the current topology and the time.  The flat float64
vector is laid out as

==============  ========  ==========================================
slice           length    content
==============  ========  ==========================================
``xhat``        3N        ``x̂ · 2^-2``
``u``           N         ``u · 2^-3``
``x`` (opt.)    3N        true state ``x · 2^-2`` (privileged, ablations)
``rho``         1         ``ρ · 2^-8``
``log_rho``     1         ``ln(ρ + 1e-12) / 16``
``time``        1         ``k / horizon_steps``
``topology``    L         link bits of the current topology (0/1)
==============  ========  ==========================================

The scales are powers of two, so `ObservationLayout.decode` returns
bit-for-bit the values that were encoded (and the integer step ``k``): a policy that decodes them
decides exactly as one handed the raw values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import PlatoonConfig
from .errors import ConfigError

X_SCALE = 2.0**-2
U_SCALE = 2.0**-3
RHO_SCALE = 2.0**-8


def consecutive_slices(fields: list[tuple[str, int]]) -> dict[str, slice]:
    """``{name: slice}`` of fields of the given lengths laid one after another from 0."""
    out = {}
    i = 0
    for name, k in fields:
        out[name] = slice(i, i + k)
        i += k
    return out


@dataclass(frozen=True)
class ObservationLayout:
    """Slices and scales of the flat observation vector."""

    n_cars: int
    n_links: int
    horizon_steps: int
    privileged: bool = False

    @classmethod
    def for_config(cls, config: PlatoonConfig, horizon_steps: int, privileged: bool = False):
        return cls(config.n_cars, config.n_links, int(horizon_steps), privileged)

    @property
    def slices(self) -> dict[str, slice]:
        nx, nu, nl = 3 * self.n_cars, self.n_cars, self.n_links
        fields = [("xhat", nx), ("u", nu)]
        if self.privileged:
            fields.append(("x", nx))
        fields += [("rho", 1), ("log_rho", 1), ("time", 1), ("topology", nl)]
        return consecutive_slices(fields)

    @property
    def size(self) -> int:
        return max(s.stop for s in self.slices.values())

    def encode(
        self,
        xhat: np.ndarray,
        u: np.ndarray,
        rho: float,
        topology: int,
        k: int,
        x: np.ndarray | None = None,
    ) -> np.ndarray:
        if not (np.isfinite(rho) and rho >= 0):
            raise ConfigError(f"rho: expected a finite value >= 0 but found {rho!r}")
        nx, nu = 3 * self.n_cars, self.n_cars
        for name, v, n in (("xhat", xhat, nx), ("u", u, nu)) + ((("x", x, nx),) if x is not None else ()):
            if np.shape(v) != (n,):
                raise ConfigError(f"{name}: expected shape ({n},) for N = {self.n_cars} but found {np.shape(v)}")
        s = self.slices
        obs = np.zeros(self.size)
        obs[s["xhat"]] = np.asarray(xhat) * X_SCALE
        obs[s["u"]] = np.asarray(u) * U_SCALE
        obs[s["rho"]] = rho * RHO_SCALE
        obs[s["log_rho"]] = np.log(rho + 1e-12) / 16.0
        obs[s["topology"]] = [(int(topology) >> b) & 1 for b in range(self.n_links)]
        obs[s["time"]] = k / self.horizon_steps
        if self.privileged:
            if x is None:
                raise ConfigError("a privileged layout needs the true state x")
            obs[s["x"]] = np.asarray(x) * X_SCALE
        return obs

    def decode(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Unscaled fields; works on one ``(size,)`` or a batch ``(n, size)``."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1] != self.size:
            raise ConfigError(f"observation: expected last dimension {self.size} but found shape {obs.shape}")
        s = self.slices
        bits = np.rint(obs[..., s["topology"]]).astype(np.int64)
        weights = 1 << np.arange(self.n_links, dtype=np.int64)
        extra = {"x": obs[..., s["x"]] / X_SCALE} if self.privileged else {}
        return extra | {
            "xhat": obs[..., s["xhat"]] / X_SCALE,
            "u": obs[..., s["u"]] / U_SCALE,
            "rho": obs[..., s["rho"].start] / RHO_SCALE,
            "topology": (bits * weights).sum(axis=-1),
            "k": np.rint(obs[..., s["time"].start] * self.horizon_steps).astype(np.int64),
        }


@dataclass(frozen=True)
class CarObservationLayout:
    """Slices of one car's observation in the PettingZoo env (`coalenv.parallel`).

    ``own`` and every car's block of ``coalition`` hold ``x̂_j · 2^-2`` (3
    entries) then ``u_j · 2^-3``; ``rho``, ``log_rho`` and ``time`` are
    scaled as in `ObservationLayout` and lie next to each other
    (``scalars``); ``members`` and ``id`` have one entry per car and
    ``links`` one per own link, padded to ``max_degree``.
    """

    n_cars: int
    max_degree: int

    @property
    def slices(self) -> dict[str, slice]:
        n = self.n_cars
        fields = [("own", 4), ("rho", 1), ("log_rho", 1), ("time", 1), ("coalition", 4 * n)]
        fields += [("members", n), ("id", n), ("links", self.max_degree)]
        return consecutive_slices(fields)

    @property
    def size(self) -> int:
        return self.slices["links"].stop

    @property
    def scalars(self) -> slice:
        """``rho``, ``log_rho`` and ``time`` together."""
        s = self.slices
        return slice(s["rho"].start, s["time"].stop)

    def car_block(self, j: int) -> slice:
        """``x̂_j, u_j`` of car ``j`` (0-based) in ``coalition``."""
        start = self.slices["coalition"].start + 4 * j
        return slice(start, start + 4)
