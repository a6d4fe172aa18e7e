"""A native numpy ``VectorEnv`` of K platoons (``gym.make_vec(..., vectorization_mode="vector_entry_point")``).

A thin adapter over the simulation core (`coalenv.core`, K rows). Each
sub-env has its own random generator, seeded as Gymnasium's ``SyncVectorEnv``
seeds its copies (``seed + i``), and draws its initial state and
disturbances with the same functions as `PlatoonEnv`, so a batch gives the
trajectories of K single envs with matching seeds (to floating-point
round-off: one matrix product per topology group instead of one per env).

``autoreset_mode`` is any of Gymnasium's (1.1+) modes, passed as a keyword
of ``gym.make_vec``:

- ``NEXT_STEP`` (default): a finished sub-env resets on the next ``step``,
  which returns its reset observation, reward 0 and the reset info;
- ``SAME_STEP``: it resets in the step that ends it; that step's
  observation is the reset one, and ``info["final_obs"]`` / ``info["final_info"]``
  hold the last observation and info of the episode;
- ``DISABLED``: finished sub-envs must be reset with
  ``reset(options={"reset_mask": mask})`` before the next ``step``.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .config import PlatoonConfig
from .env import PlatoonEnv, observation_bias, observation_readout
from .episode import (
    RESET_KEYS,
    EnvOptions,
    check_reset_options,
    disturbance_for,
    draw_initial_uniforms,
    initial_from_uniforms,
    link_channel,
    make_core,
    sample_initial_state,
)
from .errors import ActionError, ConfigError, ConfigTypeError, NeedsResetError
from .gains import GainTable
from .observation import RHO_SCALE
from .validate import is_integer, items, mapping, real_array, shown
from .validate import seed as check_seed


def _autoreset_mode(value: Any) -> AutoresetMode:
    if isinstance(value, AutoresetMode):
        return value
    for mode in AutoresetMode:
        if value in (mode.value, mode.name, mode.name.lower()):
            return mode
    valid = [m.name for m in AutoresetMode]
    raise ConfigError(f"autoreset_mode: expected an AutoresetMode or one of {valid} but found {value!r}")


def _reset_mask(value: Any, k: int) -> np.ndarray:
    """``reset_mask``: ``k`` bools (or 0/1 integers); strings and other numbers are refused."""
    arr = np.asarray(value)
    if arr.dtype.kind == "i" or arr.dtype.kind == "u":
        if not np.all((arr == 0) | (arr == 1)):
            raise ConfigError(f"reset_mask: expected bools (or 0/1) but found {shown(value)}")
    elif arr.dtype.kind != "b":
        raise ConfigTypeError(f"reset_mask: expected bools but found {shown(value)}")
    if arr.shape != (k,):
        raise ConfigError(f"reset_mask: expected shape ({k},) but found {arr.shape}")
    return arr.astype(bool)


class PlatoonVectorEnv(VectorEnv):
    """K copies of ``coalenv/Platoon-v0`` advanced together with numpy.

    Takes the arguments of `PlatoonEnv` plus ``num_envs`` and
    ``autoreset_mode``. It does not render (``render_mode`` other than None
    is refused) and does not support ``info_certificate`` (use single envs
    for them). Infos have the keys of `PlatoonEnv`'s, batched, each with its
    ``_key`` mask, at reset and at every step.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        config: PlatoonConfig | None = None,
        options: EnvOptions | dict | None = None,
        gain_table: GainTable | None = None,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        **kwargs: Any,
    ) -> None:
        if not is_integer(num_envs) or num_envs < 1:
            raise ConfigError(f"num_envs: expected an integer >= 1 but found {num_envs!r}")
        if render_mode is not None:
            raise ConfigError(
                f"render_mode: the vector env does not render but found {render_mode!r}; "
                "render a single env (gym.make('coalenv/Platoon-v0', render_mode=...)) instead"
            )
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {**type(self).metadata, "autoreset_mode": self.autoreset_mode}
        # one single env gives the validated options, the spaces and the observation layout
        single = PlatoonEnv(config=config, options=options, gain_table=gain_table, **kwargs)
        if single.options.info_certificate:
            raise ConfigError("info_certificate: not supported by the vector env; use single envs for it")
        self.num_envs = K = int(num_envs)
        self.config = cfg = single.config
        self.options = single.options
        self.gain_table = single.gain_table
        self.observation_layout = single.observation_layout
        self.action_format = single.action_format
        self.horizon_steps = single.horizon_steps
        self.n_topologies = single.n_topologies
        self.single_observation_space = single.observation_space
        self.single_action_space = single.action_space
        self.observation_space = batch_space(single.observation_space, K)
        self.action_space = batch_space(single.action_space, K)
        self.render_mode = None
        self._readout = observation_readout(self.observation_layout)
        # the observation's linear part rides in the core's one product per topology
        bias = observation_bias(self.observation_layout, single.model.bits)
        self.core = make_core(self.gain_table, self.options, K, readout=self._readout, readout_bias=bias)
        self.model = self.core.model
        self._rngs: list[np.random.Generator] = [seeding.np_random()[0] for _ in range(K)]
        self._autoreset = np.zeros(K, dtype=bool)
        self._replaced = np.zeros(K, dtype=bool)
        self._requested = np.zeros(K, dtype=np.int64)
        self._started = False
        self._weights = 1 << np.arange(cfg.n_links)
        self._all_valid = bool(self.model.valid.all())
        self._sl = self.observation_layout.slices
        self._failed = np.zeros(K, dtype=np.int64)
        channel, within = link_channel(self.options, self.model.valid, cfg.n_links)
        self._links = None if channel is None else [channel] + [copy.deepcopy(channel) for _ in range(K - 1)]
        self._within = np.asarray(within, dtype=np.int64)

    # ------------------------------------------------------------ helpers
    def _reset_rows(self, idx: np.ndarray, given: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Reset sub-envs ``idx``: the given states, or one draw per env from its own generator."""
        cfg = self.config
        if given is None:
            if self.options.initial == "paper":
                draws = [sample_initial_state(self._rngs[i], cfg, self.options) for i in idx]
                given = (np.array([d[0] for d in draws]), np.array([d[1] for d in draws]))
            else:  # each env's own draw, written in place
                u = np.empty((idx.size, 4 * cfg.n_cars))
                rngs = self._rngs
                for i, row in zip(idx.tolist(), u):
                    draw_initial_uniforms(rngs[i], cfg, row)
                given = initial_from_uniforms(u, cfg, self.options)
        self.core.reset(idx, given[0], given[1])
        if self._links is not None:
            for i in idx:
                self._links[i].reset(self._rngs[i])
        self._replaced[idx] = False
        self._requested[idx] = self.core.topology[idx]
        self._failed[idx] = 0

    def _observe(self, rows: np.ndarray | None = None, linear: np.ndarray | None = None) -> np.ndarray:
        """The observations of ``rows`` (all by default); ``linear``: their readout, when known."""
        c = self.core
        sel = slice(None) if rows is None else rows
        sl = self._sl
        obs = c.read(rows) if linear is None else linear  # x̂, u (and x) and the link bits
        rho = c.rho[sel]
        obs[:, sl["rho"].start] = rho * RHO_SCALE
        obs[:, sl["log_rho"].start] = np.log(rho + 1e-12) / 16.0
        obs[:, sl["time"].start] = c.k[sel] / self.horizon_steps
        return obs

    def _masks(self, actions: Any) -> np.ndarray:
        a = np.asarray(actions)
        if self.action_format == "discrete":
            ok = a.shape == (self.num_envs,) and a.dtype.kind in "iu"
            ok = ok and a.min() >= 0 and a.max() < self.n_topologies
            masks = a.astype(np.int64) if ok else None
        else:
            ok = a.shape == (self.num_envs, self.config.n_links) and bool(np.all((a == 0) | (a == 1)))
            masks = a.astype(np.int64) @ self._weights if ok else None
        if not ok:
            raise ActionError(f"actions: expected an element of {self.action_space} but found {actions!r}")
        return masks

    def _infos(self, costs: tuple[np.ndarray, ...], diverged: np.ndarray) -> dict[str, Any]:
        c = self.core
        K = self.num_envs
        jx, je, comm, total = costs
        values = {
            "cost_J_x": jx,
            "cost_J_e": je,
            "cost_comm": comm,
            "cost_total": total,
            "topology": c.topology.copy(),
            "coalition": self.model.labels[c.topology],
            "rho": c.rho.copy(),
            "diverged": diverged,
            "action_replaced": self._replaced.copy(),
            "requested_topology": self._requested.copy(),
            "links_failed": self._failed.copy(),
        }
        infos: dict[str, Any] = {}
        every = np.ones((len(values), K), dtype=bool)  # one block: each key's row is its own array
        for (key, v), present in zip(values.items(), every):
            infos[key] = v
            infos["_" + key] = present
        return infos

    # ----------------------------------------------------------------- API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        K = self.num_envs
        if seed is None:
            seeds = [None] * K
        elif is_integer(seed):
            seeds = [check_seed(seed) + i for i in range(K)]
        else:
            seeds = [check_seed(s, f"seed[{i}]") for i, s in enumerate(items("seed", seed, K, "seeds"))]
        options = mapping("reset options", options)
        reset_mask = options.pop("reset_mask", None)
        which = np.ones(K, dtype=bool) if reset_mask is None else _reset_mask(reset_mask, K)
        given = self._given_states(options)
        idx = np.flatnonzero(which)
        for i in idx:
            if seeds[i] is not None or not self._started:
                self._rngs[i] = seeding.np_random(seeds[i])[0]
        self._reset_rows(idx, None if given is None else (given[0][idx], given[1][idx]))
        self._started = True
        self._autoreset[which] = False
        zeros = np.zeros(K)
        return self._observe(), self._infos((zeros, zeros, zeros, zeros), np.zeros(K, dtype=bool))

    def _given_states(self, options: dict) -> tuple[np.ndarray, np.ndarray] | None:
        """Per-env ``(x0, xhat0)`` from options with arrays of shape ``(3N,)`` or ``(K, 3N)``."""
        if not options:
            return None
        K, nx = self.num_envs, self.config.n_x
        batched = {}
        for key, val in options.items():
            if key not in RESET_KEYS:
                continue  # check_reset_options names it
            arr = real_array(key, val)
            if arr.shape not in ((nx,), (K, nx)):
                raise ConfigError(f"{key}: expected shape ({nx},) or ({K}, {nx}) but found {arr.shape}")
            batched[key] = arr
        rows = []
        for i in range(K):
            opt_i = {key: val for key, val in options.items() if key not in batched}
            opt_i.update({key: arr[i] if arr.ndim == 2 else arr for key, arr in batched.items()})
            rows.append(check_reset_options(opt_i, self.config))
        return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])

    def step(self, actions: Any):
        if not self._started:
            raise NeedsResetError("step() called before reset()")
        masks = self._masks(actions)
        K = self.num_envs
        c = self.core
        opts = self.options
        pending = self._autoreset
        if self.autoreset_mode == AutoresetMode.DISABLED and np.any(pending):
            raise NeedsResetError(
                f"step(): sub-envs {np.flatnonzero(pending).tolist()} have ended; with autoreset_mode DISABLED "
                "reset them first with reset(options={'reset_mask': mask})"
            )
        any_pending = bool(np.any(pending))
        live = np.flatnonzero(~pending) if any_pending else np.arange(K)
        lm = masks[live] if any_pending else masks
        any_bad = not self._all_valid and not self.model.valid[lm].all()
        bad = ~self.model.valid[lm] if any_bad else False
        if any_bad and opts.uncertified_action != "keep":
            m = int(lm[np.flatnonzero(bad)[0]])
            raise ActionError(
                f"actions: topology {m} was dropped by the design ({self.gain_table.dropped.get(m)}); "
                "uncertified_action='keep' applies the current topology instead"
            )
        applied = np.where(bad, c.topology[live], lm) if any_bad else lm
        failed = 0
        if live.size:
            dist = None
            if opts.disturbed:
                dist = disturbance_for([self._rngs[i] for i in live], self.config, opts, c.k[live])
            charged = None
            if self._links is not None:  # the certified topology within the requested links that are up
                up = np.array([self._links[i].draw(self._rngs[i]) for i in live], dtype=np.int64)
                charged, applied = applied, self._within[applied & up]
                failed = charged & ~applied
            res = c.advance(applied, dist, live if any_pending else None, charged=charged)
        if not any_pending:
            linear = res.outputs
            jx, je, comm, total = res.J_x, res.J_e, res.comm, res.total
            diverged, truncated = res.diverged, res.truncated
            self._replaced[:] = bad
            self._requested[:] = lm
            self._failed[:] = failed
        else:
            linear = np.empty((K, self._readout.shape[1]))
            if live.size:
                linear[live] = res.outputs
            jx, je, comm, total = (np.zeros(K) for _ in range(4))
            diverged = np.zeros(K, dtype=bool)
            truncated = np.zeros(K, dtype=bool)
            if live.size:
                jx[live], je[live], comm[live], total[live] = res.J_x, res.J_e, res.comm, res.total
                diverged[live], truncated[live] = res.diverged, res.truncated
                self._replaced[live] = bad
                self._requested[live] = lm
                self._failed[live] = failed
        finished = diverged | truncated
        final = None
        if any_pending:  # NEXT_STEP: the ones that ended last step reset now
            reset = np.flatnonzero(pending)
            self._reset_rows(reset)
            linear[reset] = self.core.read(reset)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and np.any(finished):
            done = np.flatnonzero(finished)
            final = (done, self._observe(done, linear[done]), self._infos((jx, je, comm, total), diverged))
            self._reset_rows(done)
            linear[done] = self.core.read(done)
        self._autoreset = finished if self.autoreset_mode != AutoresetMode.SAME_STEP else np.zeros(K, dtype=bool)
        rewards = -total / opts.reward_scale
        obs = self._observe(None, linear)
        infos = self._infos((jx, je, comm, total), diverged)
        if final is not None:
            done, last_obs, last_info = final
            infos["final_obs"] = np.full(K, None, dtype=object)
            for j, i in enumerate(done):
                infos["final_obs"][i] = last_obs[j]
            infos["_final_obs"] = finished.copy()
            infos["final_info"] = last_info
            infos["_final_info"] = finished.copy()
            # the reset rows report their reset state and zero cost
            for key in ("cost_J_x", "cost_J_e", "cost_comm", "cost_total"):
                infos[key] = np.where(finished, 0.0, infos[key])
            infos["diverged"] = np.zeros(K, dtype=bool)
        return obs, rewards, diverged, truncated, infos

    @property
    def envs_done(self) -> np.ndarray:
        """Sub-envs whose episode ended and that reset at the next step (NEXT_STEP) or must be reset (DISABLED)."""
        return self._autoreset.copy()

    def close_extras(self, **kwargs: Any) -> None:
        pass


__all__ = ["PlatoonVectorEnv"]
