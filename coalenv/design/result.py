"""What the design of one topology gives: its certified gains, or the reason it has none."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

#: `DesignFailure.status` when a solver raised instead of returning a status (it crashed, ran out
#: of memory, or is not installed): another run may succeed.
SOLVER_ERROR = "solver error"
#: `DesignFailure.status` when a check refused a solution the solver accepted.
CHECK_FAILED = "check failed"


@dataclass(frozen=True)
class TopologyGains:
    """Certified gains of one topology.

    ``Kx (N, 3N)``, ``Ku (N, N)``, ``L (3N, 2N)``; ``P (7N, 7N)`` is the
    analysis certificate in the units of ``Q_Λ``; ``Pz (4N, 4N)`` the
    controller certificate 𝒫 of Theorem 1; ``beta``, ``sigma`` the observer
    ellipsoid rates.  ``status`` maps each problem to the solver status and
    ``margins`` to its verified margin (positive = holds strictly);
    ``sources`` says per problem whether it was ``"solved"``, read from the
    design ``"cache"`` or ``"shared:<mask>"`` with a topology of the same
    coalitions.
    """

    mask: int
    Kx: np.ndarray
    Ku: np.ndarray
    L: np.ndarray
    P: np.ndarray
    Pz: np.ndarray
    beta: float
    sigma: float
    status: dict[str, str] = field(default_factory=dict)
    margins: dict[str, float] = field(default_factory=dict)
    time: float = 0.0
    sources: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class DesignFailure:
    """Why a topology has no certified gains.

    ``stage`` is the step that failed: one of the three problems, or the
    numpy verification of the whole gain set.  ``status`` is the solver's
    status where a solve ended in one `coalenv.lmi.status_ok` rejects (e.g.
    ``"MaxIterations (retry: MaxIterations)"``), `SOLVER_ERROR` where the
    solver raised, and `CHECK_FAILED` where a check refused the solution;
    ``detail`` then says what was raised or refused.  ``shared_from`` is the
    topology whose design this one shares (the same coalitions).

    ``str()`` is the one-line reason kept in `coalenv.gains.GainTable.dropped`,
    e.g. ``"observer: solver status PrimalInfeasible"``.
    """

    stage: Literal["controller", "observer", "analysis", "verification"]
    status: str
    detail: str = ""
    shared_from: int | None = None

    @property
    def transient(self) -> bool:
        """True when the solver raised: the problem itself did not fail, so a table with it is not cached."""
        return self.status == SOLVER_ERROR

    def __str__(self) -> str:
        if self.status == SOLVER_ERROR:
            text = f"{self.stage}: {SOLVER_ERROR} {self.detail}"
        elif self.status == CHECK_FAILED:
            text = f"{self.stage}: {self.detail}"
        else:
            text = f"{self.stage}: solver status {self.status}"
        return text if self.shared_from is None else f"{text} (shared design of mask {self.shared_from})"
