import dataclasses
import itertools

import numpy as np
import pytest
import scipy.linalg as sl
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coalenv import DesignOptions, PlatoonConfig
from coalenv.closedloop import closed_loop_matrix, masked_plant
from coalenv.design import (
    CHECK_FAILED,
    CONTROLLER_TOL,
    OBSERVER_TOL,
    SOLVER_ERROR,
    DesignError,
    DesignFailure,
    VerificationError,
    controller_matrices,
    design_all,
    design_topology,
    partition_groups,
    verify_topology,
)
from coalenv.gains import cache_path, design_gains, design_table
from coalenv.model import plant
from coalenv.topology import masks, n_topologies

SERIAL = DesignOptions(processes=1)


@pytest.fixture(scope="module")
def one_car():
    cfg = PlatoonConfig(n_cars=1)
    # a small LMI margin, so that the optimum is the Riccati one (the default 1e-4 moves 𝒫 by ~1e-3)
    return cfg, design_topology(cfg, 0, DesignOptions(processes=1, controller_margin=1e-8))


def test_one_car_controller_is_the_riccati_optimum(one_car):
    """With no structure, max trace(W) gives the LQR certificate of the z-system."""
    cfg, g = one_car
    az, bz = controller_matrices(plant(cfg))
    q = np.diag([1.0, 1.0, 1.0, 0.1])
    p_are = sl.solve_discrete_are(az, bz, q, 1e-10 * np.eye(1))
    k_are = -np.linalg.solve(bz.T @ p_are @ bz, bz.T @ p_are @ az)
    assert np.linalg.norm(g.Pz - p_are) / np.linalg.norm(p_are) < 1e-4
    # K enters trace(W) only to second order near the optimum, so it is pinned less tightly than 𝒫
    np.testing.assert_allclose(np.hstack([g.Kx, g.Ku]), k_are, rtol=1e-3, atol=1e-4)


def test_one_car_analysis_is_the_lyapunov_solution(one_car):
    """min trace P s.t. 𝔸ᵀP𝔸 - P ⪯ -(1+m)Q is (1+m) times the Lyapunov solution."""
    cfg, g = one_car
    p = plant(cfg)
    mk = masks(0, cfg)
    a_l, b_l = masked_plant(p, mk["A"], mk["B"])
    amat = closed_loop_matrix(p, a_l, b_l, g.Kx, g.Ku, g.L)
    q = np.diag([1.0] * 3 + [0.1] + [0.1] * 3)
    p_lyap = sl.solve_discrete_lyapunov(amat.T, q) * (1 + SERIAL.analysis_margin)
    assert np.linalg.norm(g.P - p_lyap) / np.linalg.norm(p_lyap) < 1e-5


def test_one_car_observer_has_no_coupling(one_car):
    _, g = one_car
    assert 0.0 < g.beta < 1.0
    assert g.sigma == pytest.approx(0.0, abs=1e-7)  # E = 0 for a single car


@pytest.fixture(scope="module")
def two_car():
    cfg = PlatoonConfig(n_cars=2)
    gains, dropped = design_all(cfg, SERIAL)
    assert not dropped
    return cfg, gains


def test_two_car_structure_costs_performance(two_car):
    """Feasible-set inclusion: structured W has no larger trace; coupling costs σ."""
    _, g = two_car
    w_dec = np.trace(np.linalg.inv(g[0].Pz))
    w_cen = np.trace(np.linalg.inv(g[1].Pz))
    assert w_dec <= w_cen * (1 + 1e-7)
    obj = {m: g[m].sigma + SERIAL.epsilon * g[m].beta for m in (0, 1)}
    assert obj[1] <= obj[0] + 1e-9
    assert g[0].sigma > 1e-6 and g[1].sigma < 1e-7
    # the decentralized gains really are decentralized
    assert np.all(g[0].Kx[0, 3:] == 0) and np.all(g[0].Kx[1, :3] == 0)
    assert np.all(g[0].L[:3, 2:] == 0) and np.all(g[0].L[3:, :2] == 0)
    assert np.all(g[0].P[:3, 3:6] == 0)


@st.composite
def random_graph_topology(draw):
    n = draw(st.integers(2, 3))
    pairs = list(itertools.combinations(range(1, n + 1), 2))
    links = draw(st.lists(st.sampled_from(pairs), unique=True, min_size=1, max_size=len(pairs)))
    cfg = PlatoonConfig(n_cars=n, links=links)
    return cfg, draw(st.integers(0, n_topologies(cfg) - 1))


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_graph_topology())
def test_gains_are_in_M_lambda_for_random_graphs(ct):
    cfg, mask = ct
    g = design_topology(cfg, mask, SERIAL)
    assert not isinstance(g, str), g
    mk = masks(mask, cfg)
    for name in ("Kx", "Ku", "L", "P"):
        assert np.all(getattr(g, name)[~mk[name]] == 0.0), name
    # the online certificate holds strictly; Theorems 1 and 2 up to the documented round-off
    assert min(g.margins["analysis"], g.margins["radius"], g.margins["controller_radius"]) > 0
    assert g.margins["controller"] >= -CONTROLLER_TOL and g.margins["observer"] >= -OBSERVER_TOL


def _perturbed(g, **changes):
    return dataclasses.replace(g, **changes)


def test_verification_catches_perturbed_gains(paper_table):
    cfg = paper_table.config
    g = paper_table[0]
    verify_topology(cfg, g)  # the original passes
    kx = g.Kx.copy()
    kx[0, 5] = 1e-6  # car 1 gain on car 2's acceleration: outside M_Λ0
    with pytest.raises(VerificationError, match="Kx: entries outside M_Λ"):
        verify_topology(cfg, _perturbed(g, Kx=kx))
    with pytest.raises(VerificationError, match="analysis|controller"):
        verify_topology(cfg, _perturbed(g, Kx=g.Kx * 1.05))
    ll = g.L.copy()
    ll[2, 1] += 0.5  # structured, but breaks the observer LMI
    with pytest.raises(VerificationError, match="observer|analysis"):
        verify_topology(cfg, _perturbed(g, L=ll))
    with pytest.raises(VerificationError, match=r"beta: expected a value in \(0, 1\)"):
        verify_topology(cfg, _perturbed(g, beta=1.0))
    with pytest.raises(VerificationError, match="sigma"):
        verify_topology(cfg, _perturbed(g, sigma=-1e-6))
    with pytest.raises(VerificationError, match="analysis"):
        verify_topology(cfg, _perturbed(g, P=g.P * 0.99))
    bad = g.P.copy()
    bad[0, 0] = np.nan
    with pytest.raises(VerificationError, match="not finite"):
        verify_topology(cfg, _perturbed(g, P=bad))


def test_shipped_table_is_reproduced_by_a_fresh_design(paper_table):
    fresh = design_table(PlatoonConfig.paper(), SERIAL)
    assert fresh.fingerprint == paper_table.fingerprint
    assert fresh.masks == paper_table.masks == list(range(8))
    for m, g in fresh.items():
        s = paper_table[m]
        for name in ("Kx", "Ku", "L", "P"):
            a, b = getattr(g, name), getattr(s, name)
            assert np.linalg.norm(a - b) <= 1e-5 * np.linalg.norm(b), (m, name)
        assert g.beta == pytest.approx(s.beta, rel=1e-6)
        assert g.sigma == pytest.approx(s.sigma, rel=1e-4, abs=1e-9)


def test_solver_failure_drops_topologies_and_stops_at_assumption_1():
    cfg = PlatoonConfig(n_cars=2)
    opt = DesignOptions(processes=1, max_iter=1)
    gains, dropped = design_all(cfg, opt)
    assert not gains and set(dropped) == {0, 1}
    assert all("solver status MaxIterations" in str(r) for r in dropped.values())
    with pytest.raises(DesignError, match="Assumption 1"):
        design_table(cfg, opt)


def test_missing_solver_is_reported(monkeypatch):
    import coalenv.lmi

    def boom(self, *a, **k):
        raise ImportError("No module named 'clarabel'")

    monkeypatch.setattr(coalenv.lmi.Problem, "solve", boom)
    gains, dropped = design_all(PlatoonConfig(n_cars=2), SERIAL, topologies=[0])
    assert "ImportError" in str(dropped[0]) and "clarabel" in str(dropped[0])


# ------------------------------------------------------- typed failures
def _observer_raising(monkeypatch, exc: BaseException, mask: int | None = None) -> None:
    import coalenv.design.stages as stages

    real = stages.design_observer

    def observer(config, m, options):
        if mask is None or m == mask:
            raise exc
        return real(config, m, options)

    monkeypatch.setattr(stages, "design_observer", observer)


@pytest.mark.parametrize(
    "exc",
    [ImportError("No module named 'clarabel'"), MemoryError("out of memory"), np.linalg.LinAlgError("Singular matrix")],
)
def test_a_solver_failure_is_a_transient_drop_naming_the_exception(monkeypatch, exc):
    _observer_raising(monkeypatch, exc, mask=0)
    gains, dropped = design_all(PlatoonConfig(n_cars=2), SERIAL)
    assert list(gains) == [1] and list(dropped) == [0]
    name = type(exc).__name__
    assert dropped[0] == DesignFailure("observer", SOLVER_ERROR, f"{name}: {exc}")
    assert dropped[0].transient
    assert str(dropped[0]) == f"observer: solver error {name}: {exc}"


@pytest.mark.parametrize("exc", [ZeroDivisionError("division by zero"), KeyError("K"), TypeError("bad argument")])
def test_a_programming_error_propagates_out_of_the_design(monkeypatch, exc):
    _observer_raising(monkeypatch, exc)
    cfg = PlatoonConfig(n_cars=2)
    with pytest.raises(type(exc)) as info:
        design_topology(cfg, 0, SERIAL)
    assert info.value is exc
    with pytest.raises(type(exc)):
        design_all(cfg, SERIAL)
    with pytest.raises(type(exc)):
        design_gains(cfg, SERIAL)
    assert not cache_path(cfg, SERIAL).exists()  # nothing half-designed was cached


def test_a_bug_in_the_analysis_builder_propagates_through_the_stage_cache(monkeypatch, tmp_path):
    import coalenv.design.stages as stages

    def broken(*args):
        return 1 / 0

    monkeypatch.setattr(stages, "design_analysis", broken)
    with pytest.raises(ZeroDivisionError):
        design_all(PlatoonConfig(n_cars=2), SERIAL, cache=tmp_path / "stages")


def test_failures_are_typed_and_read_as_before():
    """The reasons of a real design: the solver's own status, per stage; shared designs name their source."""
    cfg = PlatoonConfig(n_cars=3, links=[(1, 2), (2, 3), (1, 3)])  # a cycle: several masks, one coalition
    _, dropped = design_all(cfg, DesignOptions(processes=1, max_iter=1))
    assert sorted(dropped) == list(range(8))
    status = "MaxIterations (retry: MaxIterations) (retry with margin 0.001: MaxIterations (retry: MaxIterations))"
    rep_of = {m: rep for rep, ms in partition_groups(cfg, range(8)).items() for m in ms}
    assert sum(rep_of[m] != m for m in range(8)) == 3  # masks 5, 6, 7 share the design of mask 3
    for m, f in dropped.items():
        shared = None if rep_of[m] == m else rep_of[m]
        assert f == DesignFailure("controller", status, "", shared)
        assert not f.transient
        suffix = "" if shared is None else f" (shared design of mask {shared})"
        assert str(f) == f"controller: solver status {status}{suffix}"


def test_a_refused_solution_names_the_check(monkeypatch):
    import coalenv.design.stages as stages

    real = stages.design_observer

    def negative_sigma(config, m, options):
        st, gain_l, beta, _, t = real(config, m, options)
        return st, gain_l, beta, -1e-3, t

    monkeypatch.setattr(stages, "design_observer", negative_sigma)
    f = design_topology(PlatoonConfig(n_cars=2), 0, SERIAL)
    assert f == DesignFailure("observer", CHECK_FAILED, "σ = -0.001 < 0 beyond round-off")
    assert str(f) == "observer: σ = -0.001 < 0 beyond round-off" and not f.transient
    monkeypatch.setattr(stages, "design_observer", real)

    def unverifiable(config, g, structured_p=True):
        raise VerificationError("analysis: closed loop unstable (spectral radius 1.000001)")

    monkeypatch.setattr(stages, "verify_topology", unverifiable)
    f = design_topology(PlatoonConfig(n_cars=2), 0, SERIAL)
    assert f == DesignFailure("verification", CHECK_FAILED, "analysis: closed loop unstable (spectral radius 1.000001)")
    assert str(f) == "verification: analysis: closed loop unstable (spectral radius 1.000001)"


def test_parallel_design_equals_serial():
    cfg = PlatoonConfig(n_cars=2)
    ser, _ = design_all(cfg, SERIAL)
    par, _ = design_all(cfg, DesignOptions(processes=2))
    for m in ser:
        np.testing.assert_array_equal(ser[m].Kx, par[m].Kx)
        np.testing.assert_array_equal(ser[m].P, par[m].P)


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
@pytest.mark.parametrize("mask", [0, 1])
def test_direct_clarabel_matches_a_plain_cvxpy_formulation(two_car, mask):
    """Two independent formulations of the same three LMIs reach the same optima."""
    from coalenv.reference_cvxpy import analysis_cvxpy, controller_cvxpy, observer_cvxpy

    cfg, gains = two_car
    g = gains[mask]
    c = controller_cvxpy(cfg, mask, SERIAL)
    o = observer_cvxpy(cfg, mask, SERIAL)
    a = analysis_cvxpy(cfg, mask, g.Kx, g.Ku, g.L, SERIAL)
    for r in (c, o, a):
        assert r["status"] in ("optimal", "optimal_inaccurate")
    trace_w = np.trace(np.linalg.inv(g.Pz)) * SERIAL.scale
    assert c["trace_W"] == pytest.approx(trace_w, rel=1e-5)
    assert o["objective"] == pytest.approx(g.sigma + SERIAL.epsilon * g.beta, rel=1e-5)
    assert a["trace_P"] == pytest.approx(np.trace(g.P), rel=1e-4)


def test_unguarded_script_falls_back_to_serial_design(tmp_path):
    """Spawned workers re-import __main__; without the guard we warn and design serially."""
    import subprocess
    import sys

    script = tmp_path / "unguarded.py"
    script.write_text(
        "from coalenv import PlatoonConfig, DesignOptions\n"
        "from coalenv.gains import design_table\n"
        "t = design_table(PlatoonConfig(n_cars=2), DesignOptions(processes=2))\n"
        "print('RESULT', sorted(t.masks))\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "RESULT [0, 1]" in out.stdout
    assert "designing in this process instead" in out.stderr


@pytest.mark.parametrize("mask", [0, 3, 5, 7])
def test_raw_solver_gains_already_have_the_structure(mask):
    """Before projection, K = Y W⁻¹ and L = 𝐏⁻¹𝐘 leak nothing outside M_Λ (a mask bug would)."""
    from coalenv.design import design_controller, design_observer

    cfg = PlatoonConfig.paper()
    mk = masks(mask, cfg)
    _, k, pz, _ = design_controller(cfg, mask, SERIAL)
    _, gain_l, _, _, _ = design_observer(cfg, mask, SERIAL)
    km = np.hstack([mk["Kx"], mk["Ku"]])
    assert np.abs(k[~km]).max(initial=0.0) <= 1e-9 * np.abs(k).max()
    assert np.abs(gain_l[~mk["L"]]).max(initial=0.0) <= 1e-12 * np.abs(gain_l).max()
    assert np.abs(pz[~mk["W"]]).max(initial=0.0) <= 1e-9 * np.abs(pz).max()


def test_observer_vertices_counts_and_full_enumeration(paper_table):
    """Only the nonzero columns of E enter; the reduced set certifies every full vertex."""
    from coalenv.design import observer_data, observer_lmi, observer_vertices

    cfg = paper_table.config
    p = plant(cfg)
    expect = {0: 32, 1: 8, 2: 8, 4: 8, 3: 2, 5: 2, 6: 2, 7: 1}  # 2^(2·borders - 1)
    for mask, count in expect.items():
        od = observer_data(cfg, mask)
        assert od.e_omega.shape[0] == count, mask
        mk = masks(mask, cfg)
        a_l, b_l = masked_plant(p, mk["A"], mk["B"])
        e_mat = np.hstack([p.A - a_l, p.B - b_l])
        cols = np.flatnonzero(np.any(e_mat != 0, axis=0))
        nx = cfg.n_x
        # the columns are the a and u of the car ahead of each border, never Δd or Δv
        assert all((c < nx and c % 3 == 2) or c >= nx for c in cols)
        omega, _ = observer_vertices(cfg, e_mat)
        bounds = np.concatenate([np.tile(cfg.omega_bound_state, 4), np.full(4, cfg.omega_bound_input)])
        full = []
        for signs in itertools.product((1.0, -1.0), repeat=cols.size):
            w = np.zeros(bounds.size)
            w[cols] = np.array(signs) * bounds[cols]
            full.append(e_mat @ w)
        g = paper_table[mask]
        mats = observer_lmi(od.pbold, od.a_lam, od.pbold @ g.L, p.C, np.array(full), g.beta, g.sigma)
        assert min(np.linalg.eigvalsh(m)[0] for m in mats) > -1e-9
        assert np.all(np.abs(omega[:, [i for i in range(bounds.size) if i not in cols]]) == 0)


def test_certificate_bounds_the_cost_to_go(paper_table, rng):
    """ξ0ᵀ P_Λ ξ0 ≥ Σ_k ℓ(k) for a fixed topology (the meaning of eq. PA)."""
    cfg = paper_table.config
    p = plant(cfg)
    q = np.diag([1.0] * 12 + [0.1] * 4 + [0.1] * 12)
    for mask, g in paper_table.items():
        mk = masks(mask, cfg)
        a_l, b_l = masked_plant(p, mk["A"], mk["B"])
        amat = closed_loop_matrix(p, a_l, b_l, g.Kx, g.Ku, g.L)
        cost_to_go = sl.solve_discrete_lyapunov(amat.T, q)  # exact Σ 𝔸ᵀᵏ Q 𝔸ᵏ
        assert np.linalg.eigvalsh(g.P - cost_to_go)[0] >= 0.0, mask
        xi = rng.normal(size=28)
        assert xi @ g.P @ xi >= xi @ cost_to_go @ xi
