"""`LookaheadOracle`: a model-based reference that knows the true state.

At every decision it tries each certified topology (or each sequence of
``depth`` topologies) for the next period(s), then follows a base policy (the
LMI switcher) to the end of the episode, all plans at once as rows of the
simulation core (`coalenv.core`: closed-form period jump, the env's
divergence rule), and picks the first topology of the cheapest plan. It needs
the true state, so it reads a privileged observation (``observe="true"``):
it is the reference upper bound, not a deployable controller.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from coalenv.core import PlatoonCore
from coalenv.episode import EnvOptions
from coalenv.errors import ConfigError
from coalenv.switching import SwitchingRule

from .policies import Policy


class LookaheadOracle(Policy):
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
    options :
        The env's options, for its divergence rule (defaults: `EnvOptions`).
    """

    def __init__(
        self,
        table,
        layout,
        horizon_steps: int,
        depth: int = 1,
        action_format: str = "discrete",
        worst_case: str = "auto",
        options: EnvOptions | None = None,
    ) -> None:
        super().__init__(table.config, layout, action_format)
        if not layout.privileged:
            raise ConfigError("LookaheadOracle needs the true state: make the env with observe='true'")
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
            raise ConfigError(f"depth: expected an integer >= 1 but found {depth!r}")
        self.table = table
        self.depth = depth
        self.horizon_steps = int(horizon_steps)
        self.options = options if options is not None else EnvOptions()
        self.rule = SwitchingRule(table, worst_case)
        self.masks = [int(m) for m in self.rule.masks]
        self._cores: dict[int, PlatoonCore] = {}

    @classmethod
    def from_env(cls, env: Any, depth: int = 1, worst_case: str = "auto") -> LookaheadOracle:
        table, layout, fmt = cls._env_parts(env)
        base = getattr(env, "unwrapped", env)
        return cls(table, layout, base.horizon_steps, depth, fmt, worst_case, getattr(base, "options", None))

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
        plans = list(itertools.product(self.masks, repeat=d))
        costs = self._plan_costs(xi, rho, int(f["topology"][i]), k, plans, periods_left)
        j = int(np.argmin(costs))
        # if every plan is not finite, stay
        return int(plans[j][0]) if np.isfinite(costs[j]) else int(f["topology"][i])

    def _plan_costs(self, xi, rho: float, current: int, k: int, plans: list[tuple[int, ...]], periods: int):
        """Cost of following each plan and then the LMI switcher for ``periods`` periods in all."""
        n = len(plans)
        core = self._cores.get(n)
        if core is None:
            o = self.options
            core = self._cores[n] = PlatoonCore(
                self.table,
                n,
                horizon_steps=self.horizon_steps,
                diverge_bound=o.diverge_bound,
                diverge_penalty=o.diverge_penalty,
            )
        cfg = self.config
        nx, nu = cfg.n_x, cfg.n_u
        core.reset(None, xi[:nx], xi[:nx] + xi[nx + nu :], u0=xi[nx : nx + nu], rho0=rho, topology=current, k=k)
        total = np.zeros(n)
        live = np.ones(n, dtype=bool)
        plan_arr = np.array(plans, dtype=np.int64)
        for j in range(periods):
            rows = np.flatnonzero(live)
            if not rows.size:
                break
            if j < plan_arr.shape[1]:
                masks = plan_arr[rows, j]
            else:
                xhat = core.xhat(rows)
                u = core.xi[rows, nx : nx + nu]
                masks = np.array(
                    [
                        self.rule.choose(xhat[q], u[q], float(core.rho[r]), int(core.topology[r]))
                        for q, r in enumerate(rows)
                    ]
                )
            res = core.advance(masks, rows=rows)
            total[rows] += res.total
            live[rows] = ~(res.diverged | res.truncated)
        return total
