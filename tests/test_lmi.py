from types import SimpleNamespace

import numpy as np
import pytest

from coalenv.lmi import Problem, status_ok


def test_psd_triangle_order_gives_lambda_max(rng):
    """min t s.t. t I - M ⪰ 0 is λ_max(M): a wrong svec order would miss it."""
    for n in (2, 3, 5):
        m = rng.normal(size=(n, n))
        m = m + m.T
        prob = Problem()
        t = prob.scalar()
        te = t.expr()
        prob.psd(te.times(np.eye(n)) - prob.const(m))
        prob.minimize(te)
        res = prob.solve()
        assert res.ok
        assert t.value(res.x)[0, 0] == pytest.approx(np.linalg.eigvalsh(m)[-1], rel=1e-7, abs=1e-8)


def test_scalar_lyapunov_boundary():
    """min p s.t. a² p - p ⪯ -q has the closed form p = q / (1 - a²)."""
    a, q = 0.9, 2.0
    prob = Problem()
    p = prob.scalar()
    pe = p.expr()
    prob.psd(-(a * a) * pe + pe - prob.const(q))
    prob.minimize(pe)
    res = prob.solve()
    assert p.value(res.x)[0, 0] == pytest.approx(q / (1 - a * a), rel=1e-7)


def test_structured_variable_zeros_are_exact(rng):
    mask = np.array([[1, 1, 0], [1, 1, 0], [0, 0, 1]], dtype=bool)
    target = rng.normal(size=(3, 3))
    target = target @ target.T + np.eye(3)
    prob = Problem()
    x = prob.symmetric(mask)
    xe = x.expr()
    prob.psd(xe - prob.const(target))  # X ⪰ target, X structured
    prob.minimize(xe.trace())
    res = prob.solve()
    xv = x.value(res.x)
    assert np.all(xv[~mask] == 0.0)
    assert np.linalg.eigvalsh(xv - target)[0] > -1e-7


def test_infeasible_status_is_not_ok():
    prob = Problem()
    t = prob.scalar()
    te = t.expr()
    prob.nonneg(te - prob.const(1.0))
    prob.nonneg(prob.const(-1.0) - te)
    prob.minimize(te)
    res = prob.solve()
    assert not res.ok and "Infeasible" in res.status
    assert status_ok("Solved") and status_ok("AlmostSolved") and not status_ok("MaxIterations")


class _FakeSolver:
    """Stands in for clarabel.DefaultSolver: one scripted outcome per try (a status, or an exception)."""

    script: list = []

    def __init__(self, p, q, a, b, cones, settings) -> None:
        self.n = q.size

    def solve(self):
        outcome = _FakeSolver.script.pop(0)
        if isinstance(outcome, BaseException):
            raise outcome
        return SimpleNamespace(status=outcome, x=np.ones(self.n), iterations=3)


class PanicException(BaseException):
    """Named as pyo3's exception for a Rust panic, which `Problem.solve` turns into a status."""


def _scripted_solve(monkeypatch, script):
    import clarabel

    monkeypatch.setattr(clarabel, "DefaultSolver", _FakeSolver)
    monkeypatch.setattr(_FakeSolver, "script", list(script))
    prob = Problem()
    t = prob.scalar()
    prob.nonneg(t.expr())
    prob.minimize(t.expr())
    return prob.solve()


def test_ok_is_the_last_tries_verdict_not_read_back_from_the_status(monkeypatch):
    res = _scripted_solve(monkeypatch, ["NumericalError", "Solved"])
    assert res.ok and res.status == "NumericalError (retry: Solved)" and res.iterations == 3
    res = _scripted_solve(monkeypatch, ["Solved"])
    assert res.ok and res.status == "Solved"
    # a panic whose message reads like an accepted retry is still a failure
    panic = PanicException("index out of bounds (retry: Solved)")
    res = _scripted_solve(monkeypatch, [panic, panic])
    assert res.status == (
        "SolverPanic (index out of bounds (retry: Solved)) (retry: SolverPanic (index out of bounds (retry: Solved)))"
    )
    assert not res.ok and np.all(np.isnan(res.x))
