"""The batched simulation core: K platoons advanced together, one period per call.

Every env, runner and model-based policy of coalenv is a thin adapter over
`PlatoonCore`: the single env (K = 1), the native vector env, the PettingZoo
env, `coalenv.experiment.run_closed_loop` and `baselines.LookaheadOracle`.
The closed loop, the bookkeeping of the error bound ``ρ``, the cost of a
period, divergence and truncation are written here once.

State of row ``i`` (public arrays, one row per platoon):

=============  ==========  ===============================================
``xi``         (K, 7N)     ``ξ = [x; u; e]``, ``e = x̂ - x``
``rho``        (K,)        ``ρ``: the agents' bound ``eᵀ𝐏e ≤ ρ``
``k``          (K,)        plant step (int)
``topology``   (K,)        link bitmask of the active topology (int)
=============  ==========  ===============================================

One `advance` moves the chosen rows ``T`` plant steps (a switching period)
with one certified topology each:

- undisturbed: in closed form, ``ξ_T = 𝔸^T ξ``, ``J_x = ξᵀG_xξ``,
  ``J_e = ξᵀG_eξ``, one matrix product per topology present;
- with a `Disturbance` (leader acceleration, process and measurement
  noise), a partial period or a recorded trajectory: plant step by plant step.

The rules, for every row:

- ``ρ ← β_Λ ρ + σ_Λ`` every plant step with the applied topology's ``(β, σ)``
  (over a full period the affine map ``ρ_T = a ρ + b`` of `EnvModel`);
- ``k ← k + steps``, ``comm = c |Λ| steps`` (``Λ``: the links asked for, which
  with unreliable links may be more than the ones applied);
- *diverged* when ``‖ξ‖₂`` after the period exceeds ``diverge_bound`` or the
  state or cost is not finite: the period then costs ``diverge_penalty``,
  carried by ``J_x`` (``J_e = comm = 0``; each car's own cost is the penalty
  over N) and non-finite entries of ``ξ`` are set to 0;
- *truncated* when ``k ≥ horizon_steps`` and not diverged.

Adapters add their own observation (a *readout*: an affine map of the next
state, a linear part plus a constant per topology, that rides in the
period's one matrix product) and their own action mapping; nothing else.
The arithmetic for many rows at once is `coalenv.kernels`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import kernels
from .errors import ActionError, ConfigError
from .gains import GainTable
from .model import observer_matrix
from .simulation import EnvModel

INTEGRATORS = ("auto", "steps")


class Disturbance(NamedTuple):
    """Exogenous inputs of the rows being advanced, plant step by plant step.

    ``leader`` has shape ``(R, steps)`` (the leader acceleration ``a_0``),
    ``process`` ``(R, steps, 3N)`` and ``measurement`` ``(R, steps, 2N)``
    (None when off), for the ``R`` rows of one `PlatoonCore.advance`.
    """

    leader: np.ndarray
    process: np.ndarray | None = None
    measurement: np.ndarray | None = None


class StepResult(NamedTuple):
    """What one `PlatoonCore.advance` did to its rows.

    Arrays have one entry per advanced row (in the order of ``rows``);
    `PlatoonCore.advance_one` returns the same fields as Python scalars and
    1-D arrays. Costs are unscaled sums over the plant steps of the period.
    """

    rows: np.ndarray
    """Indices of the advanced rows, ``(R,)``."""
    topology: np.ndarray
    """Applied topology (link bitmask), ``(R,)``."""
    xi: np.ndarray
    """Next state ``[x; u; e]`` after the divergence rule, ``(R, 7N)``."""
    J_x: np.ndarray
    """``Σ xᵀQ_x x + uᵀR u`` over the period (the penalty on a diverged period)."""
    J_e: np.ndarray
    """``Σ eᵀQ_e e`` over the period."""
    comm: np.ndarray
    """``c |Λ|`` per plant step, summed."""
    total: np.ndarray
    """``J_x + J_e + comm``."""
    diverged: np.ndarray
    truncated: np.ndarray
    rho: np.ndarray
    """``ρ`` after the period."""
    k: np.ndarray
    """Plant step after the period."""
    outputs: np.ndarray | None
    """The readout of the next state, ``(R, E)``, when the core has one."""
    car_costs: np.ndarray | None
    """Each car's own stage cost ``(R, N)`` (``advance(..., car_costs=True)``)."""
    trajectory: np.ndarray | None
    """``ξ`` at every plant step of the period, ``(R, steps, 7N)`` (``record=True``)."""
    rho_steps: np.ndarray | None
    """``ρ`` at every plant step of the period, ``(R, steps)`` (``record=True``)."""


_new_tuple = tuple.__new__


class PlatoonCore:
    """K platoons of one gain table, advanced one switching period at a time.

    Parameters
    ----------
    table :
        The certified gains (`coalenv.design_gains`).
    num_rows :
        K, the number of platoons.
    horizon_steps :
        Rows are truncated at the first period end with ``k ≥ horizon_steps``.
    diverge_bound, diverge_penalty :
        The divergence rule (module docstring); ``inf`` never diverges on a
        finite state.
    integrator :
        ``"auto"``: closed form when undisturbed; ``"steps"``: always plant
        step by plant step.
    readout :
        Optional linear map of the next state returned in
        ``StepResult.outputs``: shape ``(7N, E)`` or, per topology, ``(2^L, 7N, E)``.
    readout_bias :
        Optional constant added to the readout, per topology ``(2^L, E)`` or
        shared ``(E,)``: the outputs are ``ξ @ readout[Λ] + readout_bias[Λ]``
        with ``Λ`` the applied topology.
    """

    def __init__(
        self,
        table: GainTable,
        num_rows: int = 1,
        *,
        horizon_steps: int,
        diverge_bound: float = math.inf,
        diverge_penalty: float = 1e9,
        integrator: str = "auto",
        readout: np.ndarray | None = None,
        readout_bias: np.ndarray | None = None,
    ) -> None:
        if isinstance(num_rows, bool) or not isinstance(num_rows, (int, np.integer)) or num_rows < 1:
            raise ConfigError(f"num_rows: expected an integer >= 1 but found {num_rows!r}")
        if isinstance(horizon_steps, bool) or not isinstance(horizon_steps, (int, np.integer)) or horizon_steps < 1:
            raise ConfigError(f"horizon_steps: expected an integer >= 1 but found {horizon_steps!r}")
        if integrator not in INTEGRATORS:
            raise ConfigError(f"integrator: expected one of {INTEGRATORS} but found {integrator!r}")
        if not diverge_bound > 0:
            raise ConfigError(f"diverge_bound: expected a value > 0 but found {diverge_bound!r}")
        if diverge_bound != math.inf and not diverge_bound <= 1e154:  # its square must be a float
            raise ConfigError(f"diverge_bound: expected at most 1e154 (or inf) but found {diverge_bound!r}")
        self.table = table
        self.config = cfg = table.config
        self.model = m = EnvModel.for_table(table)
        self.num_rows = K = int(num_rows)
        self.horizon_steps = int(horizon_steps)
        self.diverge_bound = float(diverge_bound)
        self.diverge_penalty = float(diverge_penalty)
        self.integrator = integrator
        self.n_xi = n = m.n_xi
        self.n_topologies = M = len(m.valid)
        self.period_steps = cfg.period_steps
        self.pbold = observer_matrix(cfg)
        # the rows' [ξ; 1]: the constant carries the readout's bias through the products
        self._z = np.zeros((K, n + 1))
        self._z[:, n] = 1.0
        self._z_rows = list(self._z)  # one view per row: `advance_one` reads and writes a row in place
        self.xi = self._z[:, :n]
        self.rho = np.zeros(K)
        self.k = np.zeros(K, dtype=np.int64)
        self.topology = np.full(K, M - 1, dtype=np.int64)
        self.readout, self.readout_bias, self._readout_z = kernels.affine_readout_map(readout, readout_bias, M, n)
        out_w = 0 if readout is None else self.readout.shape[2]
        self._out_w = out_w

        self._fused = kernels.period_matrices(m, self._readout_z)
        self._fused_batch: np.ndarray | None = None  # the many-row layout, built when first needed
        # scalar copies for `advance_one`
        self._bound2 = self.diverge_bound**2
        self._comm = m.link_cost_period.tolist()
        self._closed_form_ok = integrator == "auto"
        # `advance_one`'s fast path: every certified topology's entry, by mask (`_one_entries`)
        self._one = self._one_entries(self._fused, 3) if self._closed_form_ok else {}
        self._all_valid = bool(m.valid.all())
        self._one_car_cache: dict[int, tuple] | None = None
        nxu = cfg.n_x + cfg.n_u
        self._nxu = nxu
        self._owner_onehot = (m.owner[:, None] == np.arange(cfg.n_cars)[None, :]).astype(float)
        self._amat_t = np.ascontiguousarray(np.transpose(m.amat, (0, 2, 1)))
        self._gain_l_t = np.ascontiguousarray(np.transpose(m.gains_l, (0, 2, 1)))

    def __getstate__(self) -> dict:
        # `xi` and the per-row views share `_z`'s storage: a copy or a pickle rebuilds them from
        # its own `_z` (copied as they are, they would be arrays of their own, left behind by steps)
        state = self.__dict__.copy()
        del state["xi"], state["_z_rows"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.xi = self._z[:, : self.n_xi]
        self._z_rows = list(self._z)

    # ----------------------------------------------------------------- state
    def reset(
        self,
        rows: int | np.ndarray | None,
        x0: np.ndarray,
        xhat0: np.ndarray,
        u0: np.ndarray | None = None,
        rho0: float | np.ndarray | None = None,
        topology: int | np.ndarray | None = None,
        k: int | np.ndarray = 0,
    ) -> None:
        """Start ``rows`` from ``(x0, x̂0)``, shape ``(3N,)`` or ``(R, 3N)``.

        ``u0`` defaults to 0, ``ρ0`` to ``e0ᵀ𝐏e0`` (the agents know the size
        of the initial error, not its value), the topology to every link on
        and ``k`` to 0. A state beyond ``diverge_bound`` is refused.
        """
        cfg = self.config
        nx, nu = cfg.n_x, cfg.n_u
        if isinstance(rows, (int, np.integer)) and u0 is None and rho0 is None and topology is None and k == 0:
            # one row, the env's reset: the same checks on 1-D arrays
            if not 0 <= rows < self.num_rows:
                raise ConfigError(f"rows: expected indices in [0, {self.num_rows}) but found {rows!r}")
            x = np.asarray(x0, dtype=float)
            xh = np.asarray(xhat0, dtype=float)
            if x.shape != (nx,) or xh.shape != (nx,):
                raise ConfigError(f"x0, xhat0: expected finite values of shape ({nx},) but found {x.shape}, {xh.shape}")
            e = xh - x
            norm2 = x.dot(x) + e.dot(e)
            # a NaN or inf makes norm2 so (finite values may overflow it: only the bound refuses them)
            if not norm2 < math.inf and not (np.isfinite(x).all() and np.isfinite(xh).all()):
                raise ConfigError(f"x0, xhat0: expected finite values of shape ({nx},) but found {x.shape}, {xh.shape}")
            if not norm2 <= self._bound2:
                raise ConfigError(
                    f"reset: the initial ‖[x; u; e]‖ = {math.sqrt(norm2):.4g} exceeds "
                    f"diverge_bound = {self.diverge_bound:g}"
                )
            z = self._z_rows[rows]
            z[:nx] = x
            z[nx : nx + nu] = 0.0
            z[nx + nu : -1] = e
            self.rho[rows] = e.dot(self.pbold).dot(e)
            self.topology[rows] = self.n_topologies - 1
            self.k[rows] = 0
            return
        idx = kernels.row_indices(rows, self.num_rows)
        r = idx.size

        xi, e = kernels.initial_rows(x0, xhat0, u0, r, nx, nu)
        norm2 = np.einsum("ki,ki->k", xi, xi)
        bad = ~(norm2 <= self._bound2)
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise ConfigError(
                f"reset: the initial ‖[x; u; e]‖ = {math.sqrt(norm2[i]):.4g} exceeds "
                f"diverge_bound = {self.diverge_bound:g}" + (f" (row {int(idx[i])})" if self.num_rows > 1 else "")
            )
        if rho0 is None:
            rho = np.vecdot(e @ self.pbold, e)  # row by row the numbers of the one-row e.dot(𝐏).dot(e)
        else:
            rho = np.broadcast_to(np.asarray(rho0, dtype=float), (r,))
            if not np.all(np.isfinite(rho) & (rho >= 0)):
                raise ConfigError(f"rho0: expected finite values >= 0 but found {rho0!r}")
        top = self.n_topologies - 1 if topology is None else topology
        top = np.broadcast_to(np.asarray(top), (r,))
        if top.dtype.kind not in "iu" or np.any((top < 0) | (top >= self.n_topologies)):
            raise ConfigError(f"topology: expected link bitmasks in [0, {self.n_topologies}) but found {topology!r}")
        self.xi[idx] = xi
        self.rho[idx] = rho
        self.topology[idx] = top
        self.k[idx] = k

    def xhat(self, rows: int | np.ndarray | None = None) -> np.ndarray:
        """``x̂ = x + e`` of ``rows`` (all by default)."""
        nx, nxu = self.config.n_x, self._nxu
        xi = self.xi if rows is None else self.xi[rows]
        return xi[..., :nx] + xi[..., nxu:]

    def state_of(self, row: int = 0) -> dict:
        """Row ``row`` as a dict of copies: true state ``x``, estimate ``xhat``, input ``u``, ``rho``,
        ``topology`` and step ``k``."""
        nx, nu = self.config.n_x, self.config.n_u
        xi = self.xi[row]
        return {
            "x": xi[:nx].copy(),
            "xhat": self.xhat(row).copy(),
            "u": xi[nx : nx + nu].copy(),
            "rho": float(self.rho[row]),
            "topology": int(self.topology[row]),
            "k": int(self.k[row]),
        }

    def read(self, rows: int | np.ndarray | None = None) -> np.ndarray:
        """The readout of the current state of ``rows`` (all by default; one row given as an int: 1-D)."""
        if self.readout is None:
            raise ConfigError("read: this core was built without a readout")
        if isinstance(rows, (int, np.integer)):
            return self._z_rows[rows].dot(self._readout_z[self.topology.item(rows)])
        idx = kernels.row_indices(rows, self.num_rows)
        groups = kernels.topology_groups(*kernels.sort_by_topology(self.topology[idx], self.n_topologies))
        return kernels.affine_readout(self._z[idx], groups, self._readout_z)

    # ------------------------------------------------------------- advance
    def check_masks(self, masks: np.ndarray) -> None:
        """Raise unless every mask is a certified topology of the table."""
        if masks.size and masks.min() >= 0 and masks.max() < self.n_topologies:
            if self._all_valid or self.model.valid[masks].all():
                return
        bad = (masks < 0) | (masks >= self.n_topologies)
        if not np.any(bad):
            bad = ~self.model.valid[masks]
        if np.any(bad):
            m = int(masks[np.flatnonzero(bad)[0]])
            why = self.table.dropped.get(m, "not a topology of this platoon")
            raise ActionError(f"topology {m}: not certified ({why}); certified topologies: {self.table.masks}")

    def advance(
        self,
        masks: np.ndarray | int,
        disturbance: Disturbance | None = None,
        rows: np.ndarray | None = None,
        *,
        steps: int | None = None,
        car_costs: bool = False,
        record: bool = False,
        charged: np.ndarray | None = None,
    ) -> StepResult:
        """Advance ``rows`` (all by default) ``steps`` plant steps (a period by default),
        row ``rows[j]`` with the certified topology ``masks[j]``.

        ``charged``: the link bitmasks whose link cost the period charges, when
        they are not the applied ones (links that were asked for but failed
        still cost: ``comm = c |charged| steps``)."""
        every = rows is None
        idx = kernels.row_indices(rows, self.num_rows)
        r = idx.size
        masks = np.asarray(masks, dtype=np.int64)
        if masks.shape != (r,):
            masks = np.broadcast_to(masks, (r,))
        self.check_masks(masks)
        T = self.period_steps
        steps = T if steps is None else int(steps)
        if not 1 <= steps <= T:
            raise ConfigError(f"steps: expected an integer in [1, {T}] but found {steps!r}")
        m = self.model
        order, spans = kernels.sort_by_topology(masks, self.n_topologies)
        traj = rho_rec = car = None
        rho0 = self.rho if every else self.rho[idx]
        if disturbance is None and steps == T and self._closed_form_ok and not record:
            z0 = self._z if every else self._z[idx]
            if self._fused_batch is None:
                self._fused_batch = kernels.batch_matrices(self._fused, self.n_xi)
            xi, jx, je, norm2, outputs = kernels.closed_form_period(z0, order, spans, self._fused_batch, self._out_w)
            if car_costs:
                xi0 = z0[:, : self.n_xi]
                car = np.empty((r, self.config.n_cars))
                for mask, sel in kernels.topology_groups(order, spans):
                    s_ = slice(None) if sel is None else sel
                    car[s_] = np.einsum("ki,cij,kj->kc", xi0[s_], m.gram_car[mask], xi0[s_])
            rho = m.rho_a[masks] * rho0 + m.rho_b[masks]
        else:
            groups = kernels.topology_groups(order, spans)
            if disturbance is not None:
                kernels.check_disturbance(disturbance, r, steps, self.config.n_x, self.config.n_y)
            xi, acc, traj = kernels.plant_steps(
                self.xi if every else self.xi[idx],
                groups,
                disturbance,
                steps,
                record,
                self._amat_t,
                self._gain_l_t,
                m.stage_weights,
                m.b0,
                self.config.n_x,
            )
            norm2 = np.einsum("ki,ki->k", xi, xi)
            jx = acc[:, : self._nxu].sum(axis=1)
            je = acc[:, self._nxu :].sum(axis=1)
            if car_costs:
                car = acc @ self._owner_onehot
            outputs = kernels.affine_readout(kernels.with_one(xi), groups, self._readout_z) if self._out_w else None
            if steps == T and not record:
                rho = m.rho_a[masks] * rho0 + m.rho_b[masks]
            else:
                rho, rho_rec = kernels.rho_steps(rho0, m.beta[masks], m.sigma[masks], steps, record)
        paid = masks if charged is None else np.broadcast_to(np.asarray(charged, dtype=np.int64), (r,))
        comm = m.link_cost_period[paid] if steps == T else m.link_cost_period[paid] * (steps / T)
        k = (self.k if every else self.k[idx]) + steps
        return self._settle(
            slice(None) if every else idx, idx, masks, xi, jx, je, comm, norm2, rho, k, outputs, car, traj, rho_rec
        )

    def advance_one(
        self,
        mask: int,
        disturbance: Disturbance | None = None,
        row: int = 0,
        car_costs: bool = False,
        charged: int | None = None,
    ):
        """`advance` of one row by a full period; the result's fields are scalars and 1-D arrays.

        The undisturbed period that does not diverge is computed here with
        Python scalars (one matrix product and one dot; about 3x faster than
        `advance` for one row); every other case goes through `advance`.
        """
        entry = None if disturbance is not None else (self._one_car() if car_costs else self._one).get(mask)
        if entry is not None:
            fused, comm, rho_a, rho_b, quad, shape, state, xi, out = entry
            z0 = self._z_rows[row]
            y = z0.dot(fused)  # the method: less dispatch than `@` for one vector
            vals = y[quad].reshape(shape).dot(z0)
            if car_costs:
                jx, je, norm2 = vals[:3].tolist()
            else:
                jx, je, norm2 = vals.tolist()
            if charged is not None:
                comm = self._comm[charged]
            total = jx + je + comm
            if norm2 <= self._bound2 and total < math.inf:  # not diverged: nothing to settle
                k = self.k.item(row) + self.period_steps
                rho = rho_a * self.rho.item(row) + rho_b
                z0[:] = y[state]
                self.rho[row] = rho
                self.k[row] = k
                self.topology[row] = mask
                # the tuple itself, as StepResult(...) makes it, without its Python-level __new__
                return _new_tuple(
                    StepResult,
                    (
                        row,
                        mask,
                        y[xi],
                        jx,
                        je,
                        comm,
                        total,
                        False,
                        k >= self.horizon_steps,
                        rho,
                        k,
                        y[out] if out is not None else None,
                        vals[3:] if car_costs else None,
                        None,
                        None,
                    ),
                )
        res = self.advance(
            np.array([mask]),
            disturbance,
            np.array([row]),
            car_costs=car_costs,
            charged=None if charged is None else np.array([charged]),
        )
        return StepResult(*(v if v is None else (v[0].tolist() if v.ndim == 1 else v[0]) for v in res))

    # ------------------------------------------------------------ internals
    def _one_entries(self, fused: np.ndarray, q: int) -> dict[int, tuple]:
        """`advance_one`'s entry of every certified topology, by mask: its fused matrix (``q``
        quadratic-form blocks, then ``z_T`` and the readout), its period's link cost and ρ map
        ``(a, b)``, and where each part of the product lies (the blocks' slice and shape, ``z_T``,
        ``ξ_T``, the readout or None)."""
        m = self.model
        w = self.n_xi + 1
        parts = (slice(0, q * w), (q, w), slice(q * w, (q + 1) * w), slice(q * w, (q + 1) * w - 1))
        out = slice((q + 1) * w, None) if self._out_w else None
        return {
            int(mk): (fused[mk], self._comm[mk], float(m.rho_a[mk]), float(m.rho_b[mk]), *parts, out)
            for mk in np.flatnonzero(m.valid)
        }

    def _one_car(self) -> dict[int, tuple]:
        """`advance_one`'s entries with every car's own-cost Gramian after ``ΦᵀΦ`` (built when first asked)."""
        if self._one_car_cache is None:
            fc = kernels.car_cost_matrices(self._fused, self.model.gram_car)
            self._one_car_cache = self._one_entries(fc, 3 + self.config.n_cars) if self._one else {}
        return self._one_car_cache

    def _settle(self, where, idx, masks, xi, jx, je, comm, norm2, rho, k, outputs, car, traj, rho_rec) -> StepResult:
        """The divergence and truncation rules; writes the rows' new state (``where``: their index or slice)."""
        total = jx + je + comm
        # NaN fails every comparison, so a non-finite row always takes the per-row test
        if norm2.max(initial=0.0) <= self._bound2 and total.max(initial=0.0) < math.inf:
            diverged = np.zeros(total.shape, dtype=bool)
        else:
            diverged = ~((norm2 <= self._bound2) & (total < math.inf))
        if np.any(diverged):
            pen = self.diverge_penalty
            total = np.where(diverged, pen, total)
            jx = np.where(diverged, pen, jx)
            je = np.where(diverged, 0.0, je)
            comm = np.where(diverged, 0.0, comm)
            xi = np.where(np.isfinite(xi), xi, 0.0)
            if car is not None:
                car = np.where(diverged[:, None], pen / self.config.n_cars, car)
            if outputs is not None:
                outputs = outputs.copy()
                for j in np.flatnonzero(diverged):
                    outputs[j] = np.append(xi[j], 1.0) @ self._readout_z[masks[j]]
        truncated = (k >= self.horizon_steps) & ~diverged
        self.xi[where] = xi
        self.rho[where] = rho
        self.k[where] = k
        self.topology[where] = masks
        return StepResult(idx, masks, xi, jx, je, comm, total, diverged, truncated, rho, k, outputs, car, traj, rho_rec)


__all__ = ["Disturbance", "PlatoonCore", "StepResult"]
