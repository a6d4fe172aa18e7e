import math
import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import coalenv


@pytest.mark.parametrize(
    "kw",
    [{}, {"reward": "local"}, {"link_rule": "either", "leader": "sine", "process_noise": 0.01}],
)
def test_pettingzoo_api_and_seed_tests(kw):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="reset options: ignoring unknown")
        parallel_api_test(coalenv.parallel_env(**kw), num_cycles=50)
        parallel_seed_test(lambda: coalenv.parallel_env(**kw), num_cycles=50)


def test_link_rules():
    both = coalenv.parallel_env()
    either = coalenv.parallel_env(link_rule="either")
    one = np.array([1, 1])
    acts = {a: one for a in both.possible_agents}
    assert both.topology_of(acts) == either.topology_of(acts) == 0b111
    # car 2's first link is {1, 2}, its second {2, 3}
    half = {**acts, "car_2": np.array([0, 1])}
    assert both.topology_of(half) == 0b110 and either.topology_of(half) == 0b111
    none = {a: np.zeros(2, dtype=int) for a in both.possible_agents}
    assert both.topology_of({**none, "car_1": np.array([1, 0])}) == 0
    assert either.topology_of({**none, "car_1": np.array([1, 0])}) == 0b001
    with pytest.raises(ValueError, match="missing an action for car_3"):
        both.topology_of({k: v for k, v in acts.items() if k != "car_3"})
    with pytest.raises(ValueError, match=r"actions\['car_1'\]: expected an element of MultiDiscrete\(\[2 2\]\)"):
        both.topology_of({**acts, "car_1": np.array([2, 0])})


@pytest.mark.parametrize("scenario", ["paper", "chain6", "longlink8"])
def test_the_requests_give_the_links_both_or_either_car_asks_for(scenario):
    # an independent mask from each car's own links, for rows given as arrays, lists and floats, with
    # the requests seen kept (up to 12 request entries) and not (longlink8 has 16)
    from coalenv import scenarios

    rng = np.random.default_rng(7)
    for rule in ("both", "either"):
        env = scenarios.make_parallel(scenario, link_rule=rule)
        cfg = env.config
        d = env.max_degree
        for trial in range(60):
            rows = {a: rng.integers(0, 2, size=d) for a in env.possible_agents}
            asks = np.zeros((cfg.n_links, 2), dtype=bool)  # per link, its two cars' requests
            for i, a in enumerate(env.possible_agents):
                for slot, k in enumerate(env.own_links[i]):
                    pair = cfg.links[k]
                    asks[k, pair.index(i + 1)] = bool(rows[a][slot])
            on = asks.all(axis=1) if rule == "both" else asks.any(axis=1)
            want = int(sum(1 << k for k in np.flatnonzero(on)))
            given = [rows, {a: r.tolist() for a, r in rows.items()}, {a: r.astype(float) for a, r in rows.items()}]
            # twice: the second time from what the env keeps of the requests it has seen
            assert [env.topology_of(g) for g in given + given] == [want] * 6, (scenario, rule, trial)


@pytest.mark.parametrize("disturbed", [False, True])
def test_local_rewards_sum_to_the_team_reward(disturbed):
    kw = {"process_noise": 0.01, "leader": "random"} if disturbed else {}
    loc = coalenv.parallel_env(reward="local", **kw)
    team = coalenv.parallel_env(**kw)
    loc.reset(seed=4)
    team.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(20):
        acts = {a: rng.integers(0, 2, size=2) for a in loc.agents}
        _, rl, *_ = loc.step(acts)
        _, rt, *_ = team.step(acts)
        assert sum(rl.values()) == pytest.approx(rt["car_1"], rel=1e-10)
        assert len(set(rt.values())) == 1
        if not loc.agents:
            break


def test_observation_content_follows_the_coalition():
    env = coalenv.parallel_env()
    obs, _ = env.reset(seed=0)
    n = 4
    acts = {a: np.array([1, 1]) for a in env.agents}
    acts["car_3"] = np.array([1, 0])  # car 3 refuses link {3, 4}: coalitions {1,2,3}, {4}
    obs, *_ = env.step(acts)
    st = {"topology": int(env.core.topology[0]), "xhat": env.core.xhat(0)}
    assert st["topology"] == 0b011
    members = obs["car_1"][7 + 4 * n : 7 + 5 * n]
    np.testing.assert_array_equal(members, [1, 1, 1, 0])
    np.testing.assert_array_equal(obs["car_4"][7 + 4 * n : 7 + 5 * n], [0, 0, 0, 1])
    # car 1 sees car 3's estimate, car 4 does not
    np.testing.assert_allclose(obs["car_1"][7 + 8 : 7 + 11], st["xhat"][6:9] / 4, rtol=1e-12)
    assert np.all(obs["car_4"][7 + 8 : 7 + 12] == 0)
    np.testing.assert_allclose(obs["car_4"][:3], st["xhat"][9:12] / 4, rtol=1e-12)
    np.testing.assert_array_equal(obs["car_2"][7 + 5 * n : 7 + 6 * n], [0, 1, 0, 0])  # id
    np.testing.assert_array_equal(obs["car_3"][7 + 6 * n :], [1, 0])  # own links on
    assert env.observation_space("car_1") is env.observation_space("car_1")
    for a in env.possible_agents:
        assert env.observation_space(a).contains(obs[a])


def test_the_car_layout_names_the_documented_columns():
    """The slices of `CarObservationLayout` are the columns of the table in the env's docstring."""
    from coalenv.observation import RHO_SCALE, U_SCALE, X_SCALE, CarObservationLayout

    n, d = 4, 2
    lay = CarObservationLayout(n, d)
    assert lay.slices == {
        "own": slice(0, 4),
        "rho": slice(4, 5),
        "log_rho": slice(5, 6),
        "time": slice(6, 7),
        "coalition": slice(7, 7 + 4 * n),
        "members": slice(7 + 4 * n, 7 + 5 * n),
        "id": slice(7 + 5 * n, 7 + 6 * n),
        "links": slice(7 + 6 * n, 7 + 6 * n + d),
    }
    assert lay.scalars == slice(4, 7) and [lay.car_block(j) for j in (0, 3)] == [slice(7, 11), slice(19, 23)]
    env = coalenv.parallel_env()
    assert env.obs_size == lay.size == 33
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, _, _, _, infos = env.step({a: np.array([1, 0]) for a in env.agents})
    rho, k = float(env.core.rho[0]), int(env.core.k[0])
    scalars = [rho * RHO_SCALE, math.log(rho + 1e-12) / 16.0, k / env.horizon_steps]
    for i, a in enumerate(env.possible_agents):
        o = obs[a]
        np.testing.assert_array_equal(o[lay.scalars], scalars)
        np.testing.assert_array_equal(o[lay.slices["own"]], o[lay.car_block(i)])  # a car is in its coalition
        np.testing.assert_array_equal(o[lay.slices["id"]], np.eye(n)[i])
    box = env.observation_space("car_1")
    assert box.low[lay.slices["time"]] == 0 and box.high[lay.slices["time"]] == 1
    b = env.options.diverge_bound
    for block in (lay.slices["own"], lay.car_block(2)):
        np.testing.assert_array_equal(box.high[block], [2 * b * X_SCALE] * 3 + [b * U_SCALE])
        np.testing.assert_array_equal(box.low[block], -box.high[block])


def test_envs_with_the_same_gains_share_one_model(paper_table):
    import dataclasses

    a, b = coalenv.parallel_env(), coalenv.parallel_env(gain_table=paper_table)
    assert a.model is b.model
    g = paper_table[1]
    tampered = dataclasses.replace(paper_table, gains={**paper_table.gains, 1: dataclasses.replace(g, Kx=1.01 * g.Kx)})
    c = coalenv.parallel_env(gain_table=tampered)
    assert c.model is not a.model
    np.testing.assert_array_equal(c.model.amat[0], a.model.amat[0])  # the other topologies are as before
    assert not np.array_equal(c.model.amat[1], a.model.amat[1])


def test_episode_ends_for_all_agents():
    env = coalenv.parallel_env(horizon_s=2.0)
    env.reset(seed=0)
    acts = {a: np.array([1, 1]) for a in env.agents}
    env.step(acts)
    _, _, te, tr, _ = env.step(acts)
    assert all(tr.values()) and not any(te.values()) and env.agents == []
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(acts)


def test_registered_in_the_pettingzoo_registry():
    import pettingzoo

    coalenv._register()  # repeated registration neither warns nor replaces
    env = pettingzoo.make("parallel", "coalenv/PlatoonMA-v1", reward="local")
    assert type(env).__name__ == "PlatoonParallelEnv" and env.reward_mode == "local"
