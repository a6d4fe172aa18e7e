import numpy as np
import pytest

from coalenv import PlatoonConfig
from coalenv.model import continuous_matrices, discretize_zoh, observer_matrix, plant


def _one_car_closed_form(tau, ts, h):
    """A, B of one car from the analytic integrals of a(t) = u + (a0 - u) e^{-t/τ}."""
    E = np.exp(-ts / tau)
    i1 = tau * (1 - E)  # ∫ e^{-s/τ} ds over [0, Ts]
    i2 = ts * tau - tau**2 * (1 - E)  # ∫ (Ts - s) e^{-s/τ} ds
    a = np.array(
        [
            [1.0, ts, -i2 - h * i1],
            [0.0, 1.0, -i1],
            [0.0, 0.0, E],
        ]
    )
    b = np.array([[-(ts**2 / 2 - i2) - h * (ts - i1)], [-(ts - i1)], [1 - E]])
    return a, b, i1, i2


@pytest.mark.parametrize("tau,ts,h", [(0.1, 0.01, 0.7), (0.3, 0.05, 1.2)])
def test_one_car_zoh_matches_closed_form(tau, ts, h):
    p = plant(PlatoonConfig(n_cars=1, tau=tau, ts=ts, headway=h))
    a, b, _, _ = _one_car_closed_form(tau, ts, h)
    np.testing.assert_allclose(p.A, a, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(p.B, b, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(p.C, [[1, 0, 0], [0, 1, 0]])


def test_two_car_coupling_through_a_and_u_of_the_car_ahead():
    tau1, tau2, ts, h = 0.1, 0.2, 0.01, 0.7
    p = plant(PlatoonConfig(n_cars=2, tau=(tau1, tau2), ts=ts, headway=h))
    a1, b1, i1, i2 = _one_car_closed_form(tau1, ts, h)
    a2, b2, _, _ = _one_car_closed_form(tau2, ts, h)
    np.testing.assert_allclose(p.A[:3, :3], a1, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(p.A[3:, 3:], a2, rtol=1e-12, atol=1e-14)
    # car 1 does not see car 2
    assert np.all(p.A[:3, 3:] == 0) and np.all(p.B[:3, 1] == 0)
    # car 2's Δv and Δd integrate a_1 (τ1 dynamics) with a plus sign
    np.testing.assert_allclose(p.A[4, 2], i1, rtol=1e-12)
    np.testing.assert_allclose(p.A[3, 2], i2, rtol=1e-12)
    np.testing.assert_allclose(p.B[4, 0], ts - i1, rtol=1e-10)
    np.testing.assert_allclose(p.B[3, 0], ts**2 / 2 - i2, rtol=1e-9)
    # nothing couples car 2 to car 1's Δd or Δv
    assert np.all(p.A[3:, :2] == 0)


def test_continuous_model_and_ownership():
    cfg = PlatoonConfig(n_cars=3)
    ac, bc = continuous_matrices(cfg)
    assert ac[4, 2] == 1.0 and ac[1, 2] == -1.0 and ac[0, 1] == 1.0 and ac[0, 2] == -0.7
    assert bc[2, 0] == pytest.approx(10.0)
    p = plant(cfg)
    np.testing.assert_array_equal(p.state_owner, [0, 0, 0, 1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(p.output_owner, [0, 0, 1, 1, 2, 2])
    np.testing.assert_array_equal(p.input_owner, [0, 1, 2])
    with pytest.raises(ValueError):
        p.A[0, 0] = 2.0  # read-only


def test_zoh_semigroup():
    """Two half steps equal one full step (exact discretisation)."""
    cfg = PlatoonConfig(n_cars=2)
    ac, bc = continuous_matrices(cfg)
    a, b = discretize_zoh(ac, bc, 0.02)
    ah, bh = discretize_zoh(ac, bc, 0.01)
    np.testing.assert_allclose(ah @ ah, a, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(ah @ bh + bh, b, rtol=1e-10, atol=1e-15)


def test_observer_matrix_block_diagonal():
    blk = ((2.0, 0.5, 0.0), (0.5, 1.0, 0.0), (0.0, 0.0, 3.0))
    m = observer_matrix(PlatoonConfig(n_cars=2, observer_p_block=blk))
    np.testing.assert_array_equal(m[:3, :3], blk)
    np.testing.assert_array_equal(m[3:, 3:], blk)
    assert np.all(m[:3, 3:] == 0)
