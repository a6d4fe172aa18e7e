"""Envs, policies and evaluation for N = 2..10 and other link graphs."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import coalenv
from baselines import LMISwitcher, LookaheadOracle
from coalenv import PlatoonConfig
from coalenv.experiment import lmi_chooser, run_closed_loop

CASES = {
    "N2": PlatoonConfig(n_cars=2),
    "N4-chain+car1": PlatoonConfig(n_cars=4, links=[(1, 2), (2, 3), (3, 4), (1, 3), (1, 4)]),
    "N7-isolated": PlatoonConfig(n_cars=7, links=[(1, 2), (3, 4)]),  # cars 5..7 talk to nobody
    "N10-sparse": PlatoonConfig(n_cars=10, links=[(1, 2), (5, 6), (9, 10)]),
}


@pytest.fixture(scope="module", params=list(CASES))
def case(request, tmp_path_factory):
    import os

    os.environ["COALENV_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    cfg = CASES[request.param]
    return cfg, coalenv.design_gains(cfg)


def test_env_checks_and_spaces(case):
    from gymnasium.utils.env_checker import check_env

    cfg, table = case
    env = gym.make("coalenv/Platoon-v0", config=cfg, gain_table=table)
    assert env.action_space.n == 1 << cfg.n_links
    layout = env.unwrapped.observation_layout
    assert layout.size == env.observation_space.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)


def test_lmi_switcher_through_the_env_equals_the_closed_loop(case):
    """The env + policy path and the experiment path agree at any N (the method is auto)."""
    cfg, table = case
    env = gym.make("coalenv/Platoon-v0", config=cfg, gain_table=table, horizon_s=6.0)
    pol = LMISwitcher.from_env(env)
    assert pol.rule.method == ("box" if cfg.n_cars <= 6 else "ellipsoid")
    obs, _ = env.reset(seed=4)
    x0 = env.unwrapped.state["x"]
    xhat0 = env.unwrapped.state["xhat"]
    seq, jx = [], 0.0
    done = False
    while not done:
        a, _ = pol.predict(obs)
        obs, _, te, tr, info = env.step(a)
        seq.append(int(a))
        jx += info["cost_J_x"]
        done = te or tr
    ref = run_closed_loop(table, lmi_chooser(table), x0, xhat0, env.unwrapped.horizon_steps)
    assert seq == ref.topologies
    assert jx == pytest.approx(ref.J_x, rel=1e-9)


def test_vector_and_parallel_envs(case):
    from pettingzoo.test import parallel_api_test

    cfg, table = case
    venv = gym.make_vec(
        "coalenv/Platoon-v0", num_envs=3, vectorization_mode="vector_entry_point", config=cfg, gain_table=table
    )
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (3, venv.single_observation_space.shape[0])
    single = gym.make("coalenv/Platoon-v0", config=cfg, gain_table=table)
    np.testing.assert_array_equal(single.reset(seed=1)[0], obs[1])
    acts = np.array([0, 1, (1 << cfg.n_links) - 1])
    o2, r2, *_ = venv.step(acts)
    o1, r1, *_ = single.step(1)
    np.testing.assert_allclose(o2[1], o1, rtol=1e-12, atol=1e-13)
    assert r2[1] == pytest.approx(r1, rel=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the API test passes unknown reset options on purpose
        parallel_api_test(coalenv.parallel_env(config=cfg, gain_table=table), num_cycles=4)


def test_oracle_at_other_sizes(case):
    cfg, table = case
    env = gym.make("coalenv/Platoon-v0", config=cfg, gain_table=table, observe="true", horizon_s=4.0)
    oracle = LookaheadOracle.from_env(env)
    obs, _ = env.reset(seed=2)
    a, _ = oracle.predict(obs)
    assert int(a) in table.masks


def test_env_worst_case_option(paper_table):
    env = gym.make("coalenv/Platoon-v0", info_certificate=True, worst_case="ellipsoid")
    env.reset(seed=0)
    _, _, _, _, info = env.step(7)
    box = gym.make("coalenv/Platoon-v0", info_certificate=True)
    box.reset(seed=0)
    _, _, _, _, info_b = box.step(7)
    assert np.all(info["r"] <= info_b["r"] * (1 + 1e-12))  # the ellipsoid bound is the tighter one
    with pytest.raises(ValueError, match="worst_case='ellipsoid'"):
        gym.make("coalenv/Platoon-v0", config=CASES["N7-isolated"], worst_case="box")
    with pytest.raises(Exception, match="worst_case: expected one of"):
        gym.make("coalenv/Platoon-v0", worst_case="cube")


def test_uncertified_actions_error_or_keep_the_current_topology():
    from coalenv.design import TopologyGains  # noqa: F401 - a table with a dropped topology
    from coalenv.gains import GainTable

    base = coalenv.design_gains(CASES["N2"])  # N = 2: topologies 0 and 1
    table = GainTable(base.config, base.options, {1: base[1]}, {0: "dropped for this test"})
    env = gym.make("coalenv/Platoon-v0", config=base.config, gain_table=table)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="uncertified_action='keep'"):
        env.step(0)
    keep = gym.make("coalenv/Platoon-v0", config=base.config, gain_table=table, uncertified_action="keep")
    ref = gym.make("coalenv/Platoon-v0", config=base.config, gain_table=table)
    keep.reset(seed=0)
    ref.reset(seed=0)
    o1, r1, *_, info = keep.step(0)
    o2, r2, *_, info2 = ref.step(1)  # the current topology at the start is all links
    np.testing.assert_array_equal(o1, o2)
    assert r1 == r2 and info["action_replaced"] and info["requested_topology"] == 0 and info["topology"] == 1
    assert info2["action_replaced"] is False and info2["requested_topology"] == info2["topology"]
    venv = gym.make_vec(
        "coalenv/Platoon-v0", num_envs=2, vectorization_mode="vector_entry_point", config=base.config,
        gain_table=table, uncertified_action="keep",
    )  # fmt: skip
    venv.reset(seed=0)
    _, _, _, _, vinfo = venv.step(np.array([0, 1]))
    assert list(vinfo["action_replaced"]) == [True, False] and list(vinfo["topology"]) == [1, 1]
