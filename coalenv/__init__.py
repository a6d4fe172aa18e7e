"""coalenv: topology-switching coalitional control of a vehicle platoon as a benchmark.

The paper's sections as modules: `model` (plant), `topology` (links,
coalitions, ``M_Λ``), `design` and `gains` (certified LMI gains), `closedloop`
(the output-feedback loop), `switching` (the LMI switching rule) and
`experiment` (the paper's simulation).
"""

from .config import DesignOptions, PlatoonConfig
from .design import TopologyGains
from .errors import CoalenvError, ConfigError, DesignError, GainTableError, UnknownKeyError, VerificationError
from .gains import GainTable, design_gains

__all__ = [
    "CoalenvError",
    "ConfigError",
    "DesignError",
    "DesignOptions",
    "GainTable",
    "GainTableError",
    "PlatoonConfig",
    "ScheduleBound",
    "TopologyGains",
    "UnknownKeyError",
    "VerificationError",
    "best_schedule",
    "design_gains",
    "parallel_env",
]
__version__ = "0.1.0"


def _register() -> None:
    """Register ``coalenv/Platoon-v0`` and ``coalenv/PlatoonShielded-v0`` with Gymnasium and
    ``coalenv/PlatoonMA-v1`` (the PettingZoo env) with PettingZoo (safe to repeat)."""
    import gymnasium as gym

    if "coalenv/Platoon-v0" not in gym.registry:
        gym.register(
            id="coalenv/Platoon-v0",
            entry_point="coalenv.env:PlatoonEnv",
            vector_entry_point="coalenv.vector_env:PlatoonVectorEnv",
        )
    if "coalenv/PlatoonShielded-v0" not in gym.registry:
        gym.register(id="coalenv/PlatoonShielded-v0", entry_point="coalenv.shield:make_shielded")

    try:  # PettingZoo >= 1.25 has a registry of its own
        import pettingzoo

        if hasattr(pettingzoo, "parallel_registry") and "coalenv/PlatoonMA-v1" not in pettingzoo.parallel_registry:
            pettingzoo.register("parallel", "coalenv/PlatoonMA-v1", entry_point="coalenv.parallel:PlatoonParallelEnv")
    except ImportError:  # pragma: no cover - pettingzoo is a core dependency
        pass

    from .scenarios import register as register_scenarios

    register_scenarios()


_register()


def parallel_env(config: PlatoonConfig | None = None, **kwargs):
    """The PettingZoo ``ParallelEnv`` in which every car asks for its own links
    (also ``pettingzoo.make("parallel", "coalenv/PlatoonMA-v1", ...)``)."""
    from .parallel import PlatoonParallelEnv

    return PlatoonParallelEnv(config=config, **kwargs)


def __getattr__(name: str):
    """`best_schedule` and `ScheduleBound` load `coalenv.bounds` when first asked, not at import."""
    if name in ("best_schedule", "ScheduleBound"):
        from . import bounds

        return getattr(bounds, name)
    raise AttributeError(f"module 'coalenv' has no attribute {name!r}")
