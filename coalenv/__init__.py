"""coalenv: topology-switching coalitional control of a vehicle platoon as a benchmark."""

from .config import DesignOptions, PlatoonConfig

__all__ = ["DesignOptions", "PlatoonConfig"]
__version__ = "0.1.0"
