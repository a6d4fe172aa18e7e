import numpy as np
import pytest

from coalenv import DesignOptions, PlatoonConfig
from coalenv.design import TopologyGains
from coalenv.gains import GainTable
from coalenv.switching import SwitchingRule, sign_table, worst_case_bruteforce


def _fake_table(cfg, rng, n_top=None):
    n_top = n_top or (1 << cfg.n_links)
    nxi = 7 * cfg.n_cars
    gains = {}
    for m in range(n_top):
        a = rng.normal(size=(nxi, nxi))
        p = a @ a.T + 0.1 * np.eye(nxi)
        z = np.zeros((1, 1))
        gains[m] = TopologyGains(m, z, z, z, p, z, 0.5, 0.0)
    return GainTable(cfg, DesignOptions(), gains)


@pytest.mark.parametrize("n_cars", [1, 2, 3, 4])
def test_split_enumeration_equals_brute_force(rng, n_cars):
    cfg = PlatoonConfig(n_cars=n_cars, observer_p_block=((2.0, 0.3, 0.0), (0.3, 1.0, 0.0), (0.0, 0.0, 0.5)))
    table = _fake_table(cfg, rng)
    rule = SwitchingRule(table)
    for _ in range(5):
        xhat = rng.normal(scale=3, size=cfg.n_x)
        u = rng.normal(size=cfg.n_u)
        rho = float(rng.uniform(0, 5))
        fast = rule.worst_case(xhat, u, rho)
        hw = np.sqrt(rho * np.diag(np.linalg.inv(np.kron(np.eye(n_cars), np.array(cfg.observer_p_block)))))
        brute = [worst_case_bruteforce(table[m].P, xhat, u, hw) for m in rule.masks]
        np.testing.assert_allclose(fast, brute, rtol=1e-12)


def test_worst_case_with_zero_rho_is_the_estimate_value(paper_table, rng):
    rule = SwitchingRule(paper_table)
    xhat, u = rng.normal(size=12), rng.normal(size=4)
    xi = np.concatenate([xhat, u, np.zeros(12)])
    expect = [xi @ paper_table[m].P @ xi for m in rule.masks]
    np.testing.assert_allclose(rule.worst_case(xhat, u, 0.0), expect, rtol=1e-12)


def test_worst_case_bounds_sampled_points(paper_table, rng):
    """The vertex maximum is never below any point of the box."""
    rule = SwitchingRule(paper_table)
    xhat, u, rho = rng.normal(size=12), rng.normal(size=4), 0.7
    hw = rule.half_widths(rho)
    wc = rule.worst_case(xhat, u, rho)
    for _ in range(200):
        d = rng.uniform(-1, 1, size=12) * hw
        xi = np.concatenate([xhat + d, u, -d])
        vals = np.array([xi @ paper_table[m].P @ xi for m in rule.masks])
        assert np.all(vals <= wc * (1 + 1e-12))


def test_choose_is_argmin_and_ties_keep_current(paper_table, rng):
    rule = SwitchingRule(paper_table)
    xhat, u = rng.normal(size=12), rng.normal(size=4)
    r = rule.costs(xhat, u, 1.0)
    best = int(rule.masks[np.argmin(r)])
    assert rule.choose(xhat, u, 1.0, current=best) == best
    assert rule.choose(xhat, u, 1.0, current=(best + 1) % 8) == best
    # at the origin with ρ = 0 every topology scores its link cost only
    r0 = rule.costs(np.zeros(12), np.zeros(4), 0.0)
    np.testing.assert_allclose(r0, [240.0 * bin(m).count("1") for m in rule.masks], atol=1e-9)
    assert rule.choose(np.zeros(12), np.zeros(4), 0.0, current=7) == 0
    tie = SwitchingRule(_fake_table(PlatoonConfig(n_cars=2, link_cost=0.0), rng))
    tie._p[:] = tie._p[0]
    tie._pm[:] = tie._pm[0]
    tie._h[:] = tie._h[0]
    assert tie.choose(np.ones(6), np.ones(2), 0.5, current=1) == 1


def test_sign_table():
    s = sign_table(3)
    assert s.shape == (8, 3) and len({tuple(r) for r in s}) == 8


def test_box_limit_suggests_ellipsoid(rng):
    cfg = PlatoonConfig(n_cars=7, links=[(1, 2)])
    table = _fake_table(cfg, rng)
    with pytest.raises(ValueError, match="worst_case='ellipsoid'"):
        SwitchingRule(table, method="box")
    assert SwitchingRule(table).method == "ellipsoid"  # auto beyond N = 6
    assert SwitchingRule(_fake_table(PlatoonConfig(n_cars=6, links=[(1, 2)]), rng)).method == "box"
    with pytest.raises(ValueError, match="expected one of"):
        SwitchingRule(table, method="sphere")


def test_per_topology_rho_equals_scalar_calls(paper_table, rng):
    rule = SwitchingRule(paper_table)
    xhat, u = rng.normal(size=12), rng.normal(size=4)
    rhos = rng.uniform(0, 3, size=len(rule.masks))
    vec = rule.worst_case(xhat, u, rhos)
    one = [rule.worst_case(xhat, u, r)[i] for i, r in enumerate(rhos)]
    np.testing.assert_allclose(vec, one, rtol=1e-13)


def test_negative_rho_is_an_error(paper_table):
    rule = SwitchingRule(paper_table)
    with pytest.raises(ValueError, match="rho: expected finite values >= 0"):
        rule.worst_case(np.zeros(12), np.zeros(4), -1e-3)
