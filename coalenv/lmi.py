"""A small LMI modelling layer that talks to Clarabel directly.

The design problems are tiny (matrices of size 25 to 48) but cvxpy's
canonicalisation of structured symmetric variables dominated their cost
(about 2 minutes for 8 topologies).  Here every matrix expression is kept
as a dense affine map ``F(v) = F0 + sum_k v_k F_k`` stored as an array of
shape ``(rows, cols, 1 + n_vars)``, and each LMI goes to Clarabel as one
PSD-triangle cone.  Structured variables only own the entries their mask
allows, so entries outside ``M_Λ`` are exact zeros by construction.

`solve` holds the one solver-status policy of the project (`status_ok`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp


class Affine:
    """Affine matrix expression; ``data[..., 0]`` is the constant part."""

    __slots__ = ("data",)
    __array_ufunc__ = None  # make `ndarray @ Affine` call Affine.__rmatmul__

    def __init__(self, data: np.ndarray) -> None:
        self.data = data

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape[0], self.data.shape[1]

    @property
    def T(self) -> Affine:  # noqa: N802 - math name
        return Affine(self.data.transpose(1, 0, 2))

    def __add__(self, other: Affine) -> Affine:
        return Affine(self.data + other.data)

    def __sub__(self, other: Affine) -> Affine:
        return Affine(self.data - other.data)

    def __neg__(self) -> Affine:
        return Affine(-self.data)

    def __mul__(self, s: float) -> Affine:
        return Affine(self.data * s)

    __rmul__ = __mul__

    def __rmatmul__(self, m: np.ndarray) -> Affine:
        return Affine(np.einsum("ij,jkv->ikv", m, self.data, optimize=True))

    def __matmul__(self, m: np.ndarray) -> Affine:
        return Affine(np.einsum("ijv,jk->ikv", self.data, m, optimize=True))

    def value(self, v: np.ndarray) -> np.ndarray:
        return self.data[..., 0] + self.data[..., 1:] @ v

    def trace(self) -> Affine:
        """``trace(self)`` as a 1x1 expression."""
        n = min(self.shape)
        return Affine(self.data[np.arange(n), np.arange(n), :].sum(axis=0)[None, None, :])

    def times(self, m: np.ndarray) -> Affine:
        """``self * m`` for a 1x1 expression ``self`` and a constant matrix ``m``."""
        if self.shape != (1, 1):
            raise ValueError(f"times: expected a 1x1 expression but found {self.shape}")
        return Affine(np.asarray(m, dtype=float)[:, :, None] * self.data[0, 0][None, None, :])


@dataclass
class Problem:
    """Minimise ``c·v`` subject to LMIs and scalar inequalities (Clarabel)."""

    n_vars: int = 0
    _frozen: bool = False
    _psd: list[Affine] = field(default_factory=list)
    _nonneg: list[Affine] = field(default_factory=list)
    _objective: Affine | None = None

    # ----------------------------------------------------------- variables
    def _new(self, k: int) -> int:
        if self._frozen:
            raise RuntimeError("declare every variable before building expressions")
        start = self.n_vars
        self.n_vars += k
        return start

    def symmetric(self, mask: np.ndarray) -> _Var:
        """A symmetric matrix variable whose entries outside ``mask`` are zero."""
        mask = np.asarray(mask, dtype=bool)
        iu = [(i, j) for j in range(mask.shape[0]) for i in range(j + 1) if mask[i, j]]
        return _Var(self, self._new(len(iu)), mask.shape, iu, symmetric=True)

    def matrix(self, mask: np.ndarray) -> _Var:
        """A general matrix variable whose entries outside ``mask`` are zero."""
        mask = np.asarray(mask, dtype=bool)
        idx = [(i, j) for i in range(mask.shape[0]) for j in range(mask.shape[1]) if mask[i, j]]
        return _Var(self, self._new(len(idx)), mask.shape, idx, symmetric=False)

    def scalar(self) -> _Var:
        return self.matrix(np.ones((1, 1), dtype=bool))

    def const(self, m: np.ndarray | float) -> Affine:
        m = np.atleast_2d(np.asarray(m, dtype=float))
        self._frozen = True
        d = np.zeros(m.shape + (1 + self.n_vars,))
        d[..., 0] = m
        return Affine(d)

    def zeros(self, rows: int, cols: int) -> Affine:
        return self.const(np.zeros((rows, cols)))

    def block(self, rows: list[list[Affine | np.ndarray | None]]) -> Affine:
        """Assemble a block matrix; ``None`` is a zero block sized by its neighbours."""
        heights = []
        for r in rows:
            h = [b.shape[0] for b in r if b is not None]
            heights.append(h[0])
        widths = []
        for c in range(len(rows[0])):
            w = [r[c].shape[1] for r in rows if r[c] is not None]
            widths.append(w[0])
        out = np.zeros((sum(heights), sum(widths), 1 + self.n_vars))
        r0 = 0
        for r, h in zip(rows, heights):
            c0 = 0
            for b, w in zip(r, widths):
                if b is not None:
                    a = b if isinstance(b, Affine) else self.const(b)
                    if a.shape != (h, w):
                        raise ValueError(f"block: expected shape {(h, w)} but found {a.shape}")
                    out[r0 : r0 + h, c0 : c0 + w] = a.data
                c0 += w
            r0 += h
        return Affine(out)

    # --------------------------------------------------------- constraints
    def psd(self, f: Affine, margin: float = 0.0) -> None:
        """``f ⪰ margin I``; ``f`` is symmetrised (cvxpy's ``>>`` pitfall avoided)."""
        n = f.shape[0]
        if f.shape != (n, n):
            raise ValueError(f"psd: expected a square expression but found {f.shape}")
        d = 0.5 * (f.data + f.data.transpose(1, 0, 2))
        if margin:
            d = d.copy()
            d[np.arange(n), np.arange(n), 0] -= margin
        self._psd.append(Affine(d))

    def nonneg(self, f: Affine) -> None:
        """Every entry of ``f`` is ``>= 0``."""
        self._nonneg.append(f)

    def minimize(self, f: Affine) -> None:
        if f.shape != (1, 1):
            raise ValueError("minimize: expected a scalar expression")
        self._objective = f

    # ---------------------------------------------------------------- solve
    def solve(self, tol: float = 1e-9, max_iter: int = 200, **overrides: object) -> SolveResult:
        """Solve with Clarabel; on a status `status_ok` rejects, retry once per fallback.

        The fallbacks (`FALLBACK_SETTINGS`) change only how Clarabel factors
        the problem, never the problem; the status string then records every
        try, e.g. ``"NumericalError (retry: Solved)"``.
        """
        res = self._solve_once(tol, max_iter, overrides)
        tries = [res.status]
        total = res.time
        for fb in FALLBACK_SETTINGS:
            if res.ok:
                break
            res = self._solve_once(tol, max_iter, {**overrides, **fb})
            tries.append(res.status)
            total += res.time
        status = tries[0] + "".join(f" (retry: {t})" for t in tries[1:])
        return SolveResult(status=status, x=res.x, time=total, iterations=res.iterations, ok=res.ok)

    def _solve_once(self, tol: float, max_iter: int, overrides: dict) -> SolveResult:
        import clarabel

        nv = self.n_vars
        rows: list[np.ndarray] = []
        consts: list[np.ndarray] = []
        cones = []
        lin = [f.data.reshape(-1, 1 + nv) for f in self._nonneg]
        if lin:
            stack = np.concatenate(lin, axis=0)
            rows.append(stack[:, 1:])
            consts.append(stack[:, 0])
            cones.append(clarabel.NonnegativeConeT(stack.shape[0]))
        for f in self._psd:
            n = f.shape[0]
            iu_r, iu_c = _triu_colwise(n)
            scale = np.where(iu_r == iu_c, 1.0, np.sqrt(2.0))
            sv = f.data[iu_r, iu_c, :] * scale[:, None]
            rows.append(sv[:, 1:])
            consts.append(sv[:, 0])
            cones.append(clarabel.PSDTriangleConeT(n))
        # Clarabel: A v + s = b with s in K, and s = F0 + G v, so A = -G, b = F0.
        a_mat = sp.csc_matrix(-np.concatenate(rows, axis=0))
        b = np.concatenate(consts)
        q = np.zeros(nv)
        if self._objective is not None:
            q = self._objective.data[0, 0, 1:].copy()
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.max_iter = max_iter
        settings.tol_gap_abs = tol
        settings.tol_gap_rel = tol
        settings.tol_feas = tol
        settings.max_threads = 1
        for key, val in {**DEFAULT_SETTINGS, **overrides}.items():
            setattr(settings, key, val)
        t0 = time.perf_counter()
        solver = clarabel.DefaultSolver(sp.csc_matrix((nv, nv)), q, a_mat, b, cones, settings)
        try:
            sol = solver.solve()
        except BaseException as exc:  # Clarabel's Rust panics reach Python as pyo3's PanicException
            if type(exc).__name__ != "PanicException":
                raise
            why = " ".join(str(exc).split())
            return SolveResult(f"SolverPanic ({why})", np.full(nv, np.nan), time.perf_counter() - t0, 0, ok=False)
        elapsed = time.perf_counter() - t0
        status = str(sol.status)
        x = np.array(sol.x, dtype=float)
        return SolveResult(status, x, elapsed, int(sol.iterations), ok=status_ok(status))


#: Clarabel settings used for every design solve (measured, docs/choices.md):
#: a static regularisation of 1e-7 instead of 1e-8 lets the chordal
#: decomposition solve structured analysis LMIs that otherwise stop with
#: NumericalError.
DEFAULT_SETTINGS: dict[str, object] = {"static_regularization_constant": 1e-7}
#: Per-problem changes on top of `DEFAULT_SETTINGS` (measured on N = 6, docs/choices.md):
#: the controller LMI needs Clarabel's own static regularisation 1e-8 (with 1e-7,
#: 13 of 32 structured topologies failed the numpy check of Theorem 1, relative
#: λ_min down to -1e-3) and solves about twice as fast without the compact
#: chordal format (all links 5.5 s -> 2.8 s).  Turning equilibration off was
#: faster still but failed verification on 18 of 32.
STAGE_SETTINGS: dict[str, dict[str, object]] = {
    "controller": {"static_regularization_constant": 1e-8, "chordal_decomposition_compact": False},
    "observer": {},
    "analysis": {},
}


def stage_settings(stage: str) -> dict[str, object]:
    """The Clarabel overrides of one design problem (``controller``, ``observer``, ``analysis``)."""
    return dict(STAGE_SETTINGS[stage])


#: Tried in order when a solve ends with a status `status_ok` rejects.
FALLBACK_SETTINGS: tuple[dict[str, object], ...] = ({"chordal_decomposition_enable": False},)


def _triu_colwise(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Upper-triangle indices column by column (Clarabel's PSD-triangle order)."""
    r, c = [], []
    for j in range(n):
        for i in range(j + 1):
            r.append(i)
            c.append(j)
    return np.array(r), np.array(c)


class _Var:
    def __init__(self, prob: Problem, start: int, shape, idx, symmetric: bool) -> None:
        self.prob = prob
        self.start = start
        self.shape = shape
        self.idx = idx
        self.symmetric = symmetric

    def expr(self) -> Affine:
        p = self.prob
        p._frozen = True
        d = np.zeros(tuple(self.shape) + (1 + p.n_vars,))
        for k, (i, j) in enumerate(self.idx):
            d[i, j, 1 + self.start + k] = 1.0
            if self.symmetric:
                d[j, i, 1 + self.start + k] = 1.0
        return Affine(d)

    def value(self, v: np.ndarray) -> np.ndarray:
        out = np.zeros(self.shape)
        for k, (i, j) in enumerate(self.idx):
            out[i, j] = v[self.start + k]
            if self.symmetric:
                out[j, i] = v[self.start + k]
        return out


#: Clarabel statuses whose solution is taken to numpy verification.
ACCEPTED_STATUSES = ("Solved", "AlmostSolved")


@dataclass(frozen=True)
class SolveResult:
    """A solve's outcome: ``status`` records every try (``"NumericalError (retry: Solved)"``);
    ``ok`` is whether `status_ok` accepts the last one, whose solution ``x`` is."""

    status: str
    x: np.ndarray
    time: float
    iterations: int
    ok: bool


def status_ok(status: str) -> bool:
    """The project's one solver-status policy.

    ``Solved`` and ``AlmostSolved`` go on to numpy verification, which alone
    decides whether the gains are used; every other status (infeasible,
    iteration or time limit, numerical error, solver missing) drops the
    topology with that status as its reason.
    """
    return status in ACCEPTED_STATUSES
