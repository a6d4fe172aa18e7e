"""Classical reference policies for coalenv: the paper's LMI switcher and simple baselines."""

from .oracle import LookaheadOracle
from .policies import FixedTopology, LMISwitcher, RandomTopology

__all__ = ["FixedTopology", "LMISwitcher", "LookaheadOracle", "RandomTopology"]
