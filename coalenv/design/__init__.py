"""Certified gain design per topology (paper section 5), one module per stage.

For each topology Λ three LMI problems are solved, then checked in numpy:

- `coalenv.design.problems`: the controller (Theorem 1), observer
  (Theorem 2) and analysis LMIs, built for Clarabel;
- `coalenv.design.verify`: the numpy check of every certificate, which alone
  decides whether the gains are used;
- `coalenv.design.keys`: the design-cache keys of each problem;
- `coalenv.design.stages`: one topology, stage by stage through the cache,
  giving `TopologyGains` or a `DesignFailure` (`coalenv.design.result`);
- `coalenv.design.runner`: every topology, one design per coalition
  partition, in worker processes.

Gains are projected onto ``M_Λ`` after the solve and then verified; a
topology that fails anything is dropped with its reason.
"""

from ..errors import DesignError, VerificationError
from .keys import analysis_key, controller_key, observer_key, stage_entry_problem
from .problems import (
    CONTROLLER_RETRY_FACTOR,
    ObserverBlock,
    ObserverData,
    controller_matrices,
    design_analysis,
    design_controller,
    design_observer,
    observer_blocks,
    observer_data,
    observer_vertices,
    omega_bounds,
    q_diag,
)
from .result import CHECK_FAILED, SOLVER_ERROR, DesignFailure, TopologyGains
from .runner import design_all, partition_groups
from .stages import SIGMA_CLIP_TOL, SOLVER_FAILURES, design_topology
from .verify import (
    CONTROLLER_TOL,
    OBSERVER_TOL,
    observer_lmi,
    observer_margin,
    rel_min_eig,
    theorem1_margin,
    verify_topology,
)

__all__ = [
    "CHECK_FAILED",
    "CONTROLLER_RETRY_FACTOR",
    "CONTROLLER_TOL",
    "DesignError",
    "DesignFailure",
    "OBSERVER_TOL",
    "ObserverBlock",
    "ObserverData",
    "SIGMA_CLIP_TOL",
    "SOLVER_ERROR",
    "SOLVER_FAILURES",
    "TopologyGains",
    "VerificationError",
    "analysis_key",
    "controller_key",
    "controller_matrices",
    "design_all",
    "design_analysis",
    "design_controller",
    "design_observer",
    "design_topology",
    "observer_blocks",
    "observer_data",
    "observer_key",
    "observer_lmi",
    "observer_margin",
    "observer_vertices",
    "omega_bounds",
    "partition_groups",
    "q_diag",
    "rel_min_eig",
    "stage_entry_problem",
    "theorem1_margin",
    "verify_topology",
]
