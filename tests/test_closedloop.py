import numpy as np
import pytest

from coalenv.closedloop import (
    PeriodJump,
    closed_loop_matrix,
    cost_weights,
    masked_plant,
    rho_after,
    simulate_steps,
)
from coalenv.model import plant
from coalenv.topology import masks


@pytest.mark.parametrize("mask", range(8))
def test_closed_form_jump_equals_step_loop(paper_table, rng, mask):
    cfg = paper_table.config
    p = plant(cfg)
    g = paper_table[mask]
    mk = masks(mask, cfg)
    a_l, b_l = masked_plant(p, mk["A"], mk["B"])
    wx, we = cost_weights(cfg)
    amat = closed_loop_matrix(p, a_l, b_l, g.Kx, g.Ku, g.L)
    jump = PeriodJump.build(amat, cfg.period_steps, wx, we)
    x = rng.normal(scale=3.0, size=12)
    u = rng.normal(size=4)
    xhat = x + rng.normal(size=12)
    out = simulate_steps(p, a_l, b_l, g.Kx, g.Ku, g.L, x, u, xhat, cfg.period_steps, wx, we)
    xi_T, jx, je = jump.step(np.concatenate([x, u, xhat - x]))
    step_xi = np.concatenate([out["x"], out["u"], out["xhat"] - out["x"]])
    assert np.linalg.norm(xi_T - step_xi) <= 1e-9 * np.linalg.norm(step_xi)
    assert jx == pytest.approx(out["J_x"], rel=1e-9)
    assert je == pytest.approx(out["J_e"], rel=1e-9)


def test_one_step_matches_the_matrix(paper_table, rng):
    """The step loop is the plant/observer/controller; 𝔸 is its ξ form."""
    cfg = paper_table.config
    p = plant(cfg)
    g = paper_table[5]
    mk = masks(5, cfg)
    a_l, b_l = masked_plant(p, mk["A"], mk["B"])
    wx, we = cost_weights(cfg)
    x, u, xhat = rng.normal(size=12), rng.normal(size=4), rng.normal(size=12)
    out = simulate_steps(p, a_l, b_l, g.Kx, g.Ku, g.L, x, u, xhat, 1, wx, we)
    # independent one-step recomputation from the paper's equations
    u1 = g.Kx @ xhat + g.Ku @ u
    xhat1 = a_l @ xhat + b_l @ u + g.L @ (p.C @ x - p.C @ xhat)
    x1 = p.A @ x + p.B @ u
    np.testing.assert_allclose(out["x"], x1, rtol=1e-14)
    np.testing.assert_allclose(out["u"], u1, rtol=1e-14)
    np.testing.assert_allclose(out["xhat"], xhat1, rtol=1e-14)
    xi1 = closed_loop_matrix(p, a_l, b_l, g.Kx, g.Ku, g.L) @ np.concatenate([x, u, xhat - x])
    np.testing.assert_allclose(xi1, np.concatenate([x1, u1, xhat1 - x1]), rtol=1e-12, atol=1e-13)
    e = xhat - x
    assert out["J_x"] == pytest.approx(x @ x + 0.1 * u @ u, rel=1e-14)
    assert out["J_e"] == pytest.approx(0.1 * e @ e, rel=1e-14)


def test_masked_plant_splits_a(paper_table):
    cfg = paper_table.config
    p = plant(cfg)
    mk = masks(0, cfg)
    a_l, b_l = masked_plant(p, mk["A"], mk["B"])
    # A_R only holds car i's dependence on a_{i-1} (column of a_{i-1}), B_R on u_{i-1}
    a_r, b_r = p.A - a_l, p.B - b_l
    assert set(np.flatnonzero(np.any(a_r != 0, axis=0))) == {2, 5, 8}
    assert set(np.flatnonzero(np.any(b_r != 0, axis=0))) == {0, 1, 2}


def test_rho_after_closed_form():
    beta, sigma, rho0, n = 0.8, 0.03, 400.0, 100
    expect = beta**n * rho0 + sigma * (1 - beta**n) / (1 - beta)
    assert rho_after(rho0, beta, sigma, n) == pytest.approx(expect, rel=1e-12)


def test_switching_run_by_jumps_equals_step_loop(paper_table):
    """A whole LMI-switcher run: closed-form period jumps vs the per-step loop."""
    from coalenv.experiment import lmi_chooser, paper_initial_condition, run_closed_loop, run_periods

    x0, xhat0 = paper_initial_condition()
    steps = run_closed_loop(paper_table, lmi_chooser(paper_table), x0, xhat0, 2000)
    jumps = run_periods(paper_table, lmi_chooser(paper_table), x0, xhat0, 20)
    assert jumps["topologies"] == steps.topologies
    assert jumps["J_x"] == pytest.approx(steps.J_x, rel=1e-9)
    assert jumps["J_e"] == pytest.approx(steps.J_e, rel=1e-9)
    assert jumps["comm"] == steps.comm


def test_car_gramians_are_each_cars_period_gramian_and_add_up_to_the_whole():
    """Every car's own-cost Gramian of `PeriodStack` (one pass over the powers, of one topology) against
    `PeriodJump` with each car's weights alone."""
    from coalenv.closedloop import PeriodJump, PeriodStack, closed_loop_matrix, cost_weights, masked_plant
    from coalenv.gains import design_gains
    from coalenv.model import plant
    from coalenv.simulation import EnvModel
    from coalenv.topology import masks as topology_masks

    def car_gramians(amat, steps, weights, owner, n_cars):
        zero = np.zeros(amat.shape[0])
        return PeriodStack.build(amat[None], steps, zero, zero, weights, owner, n_cars).Gcar[0]

    table = design_gains()
    cfg = table.config
    model = EnvModel.for_table(table)
    wx, we = cost_weights(cfg)
    for mask, g in table.items():
        mk = topology_masks(mask, cfg)
        a = closed_loop_matrix(plant(cfg), *masked_plant(plant(cfg), mk["A"], mk["B"]), g.Kx, g.Ku, g.L)
        got = car_gramians(a, cfg.period_steps, wx + we, model.owner, cfg.n_cars)
        for car in range(cfg.n_cars):
            w = np.where(model.owner == car, wx + we, 0.0)
            ref = PeriodJump.build(a, cfg.period_steps, w, np.zeros_like(w)).Gx
            np.testing.assert_allclose(got[car], ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
        whole = model.gram[mask, 0] + model.gram[mask, 1]
        np.testing.assert_allclose(got.sum(axis=0), whole, rtol=1e-10, atol=1e-10 * np.abs(whole).max())
        np.testing.assert_array_equal(model.gram_car[mask], got)


def _per_topology_model(table):
    """Every array of `EnvModel.build` recomputed one topology at a time, from the paper's equations."""
    from coalenv.topology import masks as topology_masks

    cfg = table.config
    p = plant(cfg)
    nx, nu, n_cars, steps = cfg.n_x, cfg.n_u, cfg.n_cars, cfg.period_steps
    n = 2 * nx + nu
    owner = np.concatenate([np.repeat(np.arange(n_cars), 3), np.arange(n_cars), np.repeat(np.arange(n_cars), 3)])
    wx = np.concatenate([np.full(nx, cfg.q_x), np.full(nu, cfg.r), np.zeros(nx)])
    we = np.concatenate([np.zeros(nx + nu), np.full(nx, cfg.q_e)])
    m_all = 1 << cfg.n_links
    ref = {
        "valid": np.zeros(m_all, dtype=bool),
        "amat": np.zeros((m_all, n, n)),
        "phi_t": np.zeros((m_all, n, n)),
        "gram": np.zeros((m_all, 2, n, n)),
        "gram_car": np.zeros((m_all, n_cars, n, n)),
        "rho_a": np.ones(m_all),
        "rho_b": np.zeros(m_all),
        "gains_l": np.zeros((m_all, nx, cfg.n_y)),
    }
    for mask, g in table.items():
        mk = topology_masks(mask, cfg)
        a_l, b_l = np.where(mk["A"], p.A, 0.0), np.where(mk["B"], p.B, 0.0)
        amat = np.block(
            [
                [p.A, p.B, np.zeros((nx, nx))],
                [g.Kx, g.Ku, g.Kx],
                [a_l - p.A, b_l - p.B, a_l - g.L @ p.C],
            ]
        )
        power = np.eye(n)
        for _ in range(steps):
            ref["gram"][mask, 0] += power.T @ np.diag(wx) @ power
            ref["gram"][mask, 1] += power.T @ np.diag(we) @ power
            for car in range(n_cars):
                ref["gram_car"][mask, car] += power.T @ np.diag(np.where(owner == car, wx + we, 0.0)) @ power
            power = amat @ power
        ref["valid"][mask] = True
        ref["amat"][mask], ref["phi_t"][mask], ref["gains_l"][mask] = amat, power.T, g.L
        ref["rho_a"][mask], ref["rho_b"][mask] = g.beta**steps, rho_after(0.0, g.beta, g.sigma, steps)
    return ref


@pytest.mark.parametrize("dropped", [(), (0, 5)])
@pytest.mark.parametrize("budget", [None, 3])
def test_the_batched_env_model_equals_a_loop_over_topologies(paper_table, monkeypatch, dropped, budget):
    """`EnvModel.build` (every topology at once) against the plain loop above, to 1e-12 of each
    array's largest entry; ``budget`` (in powers) forces one topology at a time and 3 powers kept."""
    import dataclasses

    from coalenv import closedloop
    from coalenv.simulation import EnvModel

    table = paper_table
    if dropped:
        gains = {m: g for m, g in table.gains.items() if m not in dropped}
        table = dataclasses.replace(table, gains=gains, dropped={m: "test" for m in dropped})
    if budget is not None:
        n = 7 * table.config.n_cars
        monkeypatch.setattr(closedloop, "POWERS_BYTES", budget * n * n * 8)
    model = EnvModel.build(table)
    ref = _per_topology_model(table)
    np.testing.assert_array_equal(model.valid, ref["valid"])
    for name in ("amat", "phi_t", "gram", "gram_car", "rho_a", "rho_b", "gains_l"):
        got, want = getattr(model, name), ref[name]
        assert got.shape == want.shape, name
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max(), err_msg=name)
    # the period's jump is the single-topology loop's own product, and the Gramians are symmetric
    np.testing.assert_array_equal(model.phi_t, ref["phi_t"])
    np.testing.assert_array_equal(model.gram, model.gram.transpose(0, 1, 3, 2))
    np.testing.assert_array_equal(model.gram_car, model.gram_car.transpose(0, 1, 3, 2))
