"""Every named scenario through the real clients, as their docs use them, with no adapter of ours:
SB3 PPO, SuperSuit to SB3, TorchRL (``GymEnv``, ``PettingZooWrapper``, ``GymWrapper`` on the
native vector env), a Tianshou ``Collector`` with a DQN policy, and PettingZoo's seed and state
tests. Episodes are cut to 3 decisions (``horizon_s=3``) to keep each test to seconds; the
scenarios' disturbances, link failures, vehicles and platoon sizes are their own.
"""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from coalenv import scenarios
from coalenv.observation import CarObservationLayout
from coalenv.scenarios import SCENARIOS

ALL = list(SCENARIOS.values())
IDS = [s.name for s in ALL]
HORIZON_S = 3.0
STEPS = 3  # decisions per episode: one a second


def _scale(env) -> float:
    return env.unwrapped.options.reward_scale


@pytest.mark.parametrize("s", ALL, ids=IDS)
def test_sb3_ppo_trains_and_its_action_steps_the_env(s):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env(s.gym_id, n_envs=2, seed=0, env_kwargs={"horizon_s": HORIZON_S})
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(64)
    assert model.num_timesteps == 64
    env = gym.make(s.gym_id, horizon_s=HORIZON_S)
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    _, reward, *_, info = env.step(action)
    assert env.action_space.contains(action)
    assert reward == pytest.approx(-info["cost_total"] / _scale(env), rel=1e-12)
    assert info["cost_total"] == pytest.approx(info["cost_J_x"] + info["cost_J_e"] + info["cost_comm"], rel=1e-12)
    venv.close()
    env.close()


@pytest.mark.parametrize("s", ALL, ids=IDS)
def test_supersuit_to_sb3_gives_every_car_its_own_info(s):
    ss = pytest.importorskip("supersuit")
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    n = s.config.n_cars
    penv = scenarios.make_parallel(s.name, horizon_s=HORIZON_S)
    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(penv), 1, num_cpus=0, base_class="stable_baselines3")
    assert venv.num_envs == n
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=4 * n, n_epochs=1, device="cpu")
    model.learn(8 * n)
    assert model.num_timesteps == 8 * n
    venv.reset()
    steps = []
    for _ in range(STEPS):  # the third step ends the episode (and resets it)
        actions = np.array([venv.action_space.sample() for _ in range(n)])
        steps.append(venv.step(actions))
    _, _, dones, infos = steps[-1]
    assert dones.all() and not any(d.any() for _, _, d, _ in steps[:-1])
    assert all(len({id(i) for i in inf}) == n for *_, inf in steps)  # one dict per car
    # each car's own cost in the first step: its own, and they add up to the team's total
    first = steps[0][3]
    own = np.array([i["own_cost"] for i in first])
    assert np.isfinite(own).all() and len(set(own.tolist())) == n
    assert own.sum() == pytest.approx(first[0]["cost_total"], rel=1e-9)
    # each car's own terminal observation (the one-hot id differs)
    id_cols = CarObservationLayout(n, penv.max_degree).slices["id"]
    ids = np.array([i["terminal_observation"][id_cols] for i in infos])
    np.testing.assert_array_equal(ids, np.eye(n))
    venv.close()


@pytest.mark.parametrize("s", ALL, ids=IDS)
def test_torchrl_gymenv_and_the_vector_env_match_gymnasium(s):
    pytest.importorskip("torchrl")
    import torch
    from torchrl.envs import GymEnv, GymWrapper
    from torchrl.envs.utils import check_env_specs

    torch.manual_seed(0)
    env = GymEnv(s.gym_id, horizon_s=HORIZON_S)
    check_env_specs(env)
    env.set_seed(3)  # Gymnasium: reset(seed=3)
    td = env.rollout(10)
    assert td.batch_size == torch.Size([STEPS]) and td["next", "truncated"][-1].item()
    plain = gym.make(s.gym_id, horizon_s=HORIZON_S)
    plain.reset(seed=3)
    obs, _ = plain.reset()  # the rollout's own reset
    torch.testing.assert_close(td["observation"][0], torch.as_tensor(obs))
    for t in range(STEPS):
        obs, reward, *_ = plain.step(int(td["action"][t].argmax()))
        torch.testing.assert_close(td["next", "observation"][t], torch.as_tensor(obs))
        assert td["next", "reward"][t].item() == pytest.approx(reward, rel=1e-6)
    plain.close()

    venv = gym.make_vec(
        s.gym_id,
        num_envs=2,
        vectorization_mode="vector_entry_point",
        autoreset_mode=AutoresetMode.SAME_STEP,
        horizon_s=HORIZON_S,
    )
    wrapped = GymWrapper(venv)
    check_env_specs(wrapped)
    td = wrapped.rollout(2 * STEPS, break_when_any_done=False)
    assert td.batch_size == torch.Size([2, 2 * STEPS])
    done = td["next", "done"].squeeze(-1)
    assert torch.equal(done, torch.tensor([False, False, True] * 2).expand(2, 2 * STEPS))
    assert torch.isfinite(td["next", "reward"]).all() and (td["next", "reward"] < 0).all()
    wrapped.close()


@pytest.mark.parametrize("s", ALL, ids=IDS)
def test_torchrl_pettingzoo_wrapper(s):
    pytest.importorskip("torchrl")
    import torch
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    torch.manual_seed(0)
    penv = scenarios.make_parallel(s.name, horizon_s=HORIZON_S)
    env = PettingZooWrapper(env=penv, return_state=True, group_map=None)
    check_env_specs(env)
    env.set_seed(5)
    td = env.rollout(10)
    n = s.config.n_cars
    car = td["next", "car"]
    assert td.batch_size == torch.Size([STEPS]) and car.batch_size == torch.Size([STEPS, n])
    assert car["info", "coalition"].shape == (STEPS, n, n)
    reward = car["reward"].squeeze(-1)
    torch.testing.assert_close(reward, -car["info", "cost_total"] / penv.options.reward_scale)
    env.close()


@pytest.mark.parametrize("s", ALL, ids=IDS)
def test_tianshou_collector_with_a_dqn_policy(s):
    ts = pytest.importorskip("tianshou")
    import torch
    from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
    from tianshou.data import CollectStats
    from tianshou.utils.net.common import Net
    from tianshou.utils.space_info import SpaceInfo

    torch.manual_seed(0)
    envs = ts.env.DummyVectorEnv([lambda: gym.make(s.gym_id, horizon_s=HORIZON_S) for _ in range(2)])
    envs.seed(0)
    env = gym.make(s.gym_id, horizon_s=HORIZON_S)
    info = SpaceInfo.from_env(env)
    net = Net(
        state_shape=info.observation_info.obs_shape, action_shape=info.action_info.action_shape, hidden_sizes=[16]
    )
    policy = DiscreteQLearningPolicy(model=net, action_space=env.action_space, eps_training=0.5, eps_inference=0.5)
    buffer = ts.data.VectorReplayBuffer(100, 2)
    collector = ts.data.Collector[CollectStats](policy, envs, buffer, exploration_noise=True)
    stats = collector.collect(n_step=4 * STEPS, reset_before_collect=True)
    assert stats.n_collected_steps == 4 * STEPS and stats.n_collected_episodes == 4
    assert np.all(stats.lens == STEPS)
    batch, _ = buffer.sample(0)
    np.testing.assert_allclose(batch.rew, -batch.info.cost_total / _scale(env), rtol=1e-12)
    assert batch.info.coalition.shape == (4 * STEPS, s.config.n_cars)
    np.testing.assert_allclose(np.sort(stats.returns), np.sort(batch.rew.reshape(-1, STEPS).sum(1)))
    envs.close()


@pytest.mark.parametrize("s", ALL, ids=IDS)
def test_pettingzoo_seed_and_state_tests(s):
    from pettingzoo.test import parallel_seed_test
    from pettingzoo.test.state_test import state_test
    from pettingzoo.utils.conversions import parallel_to_aec

    parallel_seed_test(lambda: scenarios.make_parallel(s.name, horizon_s=HORIZON_S), num_cycles=10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # state_test warns about suspicious state spaces
        state_test(
            parallel_to_aec(scenarios.make_parallel(s.name, horizon_s=HORIZON_S)),
            scenarios.make_parallel(s.name, horizon_s=HORIZON_S),
            num_cycles=10,
        )
