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
``2^(n/2)`` rows instead of ``2^n``.

The box has ``2^(3N)`` vertices, so beyond N = 6 (`MAX_BOX_STATES`) the
rule can instead take the exact maximum over the ellipsoid itself
(``method="ellipsoid"``): with ``δ = x - x̂ = sqrt(ρ) T z``, ``T Tᵀ = 𝐏⁻¹``,
the problem is ``max_{‖z‖ ≤ 1} c + 2 bᵀz + zᵀ D z``, a trust-region
subproblem.  The eigenvectors of ``Tᵀ H T`` do not depend on ``x̂``, ``u``
or ``ρ``; they are computed once per topology (O(n³)), and each decision
solves the secular equation for the dual ``min_{t > μ_max} t + Σ b_i²/(t - μ_i)``
by a safeguarded Newton iteration in O(n²).  The ellipsoid lies inside
the box, so this bound is never above the box's and keeps the same
guarantee (``x ∈ E(𝐏, x̂, ρ)``).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from .errors import ConfigError, ConfigTypeError
from .gains import GainTable
from .model import observer_matrix
from .topology import n_links_on

#: Largest state dimension the exact vertex enumeration accepts (N = 6).
MAX_BOX_STATES = 18
#: Worst-case methods of `SwitchingRule`; ``"auto"`` = box up to N = 6, else ellipsoid.
WORST_CASE_METHODS = ("auto", "box", "ellipsoid")
#: Most Newton iterations of the secular equation (measured: 4-5 reach round-off).
_SECULAR_ITERS = 30
#: Stop when every Newton step is below this, relative to the problem's scale
#: (convergence is quadratic: the next step would be ~ its square).
_SECULAR_STEP_TOL = 1e-12


def _check_rho(rho: float | np.ndarray) -> np.ndarray:
    r = np.asarray(rho, dtype=float)
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise ConfigError(f"rho: expected finite values >= 0 but found {rho!r}")
    return r


def resolve_method(method: str, n_x: int) -> str:
    """``"box"`` or ``"ellipsoid"`` for ``method`` at state dimension ``n_x``; errors name the fix."""
    if method not in WORST_CASE_METHODS:
        raise ConfigError(f"worst_case: expected one of {WORST_CASE_METHODS} but found {method!r}")
    if method == "auto":
        return "box" if n_x <= MAX_BOX_STATES else "ellipsoid"
    if method == "box" and n_x > MAX_BOX_STATES:
        raise ConfigError(
            f"worst_case='box': the box has 2^{n_x} vertices; the exact enumeration accepts at most "
            f"{MAX_BOX_STATES} states (N <= 6) but found {n_x} (N = {n_x // 3}); "
            "use worst_case='ellipsoid' (the exact maximum over the ellipsoid, a tighter bound)"
        )
    return method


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

    def __init__(self, table: GainTable, method: str = "auto") -> None:
        cfg = table.config
        self.config = cfg
        self.table = table
        self.masks = np.array(table.masks, dtype=np.int64)
        nx, nu = cfg.n_x, cfg.n_u
        self.method = resolve_method(method, nx)
        self.n_x = nx
        self.n_u = nu
        p = np.stack([table[m].P for m in self.masks])  # (K, nξ, nξ)
        m_sel = np.vstack([np.eye(nx), np.zeros((nu, nx)), -np.eye(nx)])  # (nξ, nx)
        self._p = p
        self._pm = p @ m_sel  # (K, nξ, nx)
        self._h = np.einsum("ij,kjl->kil", m_sel.T, self._pm)  # Mᵀ P M, (K, nx, nx)
        self.comm = np.array([cfg.kappa_steps * cfg.link_cost * n_links_on(int(m)) for m in self.masks])
        pbold = observer_matrix(cfg)
        self._d = np.sqrt(np.diag(np.linalg.inv(pbold)))
        if self.method == "box":
            n1 = nx // 2
            self._n1 = n1
            self._s1 = sign_table(n1)
            self._s2 = sign_table(nx - n1)
            self._o1 = np.einsum("ai,aj->aij", self._s1, self._s1).reshape(len(self._s1), -1)
            self._o2 = np.einsum("ai,aj->aij", self._s2, self._s2).reshape(len(self._s2), -1)
        else:
            # T with T Tᵀ = 𝐏⁻¹ (T = L⁻ᵀ for 𝐏 = L Lᵀ): δ = sqrt(ρ) T z maps the unit ball onto E
            t_mat = np.linalg.inv(np.linalg.cholesky(pbold)).T
            h_t = np.einsum("ji,kjl,lm->kim", t_mat, self._h, t_mat)
            mu, vec = np.linalg.eigh(0.5 * (h_t + h_t.transpose(0, 2, 1)))  # ascending
            self._mu = np.maximum(mu[:, ::-1], 0.0)  # descending, (K, nx); H ⪰ 0
            vt = vec[:, :, ::-1].transpose(0, 2, 1)  # rows = eigenvectors
            # b / sqrt(ρ) = Vᵀ Tᵀ Mᵀ P [x̂; u; 0] = G [x̂; u]
            self._g = np.einsum("kij,jl,klm->kim", vt, t_mat.T, self._pm.transpose(0, 2, 1)[:, :, : nx + nu])
            self._p11 = np.ascontiguousarray(p[:, : nx + nu, : nx + nu])

    def half_widths(self, rho: float | np.ndarray) -> np.ndarray:
        """Half-widths ``sqrt(ρ (𝐏⁻¹)_jj)`` of the box around ``E(𝐏, x̂, ρ)``.

        A scalar ``ρ`` gives shape ``(3N,)``; one ``ρ`` per topology ``(K,)``
        gives ``(K, 3N)``.
        """
        return np.sqrt(_check_rho(rho))[..., None] * self._d

    def worst_case(self, xhat: np.ndarray, u: np.ndarray, rho: float | np.ndarray) -> np.ndarray:
        """``max ξᵀ P_Λ ξ`` over the box vertices or the ellipsoid, for every topology; ``(K,)``.

        ``rho`` is the agents' bound (a scalar), or one bound per topology
        (shape ``(K,)``, the paper's per-candidate bookkeeping).
        """
        if self.method == "ellipsoid":
            return self._worst_case_ellipsoid(xhat, u, rho)[0]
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

    def _worst_case_ellipsoid(self, xhat, u, rho) -> tuple[np.ndarray, np.ndarray]:
        """``(upper, lower)``: the dual value at the Newton iterate and the primal value at a feasible point.

        Both bound the exact maximum (``lower ≤ max ≤ upper``); their gap is
        at round-off when the iteration has converged.
        """
        r = _check_rho(rho)
        k = len(self.masks)
        if r.shape not in ((), (k,)):
            raise ConfigError(f"rho: expected a scalar or one value per topology, shape ({k},), but found {r.shape}")
        r = np.broadcast_to(r, (k,))
        w = np.concatenate([xhat, u])
        c = np.einsum("i,kij,j->k", w, self._p11, w)
        b = np.sqrt(r)[:, None] * (self._g @ w)  # (K, nx)
        mu = r[:, None] * self._mu  # (K, nx), descending
        # Solve in units of a power of two near max(μ_max, max|b_i|): b² and d³ below would overflow
        # beyond ‖b‖ ~ 1e100; scaling by a power of two is exact, so every quantity is the unscaled
        # one times that power (the same bits where the unscaled one was finite).
        big = np.maximum(mu[:, 0], np.abs(b).max(axis=1))
        unit = np.ldexp(1.0, np.frexp(np.where(big > 0.0, big, 1.0))[1])
        b = b / unit[:, None]
        mu = mu / unit[:, None]
        b2 = b * b
        scale = np.maximum(mu[:, 0], np.sqrt(b2.sum(axis=1)))
        live = scale > 0.0  # ρ = 0 or a zero certificate: the maximum is c
        scale = np.where(live, scale, 1.0)
        # t0 = μ_max + |b_1| <= t*: that term alone makes ‖y(t0)‖ >= 1 (left of the root)
        t_lo = mu[:, 0] + np.maximum(np.abs(b[:, 0]), 1e-13 * scale)
        t = t_lo.copy()
        for _ in range(_SECULAR_ITERS):
            d = t[:, None] - mu
            q2 = (b2 / (d * d)).sum(axis=1)
            q3 = (b2 / (d * d * d)).sum(axis=1)
            s_norm = np.sqrt(q2)
            step = np.where(q3 > 0.0, s_norm * s_norm * (s_norm - 1.0) / np.where(q3 > 0.0, q3, 1.0), 0.0)
            t_new = np.maximum(t + step, t_lo)  # ψ is concave: Newton from the left stays left
            if np.all(np.abs(t_new - t) <= _SECULAR_STEP_TOL * scale):
                t = t_new
                break
            t = t_new
        d = t[:, None] - mu
        upper = c + unit * t + unit * (b2 / d).sum(axis=1)
        y = b / d
        ny = np.linalg.norm(y, axis=1)
        y = y / np.where(ny > 1.0, ny, 1.0)[:, None]  # feasible point
        # (near-)hard case: ‖y‖ < 1 at t ≈ μ_max; the rest of the ball goes along the top eigenvector
        rest = np.sqrt(np.maximum(0.0, 1.0 - (y * y).sum(axis=1)))
        y[:, 0] += np.where(b[:, 0] >= 0.0, 1.0, -1.0) * rest
        lower = c + unit * (2.0 * (b * y).sum(axis=1)) + unit * (mu * y * y).sum(axis=1)
        upper = np.where(live, upper, c)
        lower = np.where(live, lower, c)
        # at convergence both agree to round-off; never report less than a point actually reached
        return np.maximum(upper, lower), lower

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


def check_budget(value: object, name: str = "shield_budget") -> float:
    """``value`` as a certificate budget ``B``: a number ``>= 0``; ``inf`` (no certificate) is allowed.

    Raises `ConfigTypeError` for a bool or a non-number and `ConfigError`
    for a negative value or NaN; the message names ``name``.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigTypeError(f"{name}: expected a number >= 0 (or inf) but found {value!r}")
    b = float(value)
    if not b >= 0.0:  # also NaN
        raise ConfigError(f"{name}: expected a number >= 0 (or inf) but found {value!r}")
    return b


def budget_allows(r_now: float, r_new: float, spent: float, budget: float, r0: float) -> tuple[bool, float]:
    """The budgeted switching condition: ``(allowed, new_spent)`` for one decision.

    The paper's condition admits a topology only when its index does not
    exceed the current one's, ``r_new <= r_now``. The budgeted condition also
    admits an increase ``r_new - r_now > 0`` as long as the increases admitted
    so far (``spent``) plus this one stay within ``budget * r0``, where ``r0``
    is the current topology's index at the episode's start (``r(0)``):

    - ``r_new <= r_now``: allowed, ``spent`` unchanged (this branch alone is
      the paper's rule, so ``budget = 0`` is that rule exactly);
    - ``spent + (r_new - r_now) <= budget * r0`` with ``r_new`` finite:
      allowed, ``new_spent = spent + (r_new - r_now)``;
    - otherwise refused, ``spent`` unchanged.

    ``budget = inf`` admits every finite ``r_new``: no certificate constraint
    (``new_spent`` still adds up the increases). A NaN or infinite ``r_new`` (a
    dropped topology) is never admitted by the budget. Once ``spent`` reaches
    ``budget * r0`` only the paper's rule admits. What this guarantees is
    derived in ``docs/certificate_budget.md``.
    """
    if r_new <= r_now:
        return True, spent
    if not math.isfinite(r_new):
        return False, spent

    if budget == math.inf:
        return True, spent + (r_new - r_now)
    new_spent = spent + (r_new - r_now)
    if new_spent <= budget * r0:
        return True, new_spent
    return False, spent


def budget_allows_batch(r_now, r_new, spent, cap):
    """`budget_allows` for arrays (one decision per entry, broadcast), with ``cap = budget * r0``
    (``inf`` for an infinite budget): ``(allowed, new_spent)``, the same rule entry by entry."""
    r_new = np.asarray(r_new, dtype=float)
    inc = r_new - r_now
    ok = (r_new <= r_now) | (np.isfinite(r_new) & (spent + inc <= cap))
    return ok, np.where(ok, spent + np.maximum(inc, 0.0), spent)


def worst_case_ellipsoid_reference(
    p: np.ndarray, xhat: np.ndarray, u: np.ndarray, pbold: np.ndarray, rho: float
) -> float:
    """Slow reference for the ellipsoid maximum: the S-lemma SDP, solved by cvxpy with Clarabel.

    ``max f(δ)`` over ``δᵀ𝐏δ <= ρ`` equals ``min γ`` over ``λ >= 0`` with
    ``[[γ - c - λρ, -gᵀ], [-g, λ𝐏 - H]] ⪰ 0`` (lossless for one quadratic
    constraint); an independent path from the secular-equation solver.
    """
    import cvxpy as cp

    nx = xhat.size
    m_sel = np.vstack([np.eye(nx), np.zeros((u.size, nx)), -np.eye(nx)])
    xi0 = np.concatenate([xhat, u, np.zeros(nx)])
    c = float(xi0 @ p @ xi0)
    g = m_sel.T @ p @ xi0
    h = m_sel.T @ p @ m_sel
    s = max(1.0, abs(c))  # solve in units of c
    gam = cp.Variable()
    lam = cp.Variable(nonneg=True)
    top = cp.reshape(gam - (c + lam * rho) / s, (1, 1), order="C")
    mat = cp.bmat([[top, -g[None, :] / s], [-g[:, None] / s, (lam * pbold - h) / s]])
    prob = cp.Problem(cp.Minimize(gam), [0.5 * (mat + mat.T) >> 0])
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return float(gam.value) * s


def worst_case_bruteforce(p: np.ndarray, xhat: np.ndarray, u: np.ndarray, hw: np.ndarray) -> float:
    """Reference: evaluate ``ξᵀPξ`` at all ``2^(3N)`` vertices (slow)."""
    nx = xhat.size
    s = sign_table(nx)
    x = xhat[None, :] + s * hw[None, :]
    xi = np.hstack([x, np.broadcast_to(u, (len(s), u.size)), xhat[None, :] - x])
    return float(np.einsum("vi,ij,vj->v", xi, p, xi).max())
