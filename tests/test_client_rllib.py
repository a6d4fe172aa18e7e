"""RLlib as a client of the PettingZoo env: one PPO iteration, one policy shared by all cars, on
every named scenario.

Runs where ``ray[rllib]`` is installed (``.ci/rllib`` builds such a virtual env, with the
gymnasium that RLlib pins); skipped elsewhere.
"""

import math

import pytest

pytest.importorskip("ray.rllib")

import ray  # noqa: E402
from ray.rllib.algorithms.ppo import PPOConfig  # noqa: E402
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv  # noqa: E402
from ray.tune.registry import register_env  # noqa: E402

import coalenv  # noqa: E402
from coalenv import scenarios  # noqa: E402


@pytest.fixture(scope="module")
def ray_session():
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_USAGE_STATS_ENABLED", "0")  # no network here
        # address="local": a Ray instance of its own, even where another one runs (a sweep, say)
        ray.init(address="local", num_cpus=1, include_dashboard=False, ignore_reinit_error=True, log_to_driver=False)
        try:
            yield
        finally:
            ray.shutdown()


@pytest.mark.parametrize("scenario", scenarios.names())
def test_ppo_one_iteration_with_a_shared_policy(ray_session, scenario):
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if scenario == "paper":  # the plain env, as the PettingZoo docs make it
            register_env("coalenv_ma", lambda cfg: ParallelPettingZooEnv(coalenv.parallel_env(**cfg)))
        else:  # a named scenario: its links, vehicles, disturbances and size
            register_env("coalenv_ma", lambda cfg: ParallelPettingZooEnv(scenarios.make_parallel(scenario, **cfg)))
        config = (
            PPOConfig()
            .environment("coalenv_ma", env_config={"horizon_s": 5.0})
            .framework("torch")
            .env_runners(num_env_runners=0)
            .multi_agent(
                policies={"shared"},
                policy_mapping_fn=lambda agent_id, *args, **kwargs: "shared",
            )
            .training(train_batch_size_per_learner=200, minibatch_size=50, num_epochs=1)
            .debugging(seed=0)
        )
        algo = config.build_algo()
        try:
            result = algo.train()
        finally:
            algo.stop()
    finally:
        torch.set_num_threads(threads)

    runners = result["env_runners"]
    assert runners["num_env_steps_sampled"] > 0
    assert result["num_env_steps_sampled_lifetime"] > 0
    assert "shared" in result["learners"]
    # horizon_s=5 is 5 decisions: the 200 sampled steps hold whole episodes
    assert runners["num_episodes"] > 0
    ret = runners["episode_return_mean"]  # summed over the cars
    assert math.isfinite(ret) and ret < 0, ret
