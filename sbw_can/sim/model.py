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
    """Input matrix B of eq. (4), input motor current i (A)."""
    return np.array([[0.0], [0.0], [0.0], [p.torque_per_amp_N_m_A / p.J_w_kg_m2]])
