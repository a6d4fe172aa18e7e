"""The paper's topology switching rule (section 5.3, Algorithm lines 10-15).

Every ``T`` steps the agents share ``x̂`` and ``u`` over the whole network and
score each certified topology Λ by

    r_Λ = max_{x ∈ box(E(𝐏, x̂, ρ))} ξᵀ P_Λ ξ + κ c |Λ|,   ξ = [x; u; x̂ - x],

where the box has half-widths ``sqrt(ρ (𝐏⁻¹)_jj)``; the topology with the
smallest ``r_Λ`` is kept (ties keep the current one).

The maximum of the convex quadratic is attained at one of the ``2^(3N)``
box vertices.  Writing ``x = x̂ + D s`` with signs ``s ∈ {±1}^(3N)``,

    ξᵀPξ = c + 2 gᵀ D s + sᵀ D H D s,  g = Mᵀ P ξ0,  H = Mᵀ P M,  M = [I; 0; -I],

and splitting ``s = [s1; s2]`` the value is ``c + t1[a] + t2[b] + C[a, b]``
with two small tables and one cross table ``C = 2 S1 H12 S2ᵀ``: exact, with
``2^(n/2)`` rows instead of ``2^n`` (SPEC §3).
"""

from __future__ import annotations

import itertools

import numpy as np

from .gains import GainTable
from .model import observer_matrix
from .topology import n_links_on

#: Largest state dimension the exact vertex enumeration accepts (N = 6).
MAX_BOX_STATES = 18


def sign_table(n: int) -> np.ndarray:
    """All ``2^n`` sign vectors, shape ``(2^n, n)``."""
    if n == 0:
        return np.zeros((1, 0))
    return np.array(list(itertools.product((1.0, -1.0), repeat=n)))


class SwitchingRule:
    """Scores every topology of a `GainTable` from what the agents know.

    Parameters
    ----------
    table : GainTable
        Certified gains; only the topologies in it are candidates.
    """

    def __init__(self, table: GainTable) -> None:
        cfg = table.config
        self.config = cfg
        self.table = table
        self.masks = np.array(table.masks, dtype=np.int64)
        nx, nu = cfg.n_x, cfg.n_u
        if nx > MAX_BOX_STATES:
            raise ValueError(
                f"box vertex maximum: expected at most {MAX_BOX_STATES} states (N <= 6) "
                f"but found {nx}; use the ellipsoid method for longer platoons"
            )
        self.n_x = nx
        self.n_u = nu
        p = np.stack([table[m].P for m in self.masks])  # (K, nξ, nξ)
        m_sel = np.vstack([np.eye(nx), np.zeros((nu, nx)), -np.eye(nx)])  # (nξ, nx)
        self._p = p
        self._pm = p @ m_sel  # (K, nξ, nx)
        self._h = np.einsum("ij,kjl->kil", m_sel.T, self._pm)  # Mᵀ P M, (K, nx, nx)
        self.comm = np.array([cfg.kappa_steps * cfg.link_cost * n_links_on(int(m)) for m in self.masks])
        self._d = np.sqrt(np.diag(np.linalg.inv(observer_matrix(cfg))))
        n1 = nx // 2
        self._n1 = n1
        self._s1 = sign_table(n1)
        self._s2 = sign_table(nx - n1)
        self._o1 = np.einsum("ai,aj->aij", self._s1, self._s1).reshape(len(self._s1), -1)
        self._o2 = np.einsum("ai,aj->aij", self._s2, self._s2).reshape(len(self._s2), -1)

    def half_widths(self, rho: float | np.ndarray) -> np.ndarray:
        """Half-widths ``sqrt(ρ (𝐏⁻¹)_jj)`` of the box around ``E(𝐏, x̂, ρ)``.

        A scalar ``ρ`` gives shape ``(3N,)``; one ``ρ`` per topology ``(K,)``
        gives ``(K, 3N)``.
        """
        r = np.asarray(rho, dtype=float)
        if not np.all(np.isfinite(r)) or np.any(r < 0):
            raise ValueError(f"rho: expected finite values >= 0 but found {rho!r}")
        return np.sqrt(r)[..., None] * self._d

    def worst_case(self, xhat: np.ndarray, u: np.ndarray, rho: float | np.ndarray) -> np.ndarray:
        """``max ξᵀ P_Λ ξ`` over the box vertices, for every topology; shape ``(K,)``.

        ``rho`` is the agents' bound (a scalar), or one bound per topology
        (shape ``(K,)``, the paper's per-candidate bookkeeping).
        """
        xi0 = np.concatenate([xhat, u, np.zeros(self.n_x)])
        pxi = self._p @ xi0  # (K, nξ)
        c = pxi @ xi0  # (K,)
        g = np.einsum("kij,i->kj", self._pm, xi0)  # (K, nx)
        hw = self.half_widths(rho)
        gd = g * hw
        hd = self._h * (hw[..., :, None] * hw[..., None, :])
        n1 = self._n1
        k = len(self.masks)
        t1 = 2.0 * gd[:, :n1] @ self._s1.T + hd[:, :n1, :n1].reshape(k, -1) @ self._o1.T
        t2 = 2.0 * gd[:, n1:] @ self._s2.T + hd[:, n1:, n1:].reshape(k, -1) @ self._o2.T
        cross = 2.0 * (self._s1 @ hd[:, :n1, n1:]) @ self._s2.T  # (K, 2^n1, 2^n2)
        total = cross + t1[:, :, None] + t2[:, None, :]
        return c + total.reshape(k, -1).max(axis=1)

    def costs(self, xhat: np.ndarray, u: np.ndarray, rho: float | np.ndarray) -> np.ndarray:
        """``r_Λ`` of every topology in ``self.masks``."""
        return self.worst_case(xhat, u, rho) + self.comm

    def choose(self, xhat: np.ndarray, u: np.ndarray, rho: float | np.ndarray, current: int) -> int:
        """The topology with the smallest ``r_Λ``; a tie keeps ``current``."""
        r = self.costs(xhat, u, rho)
        best = int(np.argmin(r))
        cur = np.flatnonzero(self.masks == current)
        if cur.size and r[cur[0]] <= r[best]:
            return int(current)
        return int(self.masks[best])


def worst_case_bruteforce(p: np.ndarray, xhat: np.ndarray, u: np.ndarray, hw: np.ndarray) -> float:
    """Reference: evaluate ``ξᵀPξ`` at all ``2^(3N)`` vertices (slow)."""
    nx = xhat.size
    s = sign_table(nx)
    x = xhat[None, :] + s * hw[None, :]
    xi = np.hstack([x, np.broadcast_to(u, (len(s), u.size)), xhat[None, :] - x])
    return float(np.einsum("vi,ij,vj->v", xi, p, xi).max())
