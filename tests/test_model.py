"""Eq. (1)-(4): the combined model equals the composition of its parts."""

import numpy as np
import pytest

from sbw_can.sim.design import A_matrix, B_matrix, speed_grid


def composed(p, V):
    """Build A, B of eq. (4) by composing eq. (1), (2), (3) numerically (a second derivation)."""
    Jm, bm = p.J_w_kg_m2, p.b_w_N_m_s_rad
    Am = np.array([[0.0, 1.0], [0.0, -bm / Jm]])
    Bm = np.array([[0.0, 0.0], [p.r_s * p.r_p * p.r_g * p.eta * p.k_m_N_m_A / Jm, -1.0 / Jm]])
    Caf, Car, a, b, m, Iz = p.C_af_N_rad, p.C_ar_N_rad, p.a_m, p.b_m, p.m_kg, p.Iz_kg_m2
    C0, C1, C2 = Caf + Car, Car * b - Caf * a, Caf * a**2 + Car * b**2
    Av = np.array([[-C0 / (m * V), -1 + C1 / (m * V**2)], [C1 / Iz, -C2 / (Iz * V)]])
    Bv = np.array([[Caf / (m * V)], [a * Caf / Iz]])
    # eq. (3): tau_a = T x with x = [beta, r, delta, delta_dot]
    T = -Caf * (p.t_p_m + p.t_m_m) * np.array([[1.0, a / V, -1.0, 0.0]])
    A = np.zeros((4, 4))
    A[:2, :2] = Av
    A[:2, 2:3] = Bv  # eq. (2): input delta = x[2]
    A[2:, 2:] = Am
    A[2:, :] += Bm[:, 1:2] @ T  # aligning torque fed back through eq. (1)
    B = np.vstack([np.zeros((2, 1)), Bm[:, 0:1]])
    return A, B


@pytest.mark.parametrize("V", [3.0, 6.5, 15.0, 30.0, 40.0])
def test_eq4_equals_composition_of_eq1_to_3(vehicle, V):
    A, B = composed(vehicle, V)
    np.testing.assert_allclose(A_matrix(vehicle, V), A, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B_matrix(vehicle), B, rtol=1e-12)


def test_open_loop_stable_at_paper_speed(vehicle):
    eig = np.linalg.eigvals(A_matrix(vehicle, 6.5))
    print("open-loop eigenvalues at 6.5 m/s:", np.sort_complex(eig))
    assert np.all(eig.real < 0)


def test_open_loop_stable_over_calibrated_range(vehicle):
    for V in speed_grid(vehicle.v_min_m_s, vehicle.v_max_m_s, 40):
        assert np.all(np.linalg.eigvals(A_matrix(vehicle, V)).real < 0), V


def test_bicycle_steady_state_matches_understeer_gradient(vehicle):
    """Steady yaw rate per steer angle of eq. (2) is V / (L + K V^2) (first principles)."""
    for V in (6.5, 15.0, 30.0):
        A = A_matrix(vehicle, V)
        Av, Bv = A[:2, :2], A[:2, 2]
        r_per_delta = -np.linalg.solve(Av, Bv)[1]
        expected = V / (vehicle.wheelbase_m + vehicle.understeer_rad_m_s2 * V**2)
        assert r_per_delta == pytest.approx(expected, rel=1e-9)
