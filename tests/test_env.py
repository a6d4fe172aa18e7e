import dataclasses
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

import coalenv
from baselines import LMISwitcher
from coalenv.env import PlatoonEnv, leader_profile
from coalenv.gains import GainTable

DISTURBED = {"leader": "random", "process_noise": 0.02, "measurement_noise": 0.01}


def rollout(env, actions, seed):
    out = []
    obs, _ = env.reset(seed=seed)
    out.append(obs)
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        out.append((obs, r, te, tr, info["cost_total"]))
        if te or tr:
            obs, _ = env.reset()
            out.append(obs)
    return out


def same(a, b, rtol=0.0):
    for x, y in zip(a, b):
        if isinstance(x, tuple):
            np.testing.assert_allclose(x[0], y[0], rtol=rtol, atol=1e-12 if rtol else 0)
            assert x[1] == pytest.approx(y[1], rel=rtol, abs=0) and x[2:4] == y[2:4]
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-12 if rtol else 0)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"action_format": "multibinary", "observe": "true"}, DISTURBED, {"info_certificate": True}],
)
def test_gymnasium_and_sb3_check_env_without_warnings(kwargs):
    from gymnasium.utils.env_checker import check_env

    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("coalenv/Platoon-v0", **kwargs).unwrapped)
        sb3.check_env(gym.make("coalenv/Platoon-v0", **kwargs).unwrapped)


def test_registration_is_idempotent_and_spec_entry_points():
    coalenv._register()
    coalenv._register()
    spec = gym.spec("coalenv/Platoon-v0")
    assert spec.entry_point == "coalenv.env:PlatoonEnv"
    assert spec.vector_entry_point == "coalenv.vector_env:PlatoonVectorEnv"


@pytest.mark.parametrize("kwargs", [{}, DISTURBED])
def test_same_seed_same_rollout_and_pickle_roundtrip(kwargs):
    rng = np.random.default_rng(0)
    acts = rng.integers(0, 8, size=45).tolist()
    a = rollout(gym.make("coalenv/Platoon-v0", **kwargs), acts, seed=7)
    b = rollout(gym.make("coalenv/Platoon-v0", **kwargs), acts, seed=7)
    same(a, b)
    c = rollout(gym.make("coalenv/Platoon-v0", **kwargs), acts, seed=8)
    assert not np.array_equal(a[0], c[0])
    env = gym.make("coalenv/Platoon-v0", **kwargs)
    env.reset(seed=3)
    for x in acts[:5]:
        env.step(x)
    twin = pickle.loads(pickle.dumps(env))
    for x in acts[5:15]:
        o1, r1, *_ = env.step(x)
        o2, r2, *_ = twin.step(x)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


def test_closed_form_and_step_paths_agree():
    rng = np.random.default_rng(1)
    acts = rng.integers(0, 8, size=40).tolist()
    a = rollout(gym.make("coalenv/Platoon-v0"), acts, seed=11)
    b = rollout(gym.make("coalenv/Platoon-v0", integrator="steps"), acts, seed=11)
    same(a, b, rtol=1e-9)


@pytest.mark.parametrize("integrator", ["auto", "steps"])
def test_lmi_switcher_through_the_env_gives_reproduce_numbers(paper_table, integrator):
    from coalenv.experiment import reproduce

    ref = reproduce(paper_table)["coalitional"]
    env = gym.make("coalenv/Platoon-v0", initial="paper", integrator=integrator)
    pol = LMISwitcher.from_env(env)
    obs, _ = env.reset()
    jx = je = comm = 0.0
    seq = []
    done = False
    while not done:
        a, _ = pol.predict(obs)
        obs, r, te, tr, info = env.step(a)
        c = {k: info[f"cost_{k}"] for k in ("J_x", "J_e", "comm", "total")}
        assert r == pytest.approx(-c["total"] / 1000.0, rel=1e-15)
        jx, je, comm = jx + c["J_x"], je + c["J_e"], comm + c["comm"]
        seq.append(int(a))
        done = te or tr
    assert seq == ref.topologies
    assert jx == pytest.approx(ref.J_x, rel=1e-12)
    assert je == pytest.approx(ref.J_e, rel=1e-12)
    assert comm == pytest.approx(ref.comm, rel=1e-12)


def test_bad_actions_name_the_space():
    env = gym.make("coalenv/Platoon-v0")
    env.reset(seed=0)
    for bad in (8, -1, 2.5, "7", [1, 1, 1]):
        with pytest.raises(ValueError, match=r"expected an element of Discrete\(8\)"):
            env.step(bad)
    env.step(np.int64(7))  # numpy integers are fine
    mb = gym.make("coalenv/Platoon-v0", action_format="multibinary")
    mb.reset(seed=0)
    for bad in ([1, 1], [1, 2, 0], 5):
        with pytest.raises(ValueError, match=r"expected an element of MultiBinary\(3\)"):
            mb.step(bad)
    assert mb.step(np.array([1, 0, 1]))[4]["topology"] == 0b101


def test_bad_reset_options():
    env = gym.make("coalenv/Platoon-v0")
    with pytest.raises(ValueError, match=r"initial_state: expected shape \(12,\)"):
        env.reset(options={"initial_state": np.zeros(5)})
    with pytest.raises(ValueError, match="initial_estimate: expected finite values"):
        env.reset(options={"initial_state": np.zeros(12), "initial_estimate": np.full(12, np.nan)})
    with pytest.raises(ValueError, match="initial_state: expected finite"):
        env.reset(options={"initial_state": np.full(12, np.inf)})
    with pytest.raises(ValueError, match="unknown key"):
        env.reset(options={"initial_stat": np.zeros(12)})
    with pytest.raises(ValueError, match="exceeds diverge_bound"):
        env.reset(options={"initial_state": np.full(12, 1e5)})
    obs, info = env.reset(options={"initial_state": np.ones(12)})
    assert info["rho"] == 0.0  # estimate = state when not given
    u = env.unwrapped.state
    np.testing.assert_array_equal(u["x"], np.ones(12))


def test_step_after_the_end_is_an_error():
    env = gym.make("coalenv/Platoon-v0", horizon_s=2.0)
    env.reset(seed=0)
    assert env.step(7)[3] is False
    assert env.step(7)[3] is True
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(7)


def test_divergence_ends_with_a_finite_penalty(paper_table):
    bad = {m: dataclasses.replace(g, Kx=g.Kx * 60.0) for m, g in paper_table.items()}
    table = GainTable(paper_table.config, paper_table.options, bad)
    env = PlatoonEnv(gain_table=table, diverge_penalty=1e8)
    env.reset(seed=0)
    for _ in range(20):
        obs, r, te, tr, info = env.step(7)
        assert np.isfinite(r) and np.all(np.isfinite(obs))
        if te:
            break
    assert te and info["diverged"] and r == -1e8 / 1000.0 and not tr


def test_observation_stays_in_the_space_and_decodes_to_the_state():
    env = gym.make("coalenv/Platoon-v0", observe="true")
    lay = env.unwrapped.observation_layout
    rng = np.random.default_rng(5)
    obs, _ = env.reset(seed=5)
    for _ in range(60):
        assert env.observation_space.contains(obs)
        st = env.unwrapped.state
        f = lay.decode(obs)
        np.testing.assert_allclose(f["xhat"], st["xhat"], rtol=1e-12, atol=1e-12)
        assert f["rho"] == pytest.approx(st["rho"], rel=1e-15) and f["topology"] == st["topology"]
        obs, r, te, tr, info = env.step(int(rng.integers(0, 8)))
        if te or tr:
            obs, _ = env.reset()


def test_certificate_info(paper_table):
    env = gym.make("coalenv/Platoon-v0", initial="paper", info_certificate=True)
    pol = LMISwitcher.from_env(env)
    obs, _ = env.reset()
    a, _ = pol.predict(obs)
    _, _, _, _, info = env.step(a)
    assert info["r"].shape == (8,) and info["keeps_certificate"]
    assert int(a) == int(np.argmin(info["r"]))
    env.reset()
    _, _, _, _, info = env.step(0)  # decentralized at the start is worse than staying at Λ7
    assert info["r"][0] > info["r"][7] and not info["keeps_certificate"]


def test_leader_profiles_and_noise():
    zero = {"initial_state": np.zeros(12)}
    calm = gym.make("coalenv/Platoon-v0")
    calm.reset(options=zero)
    assert calm.step(7)[4]["cost_J_x"] == 0.0
    brake = gym.make("coalenv/Platoon-v0", leader="brake", leader_amplitude=3.0, leader_period_s=8.0)
    brake.reset(options=zero)
    costs = [brake.step(7)[4]["cost_J_x"] for _ in range(4)]
    assert costs[0] == 0.0 and costs[1] == 0.0 and costs[2] > 0.0  # braking starts at t = 2 s
    opts = coalenv.env.EnvOptions(leader="brake", leader_amplitude=3.0, leader_period_s=8.0)
    np.testing.assert_array_equal(leader_profile(opts, np.array([1.9, 2.0, 3.9, 4.0, 5.9, 6.0])), [0, -3, -3, 3, 3, 0])
    noisy = gym.make("coalenv/Platoon-v0", process_noise=0.01)
    noisy.reset(seed=1, options=zero)
    c1 = noisy.step(7)[4]["cost_J_x"]
    noisy.reset(seed=2, options=zero)
    c2 = noisy.step(7)[4]["cost_J_x"]
    assert c1 > 0 and c2 > 0 and c1 != c2


def test_bad_env_options():
    with pytest.raises(ValueError, match="leader: expected one of"):
        gym.make("coalenv/Platoon-v0", leader="wobble")
    with pytest.raises(ValueError, match="horizon_s: expected a finite value > 0"):
        gym.make("coalenv/Platoon-v0", horizon_s=-1.0)
    with pytest.raises(ValueError, match="unknown key"):
        gym.make("coalenv/Platoon-v0", horizn_s=5.0)
    with pytest.raises(TypeError, match="PlatoonConfig"):
        gym.make("coalenv/Platoon-v0", config={"n_cars": 3})


def test_render_rgb_array():
    pytest.importorskip("matplotlib")
    env = gym.make("coalenv/Platoon-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.step(3)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 100
    assert img.std() > 0  # something was drawn
    env.close()


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), actions=st.lists(st.integers(0, 7), min_size=1, max_size=20))
def test_shield_never_applies_a_topology_that_breaks_the_certificate(seed, actions):
    env = gym.make("coalenv/PlatoonShielded-v0")
    base = env.unwrapped
    env.reset(seed=seed)
    for a in actions:
        r = base.certificate_bounds()
        current = base.state["topology"]
        _, _, te, tr, info = env.step(a)
        applied = info["topology"]
        assert r[applied] <= r[current]
        assert info["shielded"] == (not r[a] <= r[current]) and info["requested_topology"] == a
        assert applied == (a if not info["shielded"] else current)
        if te or tr:
            break


def test_short_horizon_observation_stays_in_the_space():
    env = gym.make("coalenv/Platoon-v0", horizon_s=0.3)  # one decision of 1 s
    obs, _ = env.reset(seed=0)
    obs, _, _, tr, _ = env.step(7)
    assert tr and env.observation_space.contains(obs)


def test_lmi_switcher_through_every_env_gives_reproduce_numbers(paper_table):
    """The paper's run through the plant-step path is bit for bit `coalenv reproduce`'s; the vector
    and PettingZoo envs (closed form, one core) agree with it to round-off."""
    from coalenv.experiment import reproduce

    ref = reproduce(paper_table)["coalitional"]
    steps = gym.make("coalenv/Platoon-v0", initial="paper", integrator="steps")
    pol = LMISwitcher.from_env(steps)
    obs, _ = steps.reset()
    totals = {"J_x": 0.0, "J_e": 0.0, "comm": 0.0}
    done = False
    while not done:
        obs, _, te, tr, info = steps.step(pol.predict(obs)[0])
        for k in totals:
            totals[k] += info[f"cost_{k}"]
        done = te or tr
    assert (totals["J_x"], totals["J_e"], totals["comm"]) == (ref.J_x, ref.J_e, ref.comm)

    venv = gym.make_vec("coalenv/Platoon-v0", num_envs=3, vectorization_mode="vector_entry_point", initial="paper")
    obs, _ = venv.reset(seed=0)
    jx, seq = np.zeros(3), []
    for _ in range(len(ref.topologies)):
        a, _ = pol.predict(obs)
        obs, _, te, tr, info = venv.step(a)
        jx += info["cost_J_x"]
        seq.append(int(a[0]))
    assert seq == ref.topologies and tr.all()
    np.testing.assert_allclose(jx, ref.J_x, rtol=1e-12)

    penv = coalenv.parallel_env(initial="paper")
    penv.reset(seed=0)
    je, seq = 0.0, []
    while penv.agents:
        mask = int(pol.predict(penv.state())[0])
        # every car asks for its links that are on in the switcher's topology
        acts = {
            a: np.array([mask >> k & 1 for k in own] + [0] * (penv.max_degree - len(own)))
            for a, own in zip(penv.possible_agents, penv.own_links)
        }
        _, _, _, _, infos = penv.step(acts)
        je += infos["car_1"]["cost_J_e"]
        seq.append(infos["car_1"]["topology"])
    assert seq == ref.topologies
    assert je == pytest.approx(ref.J_e, rel=1e-12)
