"""The simulation core: its affine readout on every path, and faults that leave the state as it was."""

import numpy as np
import pytest

from coalenv.core import Disturbance, PlatoonCore
from coalenv.errors import ConfigError
from coalenv.kernels import row_indices, sort_by_topology, topology_groups


def _core(table, rows, rng, bias=True, scale=1.0, **kw):
    n = 7 * table.config.n_cars
    M = 1 << table.config.n_links
    nx = table.config.n_x
    readout = rng.normal(size=(M, n, 5))
    x0, xhat0 = rng.normal(size=(2, rows, nx)) * scale
    b = rng.normal(size=(M, 5)) if bias else None
    core = PlatoonCore(table, rows, horizon_steps=10_000, readout=readout, readout_bias=b, **kw)
    core.reset(None, x0, xhat0)
    return core, readout, b


def test_outputs_are_the_affine_readout_of_the_next_state_on_every_path(paper_table, rng):
    R = 9
    core, readout, b = _core(paper_table, R, rng)
    masks = rng.integers(0, 8, size=R)
    res = core.advance(masks)  # closed form, rows of several topologies
    want = np.einsum("ki,kie->ke", res.xi, readout[masks]) + b[masks]
    np.testing.assert_allclose(res.outputs, want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(core.read(), want, rtol=1e-12, atol=1e-12)
    one = core.advance_one(int(masks[0]), row=0)  # the one-row fast path
    np.testing.assert_allclose(one.outputs, one.xi @ readout[masks[0]] + b[masks[0]], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(core.read(0), one.outputs, rtol=1e-12, atol=1e-12)
    T = paper_table.config.period_steps
    dist = Disturbance(rng.normal(size=(R, T)) * 0.1)
    res = core.advance(masks, dist)  # plant step by plant step
    want = np.einsum("ki,kie->ke", res.xi, readout[masks]) + b[masks]
    np.testing.assert_allclose(res.outputs, want, rtol=1e-12, atol=1e-12)


def test_a_bias_does_not_change_the_dynamics_and_zero_bias_is_no_bias(paper_table):
    a, _, _ = _core(paper_table, 4, np.random.default_rng(3), bias=True)
    c, _, _ = _core(paper_table, 4, np.random.default_rng(3), bias=False)
    for masks in ([7, 0, 3, 5], [2, 2, 2, 2]):
        ra, rc = a.advance(np.array(masks)), c.advance(np.array(masks))
        assert np.array_equal(ra.xi, rc.xi) and np.array_equal(ra.total, rc.total)
        assert np.array_equal(ra.rho, rc.rho)


def test_a_diverged_row_reads_out_its_cleared_state_with_the_bias(paper_table, rng):
    core, readout, b = _core(paper_table, 2, rng, scale=0.01, diverge_bound=10.0)
    T = paper_table.config.period_steps
    res = core.advance(np.array([7, 1]), Disturbance(np.full((2, T), 1e6)))
    assert res.diverged.all()
    np.testing.assert_allclose(res.outputs, np.einsum("ki,kie->ke", res.xi, readout[[7, 1]]) + b[[7, 1]])


@pytest.mark.parametrize(
    "bias, match",
    [
        (np.zeros(4), r"readout_bias: expected finite values of shape \(5,\) or \(8, 5\)"),
        (np.full(5, np.nan), "finite"),
    ],
)
def test_a_bad_readout_bias_is_refused_by_name(paper_table, bias, match):
    with pytest.raises(ConfigError, match=match):
        PlatoonCore(paper_table, 1, horizon_steps=10, readout=np.zeros((28, 5)), readout_bias=bias)
    with pytest.raises(ConfigError, match="readout_bias: given without a readout"):
        PlatoonCore(paper_table, 1, horizon_steps=10, readout_bias=np.zeros(5))


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e6])
def test_a_refused_reset_leaves_the_row_as_it_was(paper_table, rng, bad):
    core = PlatoonCore(paper_table, 1, horizon_steps=10_000, diverge_bound=1e3)
    nx = paper_table.config.n_x
    core.reset(0, rng.normal(size=nx), rng.normal(size=nx))
    core.advance_one(5)
    before = core.state_of(0)
    x = rng.normal(size=nx)
    x[2] = bad
    with pytest.raises(ConfigError, match="finite values" if not np.isfinite(bad) else "exceeds diverge_bound"):
        core.reset(0, x, x)
    after = core.state_of(0)
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_rows_sorted_by_topology_are_a_stable_grouping(rng):
    masks = rng.integers(0, 8, size=50)
    order, spans = sort_by_topology(masks, 8)
    assert np.array_equal(order, np.argsort(masks, kind="stable"))
    for mask, pos in topology_groups(order, spans):
        assert np.array_equal(pos, np.flatnonzero(masks == mask))
    assert sort_by_topology(np.full(4, 3), 8) == (None, [(3, 0, 4)])
    with pytest.raises(ConfigError, match=r"rows: expected indices in \[0, 3\)"):
        row_indices(np.array([0, 3]), 3)


def test_a_batched_reset_gives_every_row_the_rho_of_a_one_row_reset(paper_table, rng):
    # ρ0 = e0ᵀ𝐏e0 must not depend on how many rows are reset together: vector and single envs agree exactly
    R = 400
    nx = paper_table.config.n_x
    x0, xhat0 = rng.normal(size=(2, R, nx)) * 3.0
    many = PlatoonCore(paper_table, R, horizon_steps=100)
    many.reset(None, x0, xhat0)
    one = PlatoonCore(paper_table, 1, horizon_steps=100)
    rho = []
    for i in range(R):
        one.reset(0, x0[i], xhat0[i])
        rho.append(one.rho[0])
    np.testing.assert_array_equal(many.rho, np.array(rho))
    e = xhat0 - x0
    np.testing.assert_allclose(many.rho, np.einsum("ki,ij,kj->k", e, one.pbold, e), rtol=1e-13)


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_env_carries_on_alone_and_its_state_follows_its_steps(how):
    import copy
    import pickle

    import gymnasium as gym

    import coalenv

    def dup(x):
        return copy.deepcopy(x) if how == "deepcopy" else pickle.loads(pickle.dumps(x))

    env = gym.make("coalenv/Platoon-v0").unwrapped
    env.reset(seed=0)
    for a in (7, 3):
        env.step(a)
    twin = dup(env)
    before = env.state
    for a in (5, 1, 6):
        obs = twin.step(a)[0]
        # the copy's state is its own and moves with its steps: x̂ (scaled) is the observation's
        np.testing.assert_allclose(twin.state["xhat"] * 0.25, obs[:12], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(twin.core.xi[0, :16], np.concatenate([twin.state["x"], twin.state["u"]]), rtol=0)
    assert env.state["k"] == before["k"] and np.array_equal(env.state["x"], before["x"])  # the original did not move
    for a in (5, 1, 6):
        env.step(a)
    np.testing.assert_array_equal(env.state["x"], twin.state["x"])

    pz = coalenv.parallel_env()
    pz.reset(seed=1)
    acts = {a: np.ones(2, dtype=np.int64) for a in pz.possible_agents}
    pz.step(acts)
    other = dup(pz)
    pz.step(acts)
    other.step(acts)
    np.testing.assert_array_equal(other.state(), pz.state())

    venv = gym.make_vec("coalenv/Platoon-v0", num_envs=3, vectorization_mode="vector_entry_point").unwrapped
    venv.reset(seed=2)
    copied = dup(venv)
    o1 = venv.step(np.array([7, 0, 5]))[0]
    o2 = copied.step(np.array([7, 0, 5]))[0]
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(copied.core.xi, venv.core.xi)
