"""Tianshou 2.x as a client, used as its README shows (procedural API), with no adapter of ours in between:
``DummyVectorEnv`` of ``gym.make("coalenv/Platoon-v0")``, a DQN algorithm, a ``Collector`` with a
``VectorReplayBuffer``, gradient updates and a one-epoch ``OffPolicyTrainer`` run.
"""

import pytest

pytest.importorskip("tianshou")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import tianshou as ts  # noqa: E402
import torch  # noqa: E402
from tianshou.algorithm import DQN  # noqa: E402
from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy  # noqa: E402
from tianshou.algorithm.optim import AdamOptimizerFactory  # noqa: E402
from tianshou.data import CollectStats  # noqa: E402
from tianshou.trainer import OffPolicyTrainerParams  # noqa: E402
from tianshou.utils.net.common import Net  # noqa: E402
from tianshou.utils.space_info import SpaceInfo  # noqa: E402
from tianshou.utils.torch_utils import policy_within_training_step  # noqa: E402

import coalenv  # noqa: E402, F401  (registers coalenv/Platoon-v0)

TASK = "coalenv/Platoon-v0"
NUM_TRAINING_ENVS = 2
EPISODE_STEPS = 20  # 20 s horizon, one decision a second


def make_dqn(env: gym.Env) -> DQN:
    space_info = SpaceInfo.from_env(env)
    net = Net(
        state_shape=space_info.observation_info.obs_shape,
        action_shape=space_info.action_info.action_shape,
        hidden_sizes=[64, 64],
    )
    policy = DiscreteQLearningPolicy(model=net, action_space=env.action_space, eps_training=0.1, eps_inference=0.05)
    return DQN(
        policy=policy, optim=AdamOptimizerFactory(lr=1e-3), gamma=0.9, n_step_return_horizon=3, target_update_freq=20
    )


def test_dqn_collector_buffer_and_training():
    torch.manual_seed(0)
    training_envs = ts.env.DummyVectorEnv([lambda: gym.make(TASK) for _ in range(NUM_TRAINING_ENVS)])
    training_envs.seed(0)
    env = gym.make(TASK)
    assert isinstance(env.action_space, gym.spaces.Discrete)
    algorithm = make_dqn(env)
    buffer = ts.data.VectorReplayBuffer(1000, NUM_TRAINING_ENVS)
    training_collector = ts.data.Collector[CollectStats](algorithm, training_envs, buffer, exploration_noise=True)

    stats = training_collector.collect(n_step=200, reset_before_collect=True)
    assert stats.n_collected_steps == 200
    # 100 steps per env = 5 whole episodes each
    assert stats.n_collected_episodes == 200 // EPISODE_STEPS
    assert np.all(stats.lens == EPISODE_STEPS)
    assert len(buffer) == 200

    batch, indices = buffer.sample(0)  # everything stored
    assert len(indices) == 200
    assert batch.obs.shape == (200, env.observation_space.shape[0])
    assert np.all(np.isfinite(batch.rew)) and np.all(batch.rew < 0)
    # the stored rewards are -cost_total / reward_scale, with the costs of the stored info
    np.testing.assert_allclose(batch.rew, -batch.info.cost_total / 1000.0, rtol=1e-12)
    np.testing.assert_allclose(
        batch.info.cost_total, batch.info.cost_J_x + batch.info.cost_J_e + batch.info.cost_comm, rtol=1e-12
    )
    assert batch.info.coalition.shape == (200, 4)
    assert batch.info.topology.shape == (200,)
    # no action was replaced, so the applied topology is the action taken
    assert not batch.info.action_replaced.any()
    np.testing.assert_array_equal(batch.info.topology, batch.act)
    assert np.sum(batch.truncated) == stats.n_collected_episodes and not batch.terminated.any()
    # the episode returns are the sums of the stored rewards
    np.testing.assert_allclose(np.sort(stats.returns), np.sort(batch.rew.reshape(-1, EPISODE_STEPS).sum(1)))

    # a few gradient steps outside of a trainer
    with policy_within_training_step(algorithm.policy):
        losses = [algorithm.update(buffer, sample_size=32).loss for _ in range(3)]
    assert all(np.isfinite(losses))

    # one tiny epoch of the off-policy trainer
    before = [p.detach().clone() for p in algorithm.policy.parameters()]
    result = algorithm.run_training(
        OffPolicyTrainerParams(
            training_collector=training_collector,
            max_epochs=1,
            epoch_num_steps=40,
            collection_step_num_env_steps=10,
            batch_size=32,
            update_step_num_gradient_steps_per_sample=0.1,
            show_progress=False,
            verbose=False,
        )
    )
    assert result.train_step == 40
    assert result.update_step == 4  # 4 collection steps of 10 env steps, 1 gradient step each
    assert len(buffer) == 240
    assert any(not torch.equal(a, b) for a, b in zip(before, algorithm.policy.parameters()))
    training_envs.close()
