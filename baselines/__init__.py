"""Classical reference policies for coalenv: the paper's LMI switcher and simple baselines."""

from .policies import FixedTopology, LMISwitcher, RandomTopology

__all__ = ["FixedTopology", "LMISwitcher", "RandomTopology"]
