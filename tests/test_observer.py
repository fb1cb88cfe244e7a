"""Observer design of eq. (5): Kalman gains, stability, bandwidths, ZOH discretisation."""

import numpy as np
import pytest
import scipy.linalg

from sbw_can.sim.design import (
    A_matrix,
    B_matrix,
    C,
    discretise_observer,
    kalman_L,
    observer_poles,
    speed_grid,
)


def yaw_tracking(A, L, w):
    """|r_hat / r| at frequency w: how much of the measured yaw rate the estimate follows."""
    F = A + L @ C
    return abs((C @ np.linalg.solve(1j * w * np.eye(4) - F, -L))[0, 0])


@pytest.mark.parametrize("ratio", [1e-4, 1e4, 3e7])
def test_gain_solves_the_riccati_equation(vehicle, ratio):
    A, B = A_matrix(vehicle, 6.5), B_matrix(vehicle)
    L = kalman_L(A, B, ratio)
    P = scipy.linalg.solve_continuous_are(A.T, C.T, ratio * B @ B.T, np.eye(1))
    residual = A @ P + P @ A.T - P @ C.T @ C @ P + ratio * B @ B.T
    assert np.abs(residual).max() <= 1e-8 * max(1.0, np.abs(P).max())
    np.testing.assert_allclose(L, -P @ C.T)


@pytest.mark.parametrize("ratio", [1e-4, 1e4, 3e7])
def test_observers_stable_over_speed_range(vehicle, ratio):
    B = B_matrix(vehicle)
    for V in speed_grid(vehicle.v_min_m_s, vehicle.v_max_m_s, 30):
        A = A_matrix(vehicle, V)
        assert np.all(observer_poles(A, kalman_L(A, B, ratio)).real < 0), (ratio, V)


@pytest.mark.parametrize("ratio2", [1e4, 3e7])
def test_observer2_follows_yaw_rate_far_more_than_observer1(vehicle, cal, ratio2):
    """|r_hat/r|: observer 1 (1e-4) ignores the measured yaw rate at every frequency;
    observer 2 follows it, by orders of magnitude more, in the paper's variant and the shipped one."""
    A, B = A_matrix(vehicle, 6.5), B_matrix(vehicle)
    L1, L2 = kalman_L(A, B, cal.ratio1), kalman_L(A, B, ratio2)
    ws = np.logspace(-1, 2, 100)
    g1 = np.array([yaw_tracking(A, L1, w) for w in ws])
    g2 = np.array([yaw_tracking(A, L2, w) for w in ws])
    assert g1.max() < 1e-4
    assert np.all(g2 > 1e4 * g1)


def test_shipped_observer2_bandwidth(vehicle, cal):
    """Shipped observer 2 tracks the yaw rate (|r_hat/r| >= 1/sqrt 2) beyond 20 rad/s,
    above the 10 rad/s residual filter and the ~2 Hz driver band."""
    A, B = A_matrix(vehicle, 6.5), B_matrix(vehicle)
    L2 = kalman_L(A, B, cal.ratio2)
    ws = np.logspace(-1, 3, 400)
    g2 = np.array([yaw_tracking(A, L2, w) for w in ws])
    assert g2[0] == pytest.approx(1.0, abs=0.01)
    assert ws[np.argmax(g2 < 1 / np.sqrt(2))] > 20.0


def test_paper_ratio_leaves_slow_pole_below_filter_cutoff(vehicle):
    """The finding recorded in the issue: at 1e4, observer 2's slowest pole sits below
    H(s)'s 10 rad/s, so a yaw bias barely reaches rho2'; the shipped 3e7 moves it up."""
    A, B = A_matrix(vehicle, 30.0), B_matrix(vehicle)
    slow_paper = np.abs(observer_poles(A, kalman_L(A, B, 1e4)).real).min()
    A65 = A_matrix(vehicle, 6.5)
    slow_65_paper = np.abs(observer_poles(A65, kalman_L(A65, B, 1e4)).real).min()
    slow_65_shipped = np.abs(observer_poles(A65, kalman_L(A65, B, 3e7)).real).min()
    assert slow_paper < 10.0 and slow_65_paper < 10.0
    assert slow_65_shipped > 20.0


def test_zoh_is_exact(vehicle, cal):
    """eig(Phi) = exp(eig(F) T_s), and the step response matches the continuous one."""
    A, B = A_matrix(vehicle, 6.5), B_matrix(vehicle)
    L = kalman_L(A, B, 3e7)
    T = cal.T_s_s
    Phi, Gi, _ = discretise_observer(A, B, L, T)
    F = A + L @ C
    lam = np.sort_complex(np.linalg.eigvals(F))
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(Phi)), np.sort_complex(np.exp(lam * T)), rtol=1e-9, atol=1e-12
    )
    # continuous response to a unit current step after 20 samples: x = F^-1 (e^{F t} - I) B
    t = 20 * T
    x_exact = np.linalg.solve(F, (scipy.linalg.expm(F * t) - np.eye(4)) @ B)
    x = np.zeros((4, 1))
    for _ in range(20):
        x = Phi @ x + Gi * 1.0
    np.testing.assert_allclose(x, x_exact, rtol=1e-9, atol=1e-14)
    # forward Euler would be unstable/inaccurate here: its spectral radius is not exp(lam T)
    euler = np.eye(4) + F * T
    assert np.abs(np.linalg.eigvals(euler)).max() > np.abs(np.exp(lam * T)).max() + 0.01


def test_calibration_rows_are_the_design(vehicle, cal):
    grid = cal.speed_grid_m_s()
    k = 100
    A, B = A_matrix(vehicle, grid[k]), B_matrix(vehicle)
    Phi, Gi, Gr = discretise_observer(A, B, kalman_L(A, B, cal.ratio2), cal.T_s_s)
    np.testing.assert_allclose(cal.obs2[k], np.concatenate([Phi.ravel(), Gi.ravel(), Gr.ravel()]), rtol=1e-12)
