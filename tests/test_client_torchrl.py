"""TorchRL as a client, used as its own docs show, with no adapter of ours in between.

- ``torchrl.envs.GymEnv("coalenv/Platoon-v0")`` (and with env keywords),
- ``torchrl.envs.libs.pettingzoo.PettingZooWrapper(env=coalenv.parallel_env())``,
- ``torchrl.envs.GymWrapper`` over the native vector env (``gym.make_vec(..., "vector_entry_point")``).
"""

import pytest

pytest.importorskip("torchrl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402
from torchrl.envs import GymEnv, GymWrapper  # noqa: E402
from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

import coalenv  # noqa: E402  (registers coalenv/Platoon-v0)

ENV_ID = "coalenv/Platoon-v0"
AGENTS = ["car_1", "car_2", "car_3", "car_4"]


@pytest.fixture(scope="module")
def plain():
    """The plain Gymnasium env: spaces, layout and reference trajectories."""
    env = gym.make(ENV_ID)
    yield env
    env.close()


def test_gymenv_check_specs_and_rollout(plain):
    torch.manual_seed(0)
    env = GymEnv(ENV_ID)
    check_env_specs(env)
    env.set_seed(0)
    td = env.rollout(50)
    n_obs, n_actions = plain.observation_space.shape[0], int(plain.action_space.n)
    # an episode is 20 decisions: the rollout stops at its end
    assert td.batch_size == torch.Size([20])
    assert td["observation"].shape == (20, n_obs) and td["observation"].dtype == torch.float64
    assert td["action"].shape == (20, n_actions)  # one-hot over Discrete(2^L)
    assert td["next", "reward"].shape == (20, 1)
    reward = td["next", "reward"]
    assert torch.isfinite(reward).all() and (reward < 0).all()
    assert td["next", "truncated"][-1].item() and not td["next", "done"][:-1].any()
    assert not td["next", "terminated"].any()
    # consecutive steps chain: the next observation is the following step's observation
    torch.testing.assert_close(td["observation"][1:], td["next", "observation"][:-1])


def test_gymenv_matches_gymnasium_from_the_same_seed(plain):
    torch.manual_seed(1)
    env = GymEnv(ENV_ID)
    env.set_seed(3)  # Gymnasium: reset(seed=3)
    td = env.rollout(4)  # resets once more, then takes random actions
    plain.reset(seed=3)
    obs, _ = plain.reset()
    torch.testing.assert_close(td["observation"][0], torch.as_tensor(obs))
    for t in range(4):
        action = int(td["action"][t].argmax())
        obs, reward, terminated, truncated, _ = plain.step(action)
        torch.testing.assert_close(td["next", "observation"][t], torch.as_tensor(obs))
        assert td["next", "reward"][t].item() == pytest.approx(reward, rel=1e-6)
        assert td["next", "terminated"][t].item() == terminated and td["next", "truncated"][t].item() == truncated


def test_gymenv_passes_env_keywords():
    # GymEnv first tries gym.make(..., frameskip=1) and relies on the TypeError that names 'frameskip'
    env = GymEnv(ENV_ID, horizon_s=5.0)
    check_env_specs(env)
    td = env.rollout(50)
    assert td.batch_size == torch.Size([5])  # 5 s horizon = 5 decisions
    assert td["next", "truncated"][-1].item()
    with pytest.raises(TypeError, match="not_an_option"):
        GymEnv(ENV_ID, not_an_option=1)


def test_pettingzoo_wrapper_parallel_env():
    torch.manual_seed(0)
    env = PettingZooWrapper(env=coalenv.parallel_env(), return_state=True, group_map=None)
    assert env.group_map == {"car": AGENTS}
    check_env_specs(env)
    env.set_seed(5)  # PettingZoo: reset(seed=5)
    td = env.rollout(50)
    assert td.batch_size == torch.Size([20])
    assert td["next", "done"][-1].item() and not td["next", "done"][:-1].any()
    pz = coalenv.parallel_env()
    n_obs = pz.observation_space("car_1").shape[0]
    n_act = pz.action_space("car_1").shape[0]
    car = td["next", "car"]
    assert car.batch_size == torch.Size([20, 4])
    assert car["observation"].shape == (20, 4, n_obs)
    assert car["reward"].shape == (20, 4, 1)
    assert td["car", "action"].shape == (20, 4, n_act)  # MultiDiscrete([2] * D), categorical
    assert td["next", "state"].shape == (20, pz.state_space.shape[0])
    assert car["info", "coalition"].shape == (20, 4, 4)
    reward = car["reward"].squeeze(-1)
    assert torch.isfinite(reward).all() and (reward < 0).all()
    # team reward: every car gets Platoon-v0's reward, -(cost_total) / 1000
    assert (reward == reward[:, :1]).all()
    torch.testing.assert_close(reward, -car["info", "cost_total"] / 1000.0)

    # the same trajectory from the plain PettingZoo env with the same seed and actions
    pz.reset(seed=5)
    observations, _ = pz.reset()
    torch.testing.assert_close(td["state"][0], torch.as_tensor(pz.state()))
    for i, agent in enumerate(AGENTS):
        torch.testing.assert_close(td["car", "observation"][0, i], torch.as_tensor(observations[agent]))
    for t in range(3):
        actions = {agent: td["car", "action"][t, i].numpy() for i, agent in enumerate(AGENTS)}
        observations, rewards, _, _, _ = pz.step(actions)
        for i, agent in enumerate(AGENTS):
            torch.testing.assert_close(car["observation"][t, i], torch.as_tensor(observations[agent]))
            assert car["reward"][t, i].item() == pytest.approx(rewards[agent], rel=1e-6)
    pz.close()


@pytest.mark.parametrize("mode", [AutoresetMode.DISABLED, AutoresetMode.SAME_STEP], ids=str)
def test_gymwrapper_native_vector_env(plain, mode):
    torch.manual_seed(0)
    venv = gym.make_vec(ENV_ID, num_envs=4, vectorization_mode="vector_entry_point", autoreset_mode=mode, horizon_s=3.0)
    env = GymWrapper(venv)
    assert env.batch_size == torch.Size([4])
    check_env_specs(env)
    env.set_seed(11)  # Gymnasium: reset(seed=11), sub-env i seeded 11 + i
    td = env.rollout(10, break_when_any_done=False)  # episodes of 3 decisions: three resets
    n_obs = plain.observation_space.shape[0]
    assert td.batch_size == torch.Size([4, 10])
    assert td["observation"].shape == (4, 10, n_obs)
    assert td["next", "reward"].shape == (4, 10, 1)
    reward = td["next", "reward"]
    assert torch.isfinite(reward).all() and (reward < 0).all()
    done = td["next", "done"].squeeze(-1)
    ends = torch.tensor([False, False, True] * 3 + [False])
    assert torch.equal(done, ends.expand(4, 10))
    assert torch.equal(td["next", "truncated"].squeeze(-1), done) and not td["next", "terminated"].any()

    # time feature k / horizon: 0, 1/3, 2/3 and the final observation 1; the step after an end is a reset
    i_time = plain.unwrapped.observation_layout.slices["time"].start
    time = td["observation"][..., i_time]
    expected = torch.tensor([0.0, 1 / 3, 2 / 3] * 3 + [0.0], dtype=torch.float64).expand(4, 10)
    torch.testing.assert_close(time, expected)
    torch.testing.assert_close(td["next", "observation"][..., i_time], expected + 1 / 3)
    within = ~done[:, :-1]
    torch.testing.assert_close(td["observation"][:, 1:][within], td["next", "observation"][:, :-1][within])

    # sub-env i is the single env seeded 11 + i, with the same actions
    for i in range(4):
        single = gym.make(ENV_ID, horizon_s=3.0)
        single.reset(seed=11 + i)
        obs, _ = single.reset()
        np.testing.assert_allclose(td["observation"][i, 0].numpy(), obs, rtol=1e-9, atol=1e-12)
        for t in range(3):
            obs, r, *_ = single.step(int(td["action"][i, t].argmax()))
            np.testing.assert_allclose(td["next", "observation"][i, t].numpy(), obs, rtol=1e-9, atol=1e-12)
            assert td["next", "reward"][i, t].item() == pytest.approx(r, rel=1e-5)
        single.close()
    env.close()
