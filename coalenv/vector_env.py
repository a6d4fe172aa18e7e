"""A native numpy ``VectorEnv`` of K platoons (``gym.make_vec(..., vectorization_mode="vector_entry_point")``).

Each sub-env has its own random generator, seeded as Gymnasium's
``SyncVectorEnv`` seeds its copies (``seed + i``), and draws its initial state
and disturbances with the same functions as `PlatoonEnv`, so a batch gives
the trajectories of K single envs with matching seeds (to floating-point
round-off: one matrix product per topology group instead of one per env).
Finished sub-envs reset on the next ``step`` (Gymnasium 1.x ``NEXT_STEP``
autoreset): that step returns the reset observation, reward 0 and no cost.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .config import PlatoonConfig
from .env import (
    EnvOptions,
    PlatoonEnv,
    draw_disturbance,
    draw_initial_uniforms,
    initial_from_uniforms,
    sample_initial_state,
)
from .gains import GainTable


class PlatoonVectorEnv(VectorEnv):
    """K copies of ``coalenv/Platoon-v0`` advanced together with numpy.

    Takes the arguments of `PlatoonEnv` plus ``num_envs``. Rendering and
    ``info_certificate`` are not supported (use a single env for them); infos
    carry ``cost`` (arrays of J_x, J_e, comm, total), ``topology``, ``rho`` and
    ``diverged``, each with its ``_key`` mask.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        config: PlatoonConfig | None = None,
        options: EnvOptions | dict | None = None,
        gain_table: GainTable | None = None,
        **kwargs: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs: expected an integer >= 1 but found {num_envs!r}")
        kwargs.pop("render_mode", None)
        # one template env holds the model, spaces and precomputed products
        self._tmpl = PlatoonEnv(config=config, options=options, gain_table=gain_table, **kwargs)
        t = self._tmpl
        if t.options.info_certificate:
            raise ValueError("info_certificate: not supported by the vector env; use single envs for it")
        self.num_envs = int(num_envs)
        self.config = t.config
        self.options = t.options
        self.gain_table = t.gain_table
        self.observation_layout = t.observation_layout
        self.action_format = t.action_format
        self.model = t.model
        self.single_observation_space = t.observation_space
        self.single_action_space = t.action_space
        self.observation_space = batch_space(t.observation_space, self.num_envs)
        self.action_space = batch_space(t.action_space, self.num_envs)
        self.render_mode = None
        cfg = self.config
        n = self.model.n_xi
        self._n = n
        self._fused = np.concatenate([self.model.phi_t, self.model.gram[:, 0], self.model.gram[:, 1]], axis=2)
        self._m_obs = t._m_obs
        self._bits = self.model.bits
        self._rngs: list[np.random.Generator] = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._xi = np.zeros((self.num_envs, n))
        self._rho = np.zeros(self.num_envs)
        self._top = np.full(self.num_envs, t.n_topologies - 1, dtype=np.int64)
        self._k = np.zeros(self.num_envs, dtype=np.int64)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._started = False
        self._weights = 1 << np.arange(cfg.n_links)
        self._pbold = t._pbold

    # ------------------------------------------------------------ helpers
    def _reset_one(self, i: int, given: tuple[np.ndarray, np.ndarray] | None) -> None:
        cfg = self.config
        x0, xhat0 = given if given is not None else sample_initial_state(self._rngs[i], cfg, self.options)
        e0 = xhat0 - x0
        xi = np.concatenate([x0, np.zeros(cfg.n_u), e0])
        if not float(xi @ xi) <= self.options.diverge_bound**2:
            raise ValueError(
                f"reset: env {i}'s initial ‖[x; u; e]‖ exceeds diverge_bound = {self.options.diverge_bound:g}"
            )
        self._xi[i] = xi
        self._rho[i] = float(e0 @ self._pbold @ e0)
        self._top[i] = self._tmpl.n_topologies - 1
        self._k[i] = 0

    def _reset_many(self, idx: np.ndarray) -> None:
        """Reset several sub-envs from the distribution: one draw per env, then batched."""
        cfg = self.config
        if self.options.initial == "paper":
            for i in idx:
                self._reset_one(int(i), None)
            return
        u = np.array([draw_initial_uniforms(self._rngs[i], cfg) for i in idx])
        x0, xhat0 = initial_from_uniforms(u, cfg, self.options)
        e0 = xhat0 - x0
        nx, nu = cfg.n_x, cfg.n_u
        self._xi[idx, :nx] = x0
        self._xi[idx, nx : nx + nu] = 0.0
        self._xi[idx, nx + nu :] = e0
        self._rho[idx] = np.einsum("ki,ij,kj->k", e0, self._pbold, e0)
        self._top[idx] = self._tmpl.n_topologies - 1
        self._k[idx] = 0

    def _observe(self) -> np.ndarray:
        lay = self.observation_layout
        sl = lay.slices
        obs = self._xi @ self._m_obs
        obs[:, sl["topology"]] = self._bits[self._top]
        obs[:, sl["rho"].start] = self._rho * self._tmpl._rho_scale
        obs[:, sl["log_rho"].start] = np.log(self._rho + 1e-12) / 16.0
        obs[:, sl["time"].start] = self._k / self._tmpl.horizon_steps
        return obs

    def _masks(self, actions: Any) -> np.ndarray:
        a = np.asarray(actions)
        if self.action_format == "discrete":
            ok = a.shape == (self.num_envs,) and a.dtype.kind in "iu"
            masks = a.astype(np.int64) if ok else None
            ok = ok and bool(np.all((masks >= 0) & (masks < self._tmpl.n_topologies)))
        else:
            ok = a.shape == (self.num_envs, self.config.n_links) and bool(np.all((a == 0) | (a == 1)))
            masks = a.astype(np.int64) @ self._weights if ok else None
        if not ok:
            raise ValueError(f"actions: expected an element of {self.action_space} but found {actions!r}")
        bad = ~self.model.valid[masks]
        self._replaced = bad
        if np.any(bad):
            if self.options.uncertified_action == "keep":
                return np.where(bad, self._top, masks)  # the current topology, reported in infos
            m = int(masks[np.flatnonzero(bad)[0]])
            raise ValueError(
                f"actions: topology {m} was dropped by the design ({self.gain_table.dropped.get(m)}); "
                "uncertified_action='keep' applies the current topology instead"
            )
        return masks

    # ----------------------------------------------------------------- API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: expected {self.num_envs} seeds but found {len(seeds)}")
        options = dict(options or {})
        reset_mask = options.pop("reset_mask", None)
        which = np.ones(self.num_envs, dtype=bool) if reset_mask is None else np.asarray(reset_mask, dtype=bool)
        if which.shape != (self.num_envs,):
            raise ValueError(f"reset_mask: expected shape ({self.num_envs},) but found {which.shape}")
        given = self._given_states(options)
        for i in np.flatnonzero(which):
            if seeds[i] is not None or not self._started:
                self._rngs[i] = seeding.np_random(seeds[i])[0]
            self._reset_one(i, None if given is None else (given[0][i], given[1][i]))
        self._started = True
        self._autoreset[which] = False
        return self._observe(), {"topology": self._top.copy(), "rho": self._rho.copy()}

    def _given_states(self, options: dict) -> tuple[np.ndarray, np.ndarray] | None:
        """Per-env ``(x0, xhat0)`` from options with arrays of shape ``(3N,)`` or ``(K, 3N)``."""
        if not options:
            return None
        from .env import check_reset_options

        rows = []
        for i in range(self.num_envs):
            opt_i = {}
            for key, val in options.items():
                arr = np.asarray(val, dtype=object)
                opt_i[key] = val[i] if arr.ndim == 2 else val
            rows.append(check_reset_options(opt_i, self.config))
        return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])

    def _jump_rows(self, xi0: np.ndarray, idx_live: np.ndarray, lm: np.ndarray) -> np.ndarray:
        """``ξ0 @ [Φᵀ | Gx | Ge]`` of the live envs, one matrix product per topology group."""
        first = lm[0]
        if np.all(lm == first):  # one group: no gather or scatter
            x = xi0 if idx_live.size == self.num_envs else xi0[idx_live]
            return x @ self._fused[first]
        y = np.empty((lm.size, self._fused.shape[2]))
        order = np.argsort(lm, kind="stable")
        sm = lm[order]
        cuts = np.flatnonzero(sm[1:] != sm[:-1]) + 1
        for s0, s1 in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [sm.size]])):
            rows = order[s0:s1]
            y[rows] = xi0[idx_live[rows]] @ self._fused[sm[s0]]
        return y

    def step(self, actions: Any):
        if not self._started:
            raise RuntimeError("step() called before reset()")
        masks = self._masks(actions)
        cfg = self.config
        opts = self.options
        n = self._n
        K = self.num_envs
        resetting = self._autoreset.copy()
        live = ~resetting
        xi0 = self._xi
        jx = np.zeros(K)
        je = np.zeros(K)
        new_xi = np.empty_like(xi0)
        if np.any(resetting):
            new_xi[resetting] = 0.0  # filled by the reset below
        idx_live = np.flatnonzero(live)
        if idx_live.size:
            lm = masks[idx_live]
            if opts.disturbed or opts.integrator == "steps":
                a0 = np.zeros((idx_live.size, cfg.period_steps))
                w = np.zeros((idx_live.size, cfg.period_steps, cfg.n_x)) if opts.process_noise > 0 else None
                v = np.zeros((idx_live.size, cfg.period_steps, cfg.n_y)) if opts.measurement_noise > 0 else None
                for j, i in enumerate(idx_live):
                    a0_i, w_i, v_i = draw_disturbance(self._rngs[i], cfg, opts, int(self._k[i]))
                    a0[j] = a0_i
                    if w is not None:
                        w[j] = w_i
                    if v is not None:
                        v[j] = v_i
                out, gx, ge = self.model.steps_batch(xi0[idx_live], lm, a0, w, v)
                new_xi[idx_live] = out
                jx[idx_live] = gx
                je[idx_live] = ge
            else:
                y = self._jump_rows(xi0, idx_live, lm)
                x = xi0 if idx_live.size == K else xi0[idx_live]
                new_xi[idx_live] = y[:, :n]
                jx[idx_live] = np.einsum("ki,ki->k", y[:, n : 2 * n], x)
                je[idx_live] = np.einsum("ki,ki->k", y[:, 2 * n :], x)
            m = self.model
            self._rho[idx_live] = m.rho_a[lm] * self._rho[idx_live] + m.rho_b[lm]
            self._k[idx_live] += cfg.period_steps
            self._top[idx_live] = lm
        comm = np.where(live, self.model.link_cost_period[masks], 0.0)
        total = jx + je + comm
        norm2 = np.einsum("ki,ki->k", new_xi, new_xi)
        diverged = live & ~((norm2 <= opts.diverge_bound**2) & (total < math.inf))
        if np.any(diverged):  # as in PlatoonEnv: J_x carries the penalty, J_e and comm are 0
            total = np.where(diverged, opts.diverge_penalty, total)
            jx = np.where(diverged, opts.diverge_penalty, jx)
            je = np.where(diverged, 0.0, je)
            comm = np.where(diverged, 0.0, comm)
            new_xi = np.where(np.isfinite(new_xi), new_xi, 0.0)
        self._xi = new_xi
        truncated = live & (self._k >= self._tmpl.horizon_steps) & ~diverged
        if np.any(resetting):  # their rows of new_xi are filled by the reset
            self._reset_many(np.flatnonzero(resetting))
        self._autoreset = diverged | truncated
        rewards = np.where(live, -total / opts.reward_scale, 0.0)
        if np.any(self._replaced):
            extra = {"action_replaced": self._replaced.copy()}
        else:
            extra = {}
        infos = {
            "cost": {"J_x": jx, "J_e": je, "comm": comm, "total": total},
            "_cost": live.copy(),
            "topology": self._top.copy(),
            "_topology": np.ones(K, dtype=bool),
            "rho": self._rho.copy(),
            "_rho": np.ones(K, dtype=bool),
            "diverged": diverged,
            "_diverged": np.ones(K, dtype=bool),
        }
        infos.update(extra)
        return self._observe(), rewards, diverged, truncated, infos

    def close_extras(self, **kwargs: Any) -> None:
        self._tmpl.close()


__all__ = ["PlatoonVectorEnv"]
