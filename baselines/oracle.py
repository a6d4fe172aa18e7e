"""`LookaheadOracle`: a model-based reference that knows the true state.

At every decision it tries each certified topology (or each sequence of
``depth`` topologies) for the next period(s), then follows a base policy (the
LMI switcher) to the end of the episode, all with the exact closed-form
period jump, and picks the first topology of the cheapest plan. It needs
the true state, so it reads a privileged observation (``observe="true"``):
it is the reference upper bound, not a deployable controller.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from coalenv.simulation import EnvModel
from coalenv.switching import SwitchingRule

from .policies import _Policy


class LookaheadOracle(_Policy):
    """Try every topology for ``depth`` periods, then follow the LMI switcher.

    Parameters
    ----------
    table, layout :
        The env's gain table and (privileged) observation layout.
    horizon_steps :
        Episode length in plant steps (the plan runs to its end).
    depth :
        Periods searched exhaustively (``8^depth`` plans for the paper's platoon).
    worst_case :
        The base LMI switcher's worst-case method (see `LMISwitcher`).
    """

    def __init__(
        self,
        table,
        layout,
        horizon_steps: int,
        depth: int = 1,
        action_format: str = "discrete",
        worst_case: str = "auto",
    ) -> None:
        super().__init__(table.config, layout, action_format)
        if not layout.privileged:
            raise ValueError("LookaheadOracle needs the true state: make the env with observe='true'")
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
            raise ValueError(f"depth: expected an integer >= 1 but found {depth!r}")
        self.table = table
        self.depth = depth
        self.horizon_steps = int(horizon_steps)
        self.model = EnvModel.for_table(table)
        self.rule = SwitchingRule(table, worst_case)
        self.masks = [int(m) for m in self.rule.masks]

    @classmethod
    def from_env(cls, env: Any, depth: int = 1, worst_case: str = "auto") -> LookaheadOracle:
        table, layout, fmt = cls._env_parts(env)
        base = getattr(env, "unwrapped", env)
        return cls(table, layout, base.horizon_steps, depth, fmt, worst_case)

    def _decide(self, f: dict[str, np.ndarray], i: int) -> int:
        cfg = self.config
        x = f["x"][i]
        xhat = f["xhat"][i]
        xi = np.concatenate([x, f["u"][i], xhat - x])
        k = int(f["k"][i])
        rho = float(f["rho"][i])
        periods_left = max(0, (self.horizon_steps - k + cfg.period_steps - 1) // cfg.period_steps)
        if periods_left == 0:
            return int(f["topology"][i])
        d = min(self.depth, periods_left)
        best, best_cost = int(f["topology"][i]), np.inf  # if every plan diverges, stay
        for plan in itertools.product(self.masks, repeat=d):
            cost = self._plan_cost(xi, rho, plan, periods_left)
            if cost < best_cost:
                best, best_cost = plan[0], cost
        return int(best)

    def _plan_cost(self, xi: np.ndarray, rho: float, plan: tuple[int, ...], periods: int) -> float:
        """Cost of following ``plan`` and then the LMI switcher for ``periods`` periods in all."""
        m = self.model
        nx, nu = self.config.n_x, self.config.n_u
        total = 0.0
        current = plan[0]
        for j in range(periods):
            if j < len(plan):
                current = plan[j]
            else:
                xhat = xi[:nx] + xi[nx + nu :]
                current = self.rule.choose(xhat, xi[nx : nx + nu], rho, current)
            xi, jx, je = m.jump(xi, current)
            total += jx + je + m.link_cost_period[current]
            rho = m.rho_a[current] * rho + m.rho_b[current]
        return total
