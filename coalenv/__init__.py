"""coalenv: topology-switching coalitional control of a vehicle platoon as a benchmark.

The paper's sections as modules: `model` (plant), `topology` (links,
coalitions, ``M_Λ``), `design` and `gains` (certified LMI gains), `closedloop`
(the output-feedback loop), `switching` (the LMI switching rule) and
`experiment` (the paper's simulation).
"""

from .config import DesignOptions, PlatoonConfig
from .design import DesignError, TopologyGains, VerificationError
from .gains import GainTable, GainTableError, design_gains

__all__ = [
    "DesignError",
    "DesignOptions",
    "GainTable",
    "GainTableError",
    "PlatoonConfig",
    "TopologyGains",
    "VerificationError",
    "design_gains",
]
__version__ = "0.1.0"
