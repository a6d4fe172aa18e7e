"""The exact worst case over the ellipsoid E(𝐏, x̂, ρ) (trust-region subproblem)."""

import numpy as np
import pytest

from coalenv import DesignOptions, PlatoonConfig
from coalenv.design import TopologyGains
from coalenv.gains import GainTable
from coalenv.model import observer_matrix
from coalenv.switching import SwitchingRule, worst_case_ellipsoid_reference

PBLOCK = ((2.0, 0.3, 0.0), (0.3, 1.0, 0.1), (0.0, 0.1, 0.5))


def _fake_table(cfg, rng):
    nxi = 7 * cfg.n_cars
    gains = {}
    for m in range(1 << cfg.n_links):
        a = rng.normal(size=(nxi, nxi))
        z = np.zeros((1, 1))
        gains[m] = TopologyGains(m, z, z, z, a @ a.T + 0.1 * np.eye(nxi), z, 0.5, 0.0)
    return GainTable(cfg, DesignOptions(), gains)


def _ellipsoid_samples(rng, pbold, rho, n):
    """Points δ with δᵀ𝐏δ <= ρ: half on the boundary, half inside."""
    nx = pbold.shape[0]
    t = np.linalg.cholesky(np.linalg.inv(pbold))  # T Tᵀ = 𝐏⁻¹
    z = rng.normal(size=(n, nx))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    z[n // 2 :] *= rng.uniform(0, 1, size=(n - n // 2, 1))
    d = np.sqrt(rho) * z @ t.T
    assert np.all(np.einsum("vi,ij,vj->v", d, pbold, d) <= rho * (1 + 1e-12))
    return d


def _values(p, xhat, u, d):
    xi = np.hstack([xhat + d, np.broadcast_to(u, (len(d), u.size)), -d])
    return np.einsum("vi,ij,vj->v", xi, p, xi)


@pytest.mark.parametrize("n_cars", [1, 2, 3])
def test_ellipsoid_max_bounds_samples_and_is_below_the_box(rng, n_cars):
    cfg = PlatoonConfig(n_cars=n_cars, observer_p_block=PBLOCK)
    table = _fake_table(cfg, rng)
    ell, box = SwitchingRule(table, "ellipsoid"), SwitchingRule(table, "box")
    pbold = observer_matrix(cfg)
    for _ in range(4):
        xhat, u, rho = rng.normal(scale=3, size=cfg.n_x), rng.normal(size=cfg.n_u), float(rng.uniform(0.01, 50))
        e = ell.worst_case(xhat, u, rho)
        b = box.worst_case(xhat, u, rho)
        assert np.all(e <= b * (1 + 1e-12))
        d = _ellipsoid_samples(rng, pbold, rho, 4000)
        for k, m in enumerate(ell.masks):
            assert _values(table[m].P, xhat, u, d).max() <= e[k] * (1 + 1e-12)


@pytest.mark.parametrize("n_cars", [1, 2])
def test_ellipsoid_max_matches_the_sdp_reference(rng, n_cars):
    cfg = PlatoonConfig(n_cars=n_cars, observer_p_block=PBLOCK)
    table = _fake_table(cfg, rng)
    rule = SwitchingRule(table, "ellipsoid")
    pbold = observer_matrix(cfg)
    for xhat, u, rho in [
        (rng.normal(scale=3, size=cfg.n_x), rng.normal(size=cfg.n_u), 2.0),
        (np.zeros(cfg.n_x), np.zeros(cfg.n_u), 3.0),  # the hard case: b = 0
        (rng.normal(size=cfg.n_x), rng.normal(size=cfg.n_u), 1e-4),
    ]:
        fast = rule.worst_case(xhat, u, rho)
        ref = [worst_case_ellipsoid_reference(table[m].P, xhat, u, pbold, rho) for m in rule.masks]
        np.testing.assert_allclose(fast, ref, rtol=1e-6)


def test_ellipsoid_on_the_paper_table(paper_table, rng):
    rule = SwitchingRule(paper_table, "ellipsoid")
    pbold = observer_matrix(paper_table.config)
    xhat, u = rng.normal(scale=3, size=12), rng.normal(scale=5, size=4)
    fast = rule.worst_case(xhat, u, 40.0)
    ref = [worst_case_ellipsoid_reference(paper_table[m].P, xhat, u, pbold, 40.0) for m in rule.masks[:3]]
    np.testing.assert_allclose(fast[:3], ref, rtol=1e-6)
    upper, lower = rule._worst_case_ellipsoid(xhat, u, 40.0)
    assert np.all(lower <= upper) and np.all((upper - lower) <= 1e-10 * upper)  # primal meets dual


def test_ellipsoid_closed_forms(rng):
    cfg = PlatoonConfig(n_cars=2, observer_p_block=PBLOCK)
    table = _fake_table(cfg, rng)
    rule = SwitchingRule(table, "ellipsoid")
    xhat, u = rng.normal(size=6), rng.normal(size=2)
    xi = np.concatenate([xhat, u, np.zeros(6)])
    np.testing.assert_allclose(rule.worst_case(xhat, u, 0.0), [xi @ table[m].P @ xi for m in rule.masks], rtol=1e-12)
    # x̂ = 0, u = 0: the maximum is ρ λ_max(𝐏^(-1/2) H 𝐏^(-1/2)) with H = Mᵀ P M
    msel = np.vstack([np.eye(6), np.zeros((2, 6)), -np.eye(6)])
    pbold = observer_matrix(cfg)
    w, v = np.linalg.eigh(pbold)
    isq = v @ np.diag(w**-0.5) @ v.T
    expect = [2.5 * np.linalg.eigvalsh(isq @ msel.T @ table[m].P @ msel @ isq)[-1] for m in rule.masks]
    np.testing.assert_allclose(rule.worst_case(np.zeros(6), np.zeros(2), 2.5), expect, rtol=1e-10)
    # one ρ per topology equals one call per ρ
    rhos = rng.uniform(0.1, 3, size=len(rule.masks))
    one = [rule.worst_case(xhat, u, r)[i] for i, r in enumerate(rhos)]
    np.testing.assert_allclose(rule.worst_case(xhat, u, rhos), one, rtol=1e-13)
    with pytest.raises(ValueError, match="rho"):
        rule.worst_case(xhat, u, -1.0)


def test_ellipsoid_scales_to_ten_cars(rng):
    cfg = PlatoonConfig(n_cars=10, links=[(1, 2), (5, 6), (9, 10)], observer_p_block=PBLOCK)
    table = _fake_table(cfg, rng)
    rule = SwitchingRule(table)
    assert rule.method == "ellipsoid"
    xhat, u, rho = rng.normal(size=30), rng.normal(size=10), 5.0
    wc = rule.worst_case(xhat, u, rho)
    d = _ellipsoid_samples(rng, observer_matrix(cfg), rho, 2000)
    for k, m in enumerate(rule.masks):
        assert _values(table[m].P, xhat, u, d).max() <= wc[k] * (1 + 1e-12)
    upper, lower = rule._worst_case_ellipsoid(xhat, u, rho)
    assert np.all((upper - lower) <= 1e-10 * upper)


def test_primal_point_meets_the_dual_in_the_hard_case(rng):
    cfg = PlatoonConfig(n_cars=2, observer_p_block=PBLOCK)
    rule = SwitchingRule(_fake_table(cfg, rng), "ellipsoid")
    for xhat, u in [(np.zeros(6), np.zeros(2)), (np.full(6, 1e-9), np.zeros(2))]:
        upper, lower = rule._worst_case_ellipsoid(xhat, u, 2.0)
        assert np.all(lower <= upper * (1 + 1e-12)) and np.all(upper - lower <= 1e-9 * upper)
    with pytest.raises(ValueError, match="one value per topology"):
        rule.worst_case(np.zeros(6), np.zeros(2), np.ones(3))


def test_switcher_from_env_follows_the_env_worst_case():
    import gymnasium as gym

    from baselines import LMISwitcher

    env = gym.make("coalenv/Platoon-v0", worst_case="ellipsoid")
    assert LMISwitcher.from_env(env).rule.method == "ellipsoid"
    assert LMISwitcher.from_env(env, worst_case="box").rule.method == "box"
    assert LMISwitcher.from_env(gym.make("coalenv/Platoon-v0")).rule.method == "box"
