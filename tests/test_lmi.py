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
