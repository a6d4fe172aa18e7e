import gymnasium as gym
import numpy as np
import pytest

from coalenv.vector_env import PlatoonVectorEnv

K = 5


def make_vec(**kw):
    return gym.make_vec("coalenv/Platoon-v0", num_envs=K, vectorization_mode="vector_entry_point", **kw)


@pytest.mark.parametrize(
    "kw",
    [{}, {"leader": "random", "process_noise": 0.02, "measurement_noise": 0.01}, {"action_format": "multibinary"}],
)
def test_vector_env_equals_k_single_envs_with_autoreset(kw):
    venv = make_vec(horizon_s=7.0, **kw)
    assert isinstance(venv.unwrapped, PlatoonVectorEnv)
    envs = [gym.make("coalenv/Platoon-v0", horizon_s=7.0, **kw) for _ in range(K)]
    ov, _ = venv.reset(seed=3)
    for i, e in enumerate(envs):
        np.testing.assert_array_equal(e.reset(seed=3 + i)[0], ov[i])
    rng = np.random.default_rng(0)
    multi = kw.get("action_format") == "multibinary"
    done = [False] * K
    resets = 0
    for _ in range(30):
        acts = rng.integers(0, 2, size=(K, 3)) if multi else rng.integers(0, 8, size=K)
        ov, rv, tv, trv, iv = venv.step(acts)
        for i, e in enumerate(envs):
            if done[i]:  # NEXT_STEP autoreset: this step resets, reward 0
                o, r, te, tr = e.reset()[0], 0.0, False, False
                assert iv["cost_total"][i] == 0.0 and iv["cost_J_x"][i] == 0.0
                resets += 1
            else:
                o, r, te, tr, info = e.step(acts[i] if multi else int(acts[i]))
                assert iv["cost_J_x"][i] == pytest.approx(info["cost_J_x"], rel=1e-12)
                assert iv["topology"][i] == info["topology"]
            done[i] = te or tr
            np.testing.assert_allclose(ov[i], o, rtol=1e-12, atol=1e-13)
            assert rv[i] == pytest.approx(r, rel=1e-12, abs=1e-15)
            assert (tv[i], trv[i]) == (te, tr)
    assert resets >= K  # every env went through at least one autoreset


def test_vector_env_spaces_and_bad_actions():
    venv = make_vec()
    assert venv.action_space.shape == (K,) and venv.observation_space.shape == (K, 22)
    with pytest.raises(RuntimeError, match="before reset"):
        venv.step(np.full(K, 7))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="expected an element of"):
        venv.step(np.full(K, 8))
    with pytest.raises(ValueError, match="expected an element of"):
        venv.step(np.full(K + 1, 7))
    with pytest.raises(ValueError, match="num_envs"):
        PlatoonVectorEnv(num_envs=0)


def test_vector_env_reset_options_and_partial_reset():
    venv = make_vec()
    x0 = np.arange(12, dtype=float) / 10
    obs, info = venv.reset(seed=0, options={"initial_state": x0})
    assert np.all(info["rho"] == 0.0)
    np.testing.assert_allclose(obs[:, :12], np.tile(x0 * 0.25, (K, 1)))
    venv.step(np.full(K, 7))
    mask = np.array([True, False, False, False, True])
    obs2, _ = venv.reset(options={"reset_mask": mask, "initial_state": np.zeros(12)})
    assert np.all(obs2[mask, :12] == 0) and np.all(obs2[~mask, -1] > 0)
    with pytest.raises(ValueError, match="initial_state"):
        venv.reset(options={"initial_state": np.zeros((K, 3))})
