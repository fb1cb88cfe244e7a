"""The linear steering + bicycle model of eq. (1)-(4) (numpy only)."""

from __future__ import annotations

import numpy as np

from sbw_can.sim.params import VehicleParams

C = np.array([[0.0, 1.0, 0.0, 0.0]])  # measured output: yaw rate r


def A_matrix(p: VehicleParams, V_m_s: float) -> np.ndarray:
    """State matrix A(V) of eq. (4), x = [beta, r, delta, delta_dot]."""
    m, Iz, a, b, V = p.m_kg, p.Iz_kg_m2, p.a_m, p.b_m, V_m_s
    Caf, Car = p.C_af_N_rad, p.C_ar_N_rad
    C0 = Caf + Car
    C1 = Car * b - Caf * a
    C2 = Caf * a**2 + Car * b**2
    C3 = p.C3_N_m_rad
    Jw, bw = p.J_w_kg_m2, p.b_w_N_m_s_rad
    return np.array(
        [
            [-C0 / (m * V), -1.0 + C1 / (m * V**2), Caf / (m * V), 0.0],
            [C1 / Iz, -C2 / (Iz * V), a * Caf / Iz, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [C3 / Jw, a * C3 / (Jw * V), -C3 / Jw, -bw / Jw],
        ]
    )


def B_matrix(p: VehicleParams) -> np.ndarray:
    """Input matrix B of eq. (4): the column of the motor current i (A), and on a vehicle
    with a steering column (r_c > 0, EPS) the driver's column torque (N m) as a second
    column, u = [i, tau_d]: in eq. (3) the driver's torque reaches the road wheels through
    the column's ratio r_c beside the motor's, J_w delta'' = k i + r_c tau_d - ..."""
    B = np.array([[0.0], [0.0], [0.0], [p.torque_per_amp_N_m_A / p.J_w_kg_m2]])
    if p.r_c > 0:
        B = np.hstack([B, [[0.0], [0.0], [0.0], [p.r_c / p.J_w_kg_m2]]])
    return B


def driver_effort_per_N_m(B: np.ndarray) -> float:
    """B's second column over its first (0 without one): the driver's torque in effort units.
    The columns are parallel (both torques act on delta''), so under a zero-order hold
    Gamma_t = this x Gamma_i exactly and the core keeps one effort, i + this x tau_d."""
    if B.shape[1] == 1:
        return 0.0
    kappa = float(B[3, 1] / B[3, 0])
    if not np.allclose(B[:, 1], kappa * B[:, 0], rtol=0.0, atol=1e-15 * abs(B[3, 1])):
        raise ValueError("B's columns are not parallel: the core's single effort cannot carry them")
    return kappa
