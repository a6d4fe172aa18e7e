"""Design at other N and graphs: the exact observer split, the Lyapunov path, the per-problem cache."""

import dataclasses

import numpy as np
import pytest

from coalenv import DesignOptions, PlatoonConfig
from coalenv.config import ConfigError
from coalenv.design import (
    OBSERVER_TOL,
    design_all,
    design_analysis,
    design_observer,
    design_topology,
    observer_blocks,
    observer_data,
    observer_lmi,
    observer_margin,
    partition_groups,
    rel_min_eig,
    verify_topology,
)
from coalenv.gains import GainTable, design_table
from coalenv.model import plant
from coalenv.topology import masks, n_topologies

SERIAL = DesignOptions(processes=1)


@pytest.mark.parametrize("mask", range(8))
def test_observer_split_has_the_joint_optimum(mask):
    cfg = PlatoonConfig(n_cars=4)
    st_s, l_s, b_s, s_s, _ = design_observer(cfg, mask, SERIAL)
    st_j, l_j, b_j, s_j, _ = design_observer(cfg, mask, dataclasses.replace(SERIAL, observer="joint"))
    assert l_s is not None and l_j is not None, (st_s, st_j)
    eps = SERIAL.epsilon
    np.testing.assert_allclose(s_s + eps * b_s, s_j + eps * b_j, rtol=1e-6, atol=1e-8)


def test_observer_blocks_of_the_chain():
    cfg = PlatoonConfig(n_cars=8)
    blocks = observer_blocks(cfg, 0)  # decentralized: one block per car
    assert len(blocks) == 8
    assert [len(b.e_omega) for b in blocks] == [1] + [2] * 7  # car 1 sees only the leader (a0 = u0 = 0)
    assert not blocks[0].has_disturbance and all(b.has_disturbance for b in blocks[1:])
    assert len(observer_data(cfg, 0).e_omega) == 2**13  # the joint LMI would have 8192 vertices
    assert len(observer_blocks(cfg, n_topologies(cfg) - 1)) == 1


def test_observer_margin_agrees_with_the_joint_vertex_check(paper_table):
    """The block check passes exactly when the paper's LMI at every joint vertex does."""
    cfg = paper_table.config
    c = plant(cfg).C
    for mask, g in paper_table.items():
        od = observer_data(cfg, mask)

        def joint(sigma, g=g, od=od):
            ms = observer_lmi(od.pbold, od.a_lam, od.pbold @ g.L, c, od.e_omega, g.beta, sigma)
            return min(rel_min_eig(m) for m in ms)

        assert observer_margin(cfg, mask, g.L, g.beta, g.sigma) >= -OBSERVER_TOL
        assert joint(g.sigma) >= -OBSERVER_TOL
        if g.sigma > 0:  # too little σ fails both ways
            assert observer_margin(cfg, mask, g.L, g.beta, 0.9 * g.sigma) < -OBSERVER_TOL
            assert joint(0.9 * g.sigma) < -OBSERVER_TOL


def test_unstructured_analysis_is_the_lyapunov_solution():
    cfg = PlatoonConfig(n_cars=3)
    full = n_topologies(cfg) - 1
    g = design_topology(cfg, full, SERIAL)
    assert g.status["analysis"] == "Lyapunov"
    st, p_sdp, _ = design_analysis(cfg, full, g.Kx, g.Ku, g.L, dataclasses.replace(SERIAL, analysis="sdp"))
    assert st == "Solved"
    np.testing.assert_allclose(g.P, p_sdp, rtol=2e-5, atol=1e-6 * np.abs(g.P).max())


def test_lyapunov_everywhere_drops_the_structure_and_still_verifies(tmp_path):
    cfg = PlatoonConfig(n_cars=3)
    opt = dataclasses.replace(SERIAL, analysis="lyapunov")
    table = design_table(cfg, opt)
    g0 = table[0]
    assert np.any(g0.P[~masks(0, cfg)["P"]] != 0.0)  # not in M_Λ any more
    with pytest.raises(Exception, match="outside M_Λ"):
        verify_topology(cfg, g0)  # the structured check refuses it
    verify_topology(cfg, g0, structured_p=False)
    loaded = GainTable.load(table.save(tmp_path / "t.npz"), cfg, opt)
    np.testing.assert_array_equal(loaded[0].P, g0.P)
    sdp = design_table(cfg, SERIAL)
    # the Lyapunov P is the least solution: never a larger trace than the structured SDP's
    for m in table.masks:
        assert np.trace(table[m].P) <= np.trace(sdp[m].P) * (1 + 1e-6)


def test_design_options_are_validated():
    with pytest.raises(ConfigError, match="observer: expected one of"):
        DesignOptions(observer="all")
    with pytest.raises(ConfigError, match="analysis: expected one of"):
        DesignOptions(analysis="fast")


def _sources(gains):
    return {m: dict(g.sources) for m, g in gains.items()}


def test_the_design_cache_reuses_untouched_problems(tmp_path):
    cfg = PlatoonConfig(n_cars=3)
    cache = tmp_path / "stages"
    first, _ = design_all(cfg, SERIAL, cache=cache)
    assert all(set(s.values()) == {"solved"} for s in _sources(first).values())
    again, _ = design_all(cfg, SERIAL, cache=cache)
    assert all(set(s.values()) == {"cache"} for s in _sources(again).values())
    for m in first:
        for name in ("Kx", "Ku", "L", "P", "Pz"):
            np.testing.assert_array_equal(getattr(again[m], name), getattr(first[m], name))
    # q_e enters only the analysis LMI
    qe, _ = design_all(cfg.replace(q_e=0.2), SERIAL, cache=cache)
    for s in _sources(qe).values():
        assert s == {"controller": "cache", "observer": "cache", "analysis": "solved"}
    # the V_o bound on u enters the observer (and so the analysis), except with all links on (E = 0)
    vo, _ = design_all(cfg.replace(omega_bound_input=60.0), SERIAL, cache=cache)
    for m, s in _sources(vo).items():
        want = "cache" if m == n_topologies(cfg) - 1 else "solved"
        assert s["controller"] == "cache" and s["observer"] == want, (m, s)
    # the same numbers as a design without any cache
    fresh, _ = design_all(cfg.replace(q_e=0.2), SERIAL)
    for m in fresh:
        np.testing.assert_allclose(qe[m].P, fresh[m].P, rtol=1e-12)
    # a corrupt entry is re-solved with a warning, never used
    victim = next(cache.glob("controller-*.npz"))
    victim.write_bytes(b"not a zip")
    with pytest.warns(UserWarning, match="unreadable design cache entry"):
        rebuilt, dropped = design_all(cfg, SERIAL, cache=cache)
    assert not dropped and any(s["controller"] == "solved" for s in _sources(rebuilt).values())


def test_one_design_per_coalition_partition():
    cfg = PlatoonConfig(n_cars=3, links=[(1, 2), (2, 3), (1, 3)])  # the chain plus a link to car 1
    groups = partition_groups(cfg, range(n_topologies(cfg)))
    assert sorted(map(sorted, groups.values())) == [[0], [1], [2], [3, 5, 6, 7], [4]]
    gains, dropped = design_all(cfg, SERIAL)
    assert not dropped and sorted(gains) == list(range(8))
    for m in (5, 6, 7):
        assert gains[m].mask == m and gains[m].sources["controller"] == "shared:3"
        np.testing.assert_array_equal(gains[m].P, gains[3].P)
        verify_topology(cfg, gains[m])


def test_isolated_cars_are_allowed_and_duplicates_rejected():
    cfg = PlatoonConfig(n_cars=4, links=[(1, 2)])  # cars 3 and 4 talk to nobody
    gains, dropped = design_all(cfg, SERIAL)
    assert sorted(gains) == [0, 1] and not dropped
    with pytest.raises(ConfigError, match="duplicate link"):
        PlatoonConfig(n_cars=4, links=[(1, 2), (2, 1)])


def test_a_failing_topology_never_stops_the_others(monkeypatch):
    import coalenv.design.stages as stages

    real = stages.design_observer

    def flaky(config, mask, options):
        if mask == 2:
            raise np.linalg.LinAlgError("injected solver crash")
        return real(config, mask, options)

    monkeypatch.setattr(stages, "design_observer", flaky)
    gains, dropped = design_all(PlatoonConfig(n_cars=3), SERIAL)
    assert sorted(gains) == [0, 1, 3] and list(dropped) == [2]
    assert "injected solver crash" in str(dropped[2]) and str(dropped[2]).startswith("observer:")


@pytest.mark.parametrize("n_cars", [5, 10])
def test_long_platoons_design_with_a_sparse_graph(n_cars):
    links = [(1, 2), (n_cars - 1, n_cars)]
    cfg = PlatoonConfig(n_cars=n_cars, links=links)
    table = design_table(cfg, SERIAL)
    assert sorted(table.masks) == [0, 1, 2, 3] and not table.dropped
    for _, g in table.items():
        assert g.P.shape == (7 * n_cars, 7 * n_cars) and g.margins["analysis"] > 0


def test_observer_check_tolerates_a_nearly_singular_all_links_block(paper_table):
    """All links on: β is pushed to where β𝐏 - AᵀPA is singular; round-off there must not fail the check."""
    import scipy.linalg as sl

    cfg = paper_table.config
    full = n_topologies(cfg) - 1
    g = paper_table[full]
    od = observer_data(cfg, full)
    ac = od.a_lam - g.L @ plant(cfg).C
    beta_crit = float(sl.eigh(ac.T @ od.pbold @ ac, od.pbold, eigvals_only=True)[-1])
    for beta, ok in ((beta_crit - 1e-11, True), (beta_crit - 1e-3, False)):
        ms = observer_lmi(od.pbold, od.a_lam, od.pbold @ g.L, plant(cfg).C, od.e_omega, beta, g.sigma)
        joint = min(rel_min_eig(m) for m in ms)
        block = observer_margin(cfg, full, g.L, beta, g.sigma)
        assert (joint >= -OBSERVER_TOL) == ok and (block >= -OBSERVER_TOL) == ok, (beta, joint, block)


def test_observer_margin_refuses_gains_outside_the_structure(paper_table):
    g = paper_table[0]
    bad = g.L.copy()
    bad[0, 2] = 1.0  # car 1's state from car 2's output: not in M_Λ when they are apart
    with pytest.raises(ValueError, match="outside M_Λ"):
        observer_margin(paper_table.config, 0, bad, g.beta, g.sigma)
