"""The arithmetic of one switching period for many platoons at once (used by `coalenv.core`).

Rows of a batch may each run a different topology. The kernels here group
the rows by topology (a radix sort of the small integer masks), run one
matrix product per topology present, and return the results in the rows'
own order. They hold no state: `coalenv.core.PlatoonCore` owns the state and
applies the rules (``ρ``, divergence, truncation) to what they return.

The state of a row is augmented with a constant, ``z = [ξ; 1]``, so that
a readout may carry a per-topology constant (the link bits of an
observation) inside the same product as its linear part.
"""

from __future__ import annotations

import numpy as np

from .errors import ConfigError

Spans = list[tuple[int, int, int]]
"""``(mask, start, stop)`` of each topology present, over the rows sorted by topology."""


def affine_readout_map(readout, bias, n_topologies: int, n: int):
    """A readout's ``(linear part (M, n, E), bias (M, E), both as one map of z = [ξ; 1] (M, n + 1, E))``.

    ``readout`` is ``(n, E)`` or ``(M, n, E)`` and ``bias`` ``(E,)``, ``(M, E)`` or None (zero); with
    no readout, three Nones. Raises `ConfigError` on a bad shape.
    """
    M = n_topologies
    if readout is None:
        if bias is not None:
            raise ConfigError("readout_bias: given without a readout")
        return None, None, None
    readout = np.asarray(readout, dtype=float)
    if readout.ndim == 2:
        readout = np.broadcast_to(readout, (M, *readout.shape))
    if readout.ndim != 3 or readout.shape[:2] != (M, n):
        raise ConfigError(f"readout: expected shape ({n}, E) or ({M}, {n}, E) but found {readout.shape}")
    e = readout.shape[2]
    bias = np.zeros(e) if bias is None else np.asarray(bias, dtype=float)
    if bias.shape == (e,):
        bias = np.broadcast_to(bias, (M, e))
    if bias.shape != (M, e) or not np.isfinite(bias).all():
        raise ConfigError(f"readout_bias: expected finite values of shape ({e},) or ({M}, {e}) but found {bias.shape}")
    return readout, bias, np.ascontiguousarray(np.concatenate([readout, bias[:, None, :]], axis=1))


def period_matrices(model, readout_z: np.ndarray | None) -> np.ndarray:
    """The fused per-topology matrices of a full undisturbed period of one row, as maps of ``z0 = [ξ0; 1]``.

    ``z0 @ one[mask]`` is ``[G_x ξ0; 0 | G_e ξ0; 0 | ΦᵀΦ ξ0; 0 | z_T | readout(z_T)]``, so that
    ``J_x``, ``J_e`` and ``‖ξ_T‖²`` are one dot of the first blocks with ``z0``. `batch_matrices`
    rearranges them for many rows.

    ``model`` is the table's `coalenv.simulation.EnvModel`; ``readout_z`` is `affine_readout_map`'s map.
    """
    m = model
    M, n = len(m.valid), m.n_xi
    w = n + 1
    e = 0 if readout_z is None else readout_z.shape[2]
    one = np.zeros((M, w, 4 * w + e))  # every block written in place, the rest left zero
    one[:, :n, :n] = m.gram[:, 0]
    one[:, :n, w : w + n] = m.gram[:, 1]
    np.einsum("mij,mkj->mik", m.phi_t, m.phi_t, out=one[:, :n, 2 * w : 2 * w + n])  # ΦᵀΦ
    phi_z = one[:, :, 3 * w : 4 * w]  # the period as a map of z: z_T = z0 @ phi_z, the constant kept
    phi_z[:, :n, :n] = m.phi_t
    phi_z[:, n, n] = 1.0
    if readout_z is not None:
        np.matmul(phi_z, readout_z, out=one[:, :, 4 * w :])
    return one


def batch_matrices(one: np.ndarray, n: int) -> np.ndarray:
    """`period_matrices`'s blocks for many rows (``z0 @ batch[mask]``): ``[ξ_T | G_x ξ0 | G_e ξ0 |
    readout(z_T)]``, the same numbers rearranged (the constant row of each block carries over)."""
    w = n + 1
    blocks = [one[:, :, 3 * w : 3 * w + n], one[:, :, :n], one[:, :, w : w + n], one[:, :, 4 * w :]]
    return np.ascontiguousarray(np.concatenate(blocks, axis=2))


def car_cost_matrices(one: np.ndarray, gram_car: np.ndarray) -> np.ndarray:
    """`period_matrices`'s one-row matrices with every car's own-cost Gramian ``(M, N, n, n)`` after
    ``ΦᵀΦ``: the dot with ``z0`` then gives ``J_x, J_e, ‖ξ_T‖²`` and each car's cost."""
    M, N, n, _ = gram_car.shape
    w = n + 1
    gc = np.zeros((M, w, N * w))
    for c in range(N):
        gc[:, :n, c * w : c * w + n] = gram_car[:, c]
    return np.ascontiguousarray(np.concatenate([one[:, :, : 3 * w], gc, one[:, :, 3 * w :]], axis=2))


def initial_rows(x0, xhat0, u0, r: int, n_x: int, n_u: int) -> tuple[np.ndarray, np.ndarray]:
    """``(ξ0 = [x0; u0; e0], e0)`` of ``r`` rows from values of shape ``(width,)`` or ``(r, width)``
    (``u0`` None: zero); raises `ConfigError` naming the input on a bad shape or a non-finite value."""

    def block(name: str, v, width: int) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        if a.shape == (width,):
            a = np.broadcast_to(a, (r, width))
        if a.shape != (r, width) or not np.all(np.isfinite(a)):
            raise ConfigError(
                f"{name}: expected finite values of shape ({width},) or ({r}, {width}) but found {a.shape}"
            )
        return a

    x = block("x0", x0, n_x)
    e = block("xhat0", xhat0, n_x) - x
    u = np.zeros((r, n_u)) if u0 is None else block("u0", u0, n_u)
    return np.concatenate([x, u, e], axis=1), e


def row_indices(rows: int | np.ndarray | None, k: int) -> np.ndarray:
    """The rows named by ``rows`` (an index, an index array or None for all ``k``) as an int64 array."""
    if rows is None:
        return np.arange(k)
    idx = np.atleast_1d(np.asarray(rows))
    if idx.ndim != 1 or idx.dtype.kind not in "iu" or (idx.size and (idx.min() < 0 or idx.max() >= k)):
        raise ConfigError(f"rows: expected indices in [0, {k}) but found {rows!r}")
    return idx.astype(np.int64)


def sort_by_topology(masks: np.ndarray, n_topologies: int) -> tuple[np.ndarray | None, Spans]:
    """Rows sorted by topology: ``(order, spans)``; ``order`` is None when every row has the same one."""
    r = masks.size
    if r == 0:
        return None, []
    first = int(masks[0])
    if (masks == first).all():
        return None, [(first, 0, r)]
    # a stable sort of small integers is a radix sort: int16 keys when the masks fit
    key = masks.astype(np.int16) if n_topologies <= 1 << 15 else masks
    order = np.argsort(key, kind="stable")
    counts = np.bincount(masks, minlength=n_topologies).tolist()
    spans = []
    a = 0
    for mask, c in enumerate(counts):
        if c:
            spans.append((mask, a, a + c))
            a += c
    return order, spans


def topology_groups(order: np.ndarray | None, spans: Spans) -> list[tuple[int, np.ndarray | None]]:
    """``(mask, row positions)`` per topology present; the positions are None when there is one."""
    if order is None:
        return [(mask, None) for mask, _, _ in spans]
    return [(mask, order[a:b]) for mask, a, b in spans]


def closed_form_period(z0: np.ndarray, order: np.ndarray | None, spans: Spans, fused: np.ndarray, out_w: int):
    """A full undisturbed period of many rows.

    ``z0`` is ``(R, n + 1)``, the rows' ``[ξ; 1]``; ``fused[mask]`` is
    ``[Φᵀ | G_x | G_e | readout]`` on ``z`` (``(n + 1, 3n + out_w)``). One
    product per topology over the rows sorted by topology, the quadratic forms
    on the sorted rows, one scatter back. Returns ``ξ_T, J_x, J_e, ‖ξ_T‖², outputs``.
    """
    n = z0.shape[1] - 1
    r = z0.shape[0]
    if order is None:
        zs = z0
        y = z0 @ fused[spans[0][0]]
    else:
        zs = np.take(z0, order, axis=0)
        y = np.empty((r, fused.shape[2]))
        for mask, a, b in spans:
            np.matmul(zs[a:b], fused[mask], out=y[a:b])
    xs = zs[:, :n]
    jx = np.einsum("ki,ki->k", y[:, n : 2 * n], xs)
    je = np.einsum("ki,ki->k", y[:, 2 * n : 3 * n], xs)
    norm2 = np.einsum("ki,ki->k", y[:, :n], y[:, :n])
    if order is None:
        return y[:, :n], jx, je, norm2, (y[:, 3 * n :] if out_w else None)
    xi = np.empty((r, n))
    xi[order] = y[:, :n]
    outputs = None
    if out_w:
        outputs = np.empty((r, out_w))
        outputs[order] = y[:, 3 * n :]
    # the three per-row numbers back in the rows' order: gathers by the inverse permutation
    inv = np.empty(r, dtype=np.int64)
    inv[order] = np.arange(r)
    return xi, jx[inv], je[inv], norm2[inv], outputs


def check_disturbance(dist, r: int, steps: int, n_x: int, n_y: int) -> None:
    """Raise unless every input of ``dist`` (a `coalenv.core.Disturbance`) has the shape of ``r`` rows and ``steps``."""
    inputs = (("leader", dist.leader, None), ("process", dist.process, n_x), ("measurement", dist.measurement, n_y))
    for name, arr, width in inputs:
        if arr is None:
            continue
        want = (r, steps) if width is None else (r, steps, width)
        if np.shape(arr) != want:
            raise ConfigError(f"disturbance.{name}: expected shape {want} but found {np.shape(arr)}")


def plant_steps(xi, groups, dist, steps: int, record: bool, amat_t, gain_l_t, stage_weights, b0, n_x: int):
    """Plant step by plant step: ``ξ(k+1) = 𝔸_Λ ξ(k)`` plus the disturbance's effect.

    The leader acceleration and process noise move ``x`` and, unseen by the
    observer, ``e`` the other way; measurement noise enters ``x̂`` (so ``e``)
    through ``L_Λ``. ``amat_t[mask]`` is ``𝔸_Λᵀ`` and ``gain_l_t[mask]``
    ``L_Λᵀ``. Returns the final ``ξ``, the stage cost summed per variable of
    ``ξ`` ``(R, 7N)`` and, with ``record``, the trajectory of the stages.
    """
    r, n = xi.shape
    n_xu = n - n_x
    acc = np.zeros_like(xi)
    traj = np.empty((r, steps, n)) if record else None
    xi = xi.copy()
    for j in range(steps):
        if record:
            traj[:, j] = xi
        acc += stage_weights * xi * xi
        nxt = np.empty_like(xi)
        for mask, sel in groups:
            s = slice(None) if sel is None else sel
            nxt[s] = xi[s] @ amat_t[mask]
            if dist is not None and dist.measurement is not None:
                nxt[s, n_xu:] += dist.measurement[s, j] @ gain_l_t[mask]
        if dist is not None:
            d = dist.leader[:, j, None] * b0[None, :]
            if dist.process is not None:
                d = d + dist.process[:, j]
            nxt[:, :n_x] += d
            nxt[:, n_xu:] -= d
        xi = nxt
    return xi, acc, traj


def affine_readout(z: np.ndarray, groups, readout: np.ndarray) -> np.ndarray:
    """``z @ readout[mask]`` of every row: ``z`` the rows' ``[ξ; 1]``, ``readout`` of shape ``(M, n + 1, E)``."""
    out = np.empty((z.shape[0], readout.shape[2]))
    for mask, sel in groups:
        if sel is None:
            np.matmul(z, readout[mask], out=out)
        else:
            out[sel] = z[sel] @ readout[mask]
    return out


def with_one(xi: np.ndarray) -> np.ndarray:
    """``[ξ; 1]`` of every row of ``xi`` ``(R, n)``."""
    z = np.empty((xi.shape[0], xi.shape[1] + 1))
    z[:, :-1] = xi
    z[:, -1] = 1.0
    return z


def rho_steps(rho: np.ndarray, beta: np.ndarray, sigma: np.ndarray, steps: int, record: bool):
    """``ρ ← β ρ + σ`` for ``steps`` plant steps, and with ``record`` its value at every step."""
    rec = np.empty((rho.size, steps)) if record else None
    for j in range(steps):
        if record:
            rec[:, j] = rho
        rho = beta * rho + sigma
    return rho, rec


__all__ = [
    "Spans",
    "affine_readout",
    "affine_readout_map",
    "batch_matrices",
    "car_cost_matrices",
    "check_disturbance",
    "closed_form_period",
    "initial_rows",
    "period_matrices",
    "plant_steps",
    "rho_steps",
    "row_indices",
    "sort_by_topology",
    "topology_groups",
    "with_one",
]
