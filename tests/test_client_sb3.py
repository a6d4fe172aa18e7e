"""Stable-Baselines3 and SuperSuit used as their docs show, with no adapter of ours."""

import gymnasium as gym
import numpy as np
import pytest

import coalenv

sb3 = pytest.importorskip("stable_baselines3")


@pytest.mark.parametrize("action_format", ["discrete", "multibinary"])
def test_sb3_ppo_trains_on_both_action_formats(action_format):
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("coalenv/Platoon-v0", n_envs=2, seed=0, env_kwargs={"action_format": action_format})
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(128)
    assert model.num_timesteps == 128
    # SB3 sends the actions of a MultiBinary space as float arrays: the env must take them
    env = gym.make("coalenv/Platoon-v0", action_format=action_format)
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    if action_format == "multibinary":
        assert action.dtype.kind == "f"
    _, reward, *_, info = env.step(action)
    assert env.action_space.contains(action)
    assert reward == pytest.approx(-info["cost_total"] / 1000.0, rel=1e-12)


def test_multibinary_accepts_every_element_that_contains_accepts():
    env = gym.make("coalenv/Platoon-v0", action_format="multibinary")
    ref = gym.make("coalenv/Platoon-v0")
    for action in ([1, 0, 1], np.array([1.0, 0.0, 1.0]), np.array([True, False, True]), np.array([1, 0, 1], np.int8)):
        assert env.action_space.contains(action)
        env.reset(seed=2)
        ref.reset(seed=2)
        _, r, *_ = env.step(action)
        _, r_ref, *_ = ref.step(np.int64(0b101))
        assert r == r_ref
    env.reset(seed=2)
    for bad in (np.array([0.5, 0.0, 1.0]), [1, 0], np.array([2, 0, 0])):
        assert not env.action_space.contains(bad)
        with pytest.raises(ValueError, match="expected an element of MultiBinary"):
            env.step(bad)


def test_supersuit_to_sb3_ppo_with_per_car_infos():
    ss = pytest.importorskip("supersuit")
    from stable_baselines3 import PPO

    penv = coalenv.parallel_env(horizon_s=3.0)
    venv = ss.pettingzoo_env_to_vec_env_v1(penv)
    venv = ss.concat_vec_envs_v1(venv, 2, num_cpus=0, base_class="stable_baselines3")
    assert venv.num_envs == 8  # 2 copies x 4 cars
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=64, n_epochs=1, device="cpu")
    model.learn(256)
    assert model.num_timesteps == 256

    venv.reset()
    ends = []
    for _ in range(4):  # 3-step episodes: one of the steps ends them
        actions = np.array([venv.action_space.sample() for _ in range(venv.num_envs)])
        _, rewards, dones, infos = venv.step(actions)
        assert len(infos) == 8 and len({id(i) for i in infos}) == 8  # one dict per car
        if dones.any():
            ends.append(infos)
    assert ends
    infos = ends[0]
    # every car's terminal observation is its own (own state slice and one-hot id differ)
    n = 4
    for copy in range(2):
        term = [infos[copy * n + i]["terminal_observation"] for i in range(n)]
        ids = np.array([t[7 + 5 * n : 7 + 6 * n] for t in term])
        np.testing.assert_array_equal(ids, np.eye(n))
        own_state = np.array([t[:4] for t in term])  # own x̂_i, u_i
        assert len({tuple(r) for r in own_state}) == n


def test_pettingzoo_state_test_and_spaces():
    import warnings

    from pettingzoo.test import parallel_api_test
    from pettingzoo.test.state_test import state_test
    from pettingzoo.utils.conversions import parallel_to_aec

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # state_test warns about suspicious state spaces
        state_test(parallel_to_aec(coalenv.parallel_env()), coalenv.parallel_env(), num_cycles=30)
    env = coalenv.parallel_env()
    parallel_api_test(env, num_cycles=30)
    obs, infos = env.reset(seed=0)
    state = env.state()
    assert env.state_space.contains(state)
    single = gym.make("coalenv/Platoon-v0")
    np.testing.assert_array_equal(state, single.reset(seed=0)[0])
    assert env.observation_spaces["car_1"] is env.observation_space("car_1")
    assert env.action_spaces["car_2"] is env.action_space("car_2")
    assert set(infos) == set(env.agents) and len({id(i) for i in infos.values()}) == 4
    _, _, _, _, step_infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert all(set(step_infos[a]) == set(infos[a]) for a in env.agents)  # the same keys at reset and step
