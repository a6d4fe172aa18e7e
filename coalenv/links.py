"""Unreliable communication: which of the requested links are up in a switching period.

Every env of coalenv draws its links through `LinkChannel`, from the env's
own random generator, once per switching period:

- ``loss = 0``: every link is always up and nothing is drawn (the env's random
  stream is the reliable env's);
- ``burst = 1``: each link is down with probability ``loss``, independently per
  link and period (one uniform per link and period);
- ``burst > 1``: a two-state Gilbert–Elliott chain per link, down in the bad
  state, with mean outage length ``burst`` periods and the same long-run loss
  rate ``loss`` (bad → good with probability ``1/burst``, good → bad with
  ``loss / (burst (1 - loss))``). The chains start from their stationary
  distribution at reset.

The topology applied in a period is `certified_within` the requested links
that are up; the link cost is charged for the links requested. What this does
to the certificate is in ``docs/choices.md`` ("Unreliable links").
"""

from __future__ import annotations

import numpy as np

from .errors import ConfigError


def check_link_model(loss: float, burst: float) -> None:
    """Raise a `ConfigError` naming the field unless ``(loss, burst)`` is a valid link model."""
    if not 0.0 <= loss <= 1.0:
        raise ConfigError(f"link_loss: expected a probability in [0, 1] but found {loss!r}")
    if not 1.0 <= burst < float("inf"):
        raise ConfigError(f"link_burst: expected a finite mean outage length >= 1 (periods) but found {burst!r}")
    if burst > 1.0 and loss > burst / (1.0 + burst):
        raise ConfigError(
            f"link_loss: a Gilbert–Elliott chain with mean outage link_burst = {burst:g} periods reaches a loss "
            f"rate of at most {burst / (1.0 + burst):.4g} but found link_loss = {loss!r}"
        )


class LinkChannel:
    """The links of one platoon: draws the bitmask of the links that are up in each period."""

    def __init__(self, loss: float, burst: float, n_links: int) -> None:
        check_link_model(loss, burst)
        self.loss = float(loss)
        self.burst = float(burst)
        self.n_links = int(n_links)
        self.bursty = self.burst > 1.0 and 0.0 < self.loss < 1.0
        self._to_good = 1.0 / self.burst
        self._to_bad = self.loss / (self.burst * (1.0 - self.loss)) if self.bursty else 0.0
        self._weights = 1 << np.arange(self.n_links)
        self._all = (1 << self.n_links) - 1
        self.bad = np.zeros(self.n_links, dtype=bool)
        """Gilbert–Elliott state of every link (True: in an outage)."""

    @property
    def active(self) -> bool:
        """Whether links can fail at all (``loss > 0``)."""
        return self.loss > 0.0

    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode: a bursty chain draws its links' states from the stationary distribution."""
        if self.bursty:
            self.bad = rng.random(self.n_links) < self.loss

    def draw(self, rng: np.random.Generator) -> int:
        """The bitmask of the links up in this period (every link when ``loss = 0``, without a draw)."""
        if not self.active:
            return self._all
        if self.loss >= 1.0:
            return 0
        if not self.bursty:
            return int((rng.random(self.n_links) >= self.loss) @ self._weights)
        up = int((~self.bad) @ self._weights)
        u = rng.random(self.n_links)
        self.bad = np.where(self.bad, u >= self._to_good, u < self._to_bad)
        return up


def certified_within(valid: np.ndarray) -> np.ndarray:
    """For every link bitmask ``m``, the certified topology applied when only ``m``'s links are up:
    ``m`` itself when certified, else its certified subset with the most links (ties: the
    largest bitmask), or -1 when no subset of ``m`` is certified."""
    valid = np.asarray(valid, dtype=bool)
    out = np.full(valid.size, -1, dtype=np.int64)
    certified = np.flatnonzero(valid)
    # most links first, then the largest bitmask
    ranked = sorted(certified.tolist(), key=lambda c: (bin(c).count("1"), c), reverse=True)
    for m in range(valid.size):
        for c in ranked:
            if c & ~m == 0:
                out[m] = c
                break
    return out


def check_no_links_certified(certified: bool, what: str) -> None:
    """Raise `ConfigError`, led by ``what`` (the input that lets links be down), unless the
    topology without links is certified: a platoon whose links are all down must apply it."""
    if not certified:
        raise ConfigError(
            f"{what} but the design dropped the topology without links, "
            "which a platoon whose links are all down must apply"
        )


__all__ = ["LinkChannel", "check_link_model", "check_no_links_certified", "certified_within"]
