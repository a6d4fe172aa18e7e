import numpy as np
import pytest

from baselines import FixedTopology, LMISwitcher, RandomTopology
from coalenv.experiment import PAPER_HORIZON_S, paper_initial_condition, reproduce, run_closed_loop
from coalenv.observation import ObservationLayout


class _FakeEnv:
    def __init__(self, table, layout, fmt="discrete"):
        self.gain_table = table
        self.observation_layout = layout
        self.action_format = fmt

    @property
    def unwrapped(self):
        return self


def _layout(table, privileged=False):
    return ObservationLayout.for_config(table.config, 2000, privileged)


def test_lmi_switcher_through_observations_reproduces_the_experiment(paper_table):
    """The policy decides from the encoded observation exactly as the rule does."""
    layout = _layout(paper_table, privileged=True)
    pol = LMISwitcher.from_env(_FakeEnv(paper_table, layout))
    rng = np.random.default_rng(0)

    def chooser(k, xhat, u, rho, current):
        # the true state slot is filled with noise: the policy must not look at it
        obs = layout.encode(xhat, u, rho, current, k, x=rng.normal(size=12) * 100)
        action, _ = pol.predict(obs)
        return int(action)

    x0, xhat0 = paper_initial_condition()
    via_obs = run_closed_loop(paper_table, chooser, x0, xhat0, int(PAPER_HORIZON_S / 0.01))
    ref = reproduce(paper_table)["coalitional"]
    assert via_obs.topologies == ref.topologies
    assert via_obs.J_x == ref.J_x and via_obs.J_e == ref.J_e and via_obs.comm == ref.comm


def test_observation_roundtrip_is_exact(paper_table, rng):
    layout = _layout(paper_table)
    xhat, u, rho = rng.normal(size=12) * 7, rng.normal(size=4), 123.456
    f = layout.decode(layout.encode(xhat, u, rho, 5, 300))
    assert np.array_equal(f["xhat"], xhat) and np.array_equal(f["u"], u)
    assert f["rho"] == rho and f["topology"] == 5
    with pytest.raises(ValueError, match="expected last dimension"):
        layout.decode(np.zeros(3))


def test_fixed_and_random_policies(paper_table, rng):
    layout = _layout(paper_table)
    obs = np.stack([layout.encode(rng.normal(size=12), rng.normal(size=4), 1.0, 7, 0) for _ in range(5)])
    cen = FixedTopology.from_env(_FakeEnv(paper_table, layout), "centralized")
    dec = FixedTopology.from_env(_FakeEnv(paper_table, layout), "decentralized")
    a, state = cen.predict(obs, state="s")
    assert a.tolist() == [7] * 5 and state == "s"
    assert dec.predict(obs[0])[0] == 0 and np.asarray(dec.predict(obs[0])[0]).shape == ()
    bits = FixedTopology(paper_table.config, layout, 0b101, action_format="multibinary").predict(obs)[0]
    assert bits.shape == (5, 3) and bits[0].tolist() == [1, 0, 1]
    r1 = RandomTopology.from_env(_FakeEnv(paper_table, layout), seed=3).predict(obs)[0]
    r2 = RandomTopology.from_env(_FakeEnv(paper_table, layout), seed=3).predict(obs)[0]
    assert r1.tolist() == r2.tolist() and set(r1.tolist()) <= set(paper_table.masks)
    with pytest.raises(ValueError, match="bitmask"):
        FixedTopology(paper_table.config, layout, 8)
    with pytest.raises(ValueError, match="expected shape"):
        cen.predict(np.zeros((2, 2, layout.size)))
    with pytest.raises(TypeError, match="gain_table"):
        LMISwitcher.from_env(object())


def test_lmi_switcher_batch_matches_single(paper_table, rng):
    layout = _layout(paper_table)
    pol = LMISwitcher(paper_table, layout)
    obs = np.stack(
        [layout.encode(rng.normal(size=12) * 3, rng.normal(size=4), float(rng.uniform(0, 50)), 7, 0) for _ in range(6)]
    )
    batch = pol.predict(obs)[0]
    single = [int(pol.predict(o)[0]) for o in obs]
    assert batch.tolist() == single
