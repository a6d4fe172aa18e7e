"""Unreliable links: the link channel, the applied topology and its cost, in all three envs."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

import coalenv
from coalenv.errors import ConfigError
from coalenv.links import LinkChannel, certified_within

LOSSY = {"link_loss": 0.3, "link_burst": 3.0}


def run(env, actions, seed):
    env.reset(seed=seed)
    infos, rewards = [], []
    for a in actions:
        _, r, te, tr, info = env.step(a)
        infos.append(info)
        rewards.append(r)
        if te or tr:
            break
    return rewards, infos


def test_zero_loss_draws_nothing_and_equals_the_reliable_env():
    actions = np.random.default_rng(0).integers(0, 8, size=20).tolist()
    base = run(gym.make("coalenv/Platoon-v0", leader="random", process_noise=0.01), actions, 4)
    for kw in ({"link_loss": 0.0}, {"link_loss": 0.0, "link_burst": 5.0}):
        got = run(gym.make("coalenv/Platoon-v0", leader="random", process_noise=0.01, **kw), actions, 4)
        assert got[0] == base[0]
        assert [i["links_failed"] for i in got[1]] == [0] * len(actions)


def test_no_links_requested_means_nothing_fails_even_on_a_lossy_channel():
    # undisturbed: the draws move the generator but not the trajectory
    base = run(gym.make("coalenv/Platoon-v0"), [0] * 20, 2)
    got = run(gym.make("coalenv/Platoon-v0", link_loss=0.5), [0] * 20, 2)
    assert got[0] == base[0]


def test_total_loss_runs_every_period_decentralized_and_charges_the_requested_links():
    cfg = coalenv.PlatoonConfig()
    reliable = run(gym.make("coalenv/Platoon-v0"), [0] * 20, 9)[1]
    lossy = run(gym.make("coalenv/Platoon-v0", link_loss=1.0), [7] * 20, 9)[1]
    per_period = cfg.link_cost * 3 * cfg.period_steps  # three links asked for, every plant step
    for a, b in zip(reliable, lossy):
        assert b["topology"] == 0 and b["requested_topology"] == 7 and b["links_failed"] == 7
        assert b["cost_J_x"] == a["cost_J_x"] and b["cost_J_e"] == a["cost_J_e"]
        assert b["cost_comm"] == pytest.approx(per_period, rel=1e-12)
        assert np.array_equal(b["coalition"], [0, 1, 2, 3])


def test_the_observation_shows_the_applied_links():
    env = gym.make("coalenv/Platoon-v0", link_loss=0.5)
    env.reset(seed=1)
    sl = env.unwrapped.observation_layout.slices["topology"]
    for _ in range(15):
        obs, *_, info = env.step(7)
        bits = [(info["topology"] >> j) & 1 for j in range(3)]
        assert obs[sl].tolist() == bits


@pytest.mark.parametrize("p", [0.1, 0.4])
def test_independent_failures_happen_at_rate_p(p):
    ch = LinkChannel(p, 1.0, 3)
    rng = np.random.default_rng(0)
    n = 20000
    down = sum(3 - bin(ch.draw(rng)).count("1") for _ in range(n))
    rate = down / (3 * n)
    assert abs(rate - p) < 4 * math.sqrt(p * (1 - p) / (3 * n))


def test_bursty_failures_have_the_long_run_rate_and_the_mean_outage_length():
    p, burst = 0.2, 4.0
    ch = LinkChannel(p, burst, 1)
    rng = np.random.default_rng(3)
    ch.reset(rng)
    up = np.array([ch.draw(rng) for _ in range(200000)]) == 1
    assert abs((~up).mean() - p) < 0.01
    starts = np.flatnonzero(~up[1:] & up[:-1]) + 1
    ends = np.flatnonzero(up[1:] & ~up[:-1]) + 1
    ends = ends[ends > starts[0]][: starts.size]
    lengths = ends - starts[: ends.size]
    assert abs(lengths.mean() - burst) < 0.15


def test_certified_within_keeps_certified_masks_and_otherwise_the_largest_subset():
    every = certified_within(np.ones(8, dtype=bool))
    assert every.tolist() == list(range(8))
    valid = np.ones(8, dtype=bool)
    valid[[7, 3]] = False  # all links and links {0, 1} dropped
    got = certified_within(valid)
    assert got[7] == 6  # {1, 2} and {0, 2} have two links each: the larger bitmask wins
    assert got[3] == 2  # {0} and {1}: the larger bitmask
    assert got[5] == 5
    none = certified_within(np.array([False, True]))
    assert none.tolist() == [-1, 1]


@pytest.mark.parametrize(
    "kw,field",
    [
        ({"link_loss": -0.1}, "link_loss"),
        ({"link_loss": 1.5}, "link_loss"),
        ({"link_loss": float("nan")}, "link_loss"),
        ({"link_loss": True}, "link_loss"),
        ({"link_loss": "0.2"}, "link_loss"),
        ({"link_burst": 0.5}, "link_burst"),
        ({"link_burst": float("inf")}, "link_burst"),
        ({"link_burst": False}, "link_burst"),
        ({"link_loss": 0.9, "link_burst": 2.0}, "link_loss"),
    ],
)
def test_bad_link_options_are_refused_by_name(kw, field):
    with pytest.raises(ConfigError, match=field):
        gym.make("coalenv/Platoon-v0", **kw)


def test_vector_and_pettingzoo_envs_fail_the_same_links_as_single_envs():
    K = 3
    venv = gym.make_vec("coalenv/Platoon-v0", num_envs=K, vectorization_mode="vector_entry_point", **LOSSY)
    singles = [gym.make("coalenv/Platoon-v0", **LOSSY) for _ in range(K)]
    venv.reset(seed=5)
    for i, e in enumerate(singles):
        e.reset(seed=5 + i)
    rng = np.random.default_rng(1)
    failed = 0
    for _ in range(19):
        a = rng.integers(0, 8, size=K)
        _, vr, _, _, vi = venv.step(a)
        outs = [e.step(int(a[i])) for i, e in enumerate(singles)]
        assert vi["links_failed"].tolist() == [o[4]["links_failed"] for o in outs]
        assert vi["topology"].tolist() == [o[4]["topology"] for o in outs]
        np.testing.assert_allclose(vr, [o[1] for o in outs], rtol=1e-12)
        failed += int(np.count_nonzero(vi["links_failed"]))
    assert failed > 0

    pz = coalenv.parallel_env(**LOSSY)
    single = gym.make("coalenv/Platoon-v0", **LOSSY)
    pz.reset(seed=3)
    single.reset(seed=3)
    acts = {a: np.ones(pz.max_degree, dtype=np.int64) for a in pz.possible_agents}
    for _ in range(20):
        _, rewards, _, _, infos = pz.step(acts)
        _, r, _, _, info = single.step(7)
        for a in pz.possible_agents:
            assert infos[a]["links_failed"] == info["links_failed"]
            assert infos[a]["cost_total"] == pytest.approx(info["cost_total"], rel=1e-12)
        # each car pays its own half of every link it asked for, failed or not
        own = sum(infos[a]["own_cost"] for a in pz.possible_agents)
        assert own == pytest.approx(info["cost_total"], rel=1e-9)


def test_lossy_envs_pass_the_checkers():
    check_env(gym.make("coalenv/Platoon-v0", **LOSSY).unwrapped, skip_render_check=True)
    parallel_api_test(coalenv.parallel_env(**LOSSY), num_cycles=30)


def test_links_that_can_fail_need_the_topology_without_links(paper_table):
    import dataclasses

    no_l0 = dataclasses.replace(
        paper_table, gains={m: g for m, g in paper_table.gains.items() if m != 0}, dropped={0: "test"}
    )
    msg = r"link_loss: links can fail \(0\.3\) but the design dropped the topology without links, which a platoon"
    for make in (
        lambda: gym.make("coalenv/Platoon-v0", gain_table=no_l0, **LOSSY),
        lambda: gym.make_vec(
            "coalenv/Platoon-v0", num_envs=2, vectorization_mode="vector_entry_point", gain_table=no_l0, **LOSSY
        ),
        lambda: coalenv.parallel_env(gain_table=no_l0, **LOSSY),
    ):
        with pytest.raises(ConfigError, match=msg):
            make()
    gym.make("coalenv/Platoon-v0", gain_table=no_l0)  # reliable links never fall back to it
