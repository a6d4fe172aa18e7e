"""What the bounds return: `ScheduleBound` (a search's result) and `Replay` (a schedule run through the core)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

#: Relative round-off margin: comparisons of ``r`` across two arithmetic paths, and the lower bound.
ROUNDOFF = 1e-9


@dataclass(frozen=True)
class ScheduleBound:
    """The cheapest schedule found for one episode, its simulated cost and a certified lower bound."""

    schedule: tuple[int, ...]
    """Link bitmask requested in every period, in order (what a policy would ask the env for)."""
    topologies: tuple[int, ...]
    """Link bitmask applied in every period: the certified topology within the requested links that
    are up (`coalenv.links`; ``schedule`` itself when no link fails), the env's ``info["topology"]``."""
    cost: float
    """What the schedule costs: ``J_x + J_e + comm`` summed over the episode, simulated through
    `coalenv.core.PlatoonCore` as the env charges it (``Σ info["cost_total"]``)."""
    lower_bound: float
    """No schedule (that the certificate allows) costs less on this episode."""
    gap: float
    """``(cost - lower_bound) / cost``; at round-off (``~ROUNDOFF``) when `exact`."""
    J_x: float
    J_e: float
    comm: float
    certificate: str | float | None
    """The certificate argument: None (free), ``"paper"`` or a budget ``B``."""
    exact: bool
    """The search closed: no node was dropped without proof (the gap is round-off only)."""
    keeps_certificate: bool
    """The schedule keeps the certificate when replayed through the core (True when free)."""
    diverged: bool
    """The schedule's replay diverged (only if every schedule examined did)."""
    nodes: int
    """Nodes expanded by the branch and bound (both passes)."""
    seconds: float
    """Wall time of the call."""
    incumbent: str
    """Where the schedule came from: ``"lmi"``, ``"beam"`` or ``"search"``."""


class Replay(NamedTuple):
    """A schedule run through the simulation core, as the env runs it."""

    total: float
    J_x: float
    J_e: float
    comm: float
    diverged: bool
    periods: int
    """Periods run (fewer than the schedule's when it diverged)."""
    r: np.ndarray
    """``r`` of every certified topology (columns in ``table.masks`` order) at every decision run."""
    keeps_certificate: bool | None
    """Every decision keeps the certificate (None without one)."""
    lmi_schedule: tuple[int, ...] | None
    """With ``follow_lmi=True``: the LMI switcher's choices made on the replayed states."""
    topologies: tuple[int, ...]
    """The topology applied in every period run (the request within the links that are up)."""


__all__ = ["ROUNDOFF", "Replay", "ScheduleBound"]
