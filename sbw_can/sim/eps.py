"""Truth plant of a car with electric power steering (EPS), beside the steer-by-wire one.

The driver holds the handwheel on the manoeuvre's angle; the handwheel reaches the pinion
through a torsion bar, whose twist the torque sensor reads as the driver's torque
tau_d = k_tb (theta_hw - r_c delta) + c_tb (theta_hw' - r_c delta'). The EPS controller
commands the assist motor's current from the sensed torque through a speed-dependent
boost curve, i = boost(V) tau_d_sensed / (r_g eta k_m) of its own (nominal) constants,
every 1 ms, within a current limit. The road wheels take r_c tau_d + k i (k the truth's
torque per ampere), the saturating tyres' aligning torque and Coulomb friction: the
steer-by-wire plant's tyre and friction model (`plant._deriv`), on a total torque.

What the bus reports: the column angle sensor (it reads the handwheel, above the torsion
bar: its twist is model error the observers do not know), the driver's torque as sensed,
the assist current as commanded, yaw rate and speed as on the steer-by-wire plant.

Faults: steer-angle bias (on the column sensor), yaw-rate bias and effort ("current")
bias on their reports, motor-constant drop (the assist the motor gives), and the driver-
torque sensor's bias, which the EPS's own assist follows (it boosts the sensed torque).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from firmware_model.kernel_cache import flush_stale
from sbw_can._jit import KERNEL_SOURCES
from sbw_can.sim import plant
from sbw_can.sim.params import VehicleParams
from sbw_can.sim.scenario import FAULTS

FAULT_STEER_BIAS = FAULTS.index("steer-angle-bias")
FAULT_STEER_DRIFT = FAULTS.index("steer-angle-drift")
FAULT_MOTOR_CONSTANT_DROP = FAULTS.index("motor-constant-drop")
FAULT_MOTOR_FADE = FAULTS.index("motor-constant-fade")
FAULT_TORQUE_BIAS = FAULTS.index("driver-torque-bias")
# the EPS's own parameters beside the steer-by-wire ones that the truth draws within its spread
MISMATCHED = (*plant.MISMATCHED, "k_tb_N_m_rad")


@dataclass(frozen=True)
class EpsExtras:
    """Truth-plant properties of the EPS that its design model leaves out."""

    coulomb_N_m: float = 10.0  # at the road wheels, as the steer-by-wire plant's
    coulomb_eps_rad_s: float = 0.02
    mu: float = 1.0
    c_tb_N_m_s_rad: float = 0.3  # the torsion bar's damping
    current_limit_A: float = 80.0  # the assist motor's
    dt_s: float = 0.001  # the EPS controller's period and the integration step
    torque_noise_N_m: float = 0.02  # the torque sensor's noise (1 sigma)


DEFAULT_EPS = EpsExtras()


class EpsParams(NamedTuple):
    """What the EPS integrator reads beside `plant.PlantParams` (its tyres and friction)."""

    r_c: float
    k_tb_N_m_rad: float
    c_tb_N_m_s_rad: float
    boost: float  # boost(V) at the run's speed
    i_per_N_m: float  # the controller's command per N m of sensed torque, boost / (r_g eta k_m)_nominal
    i_lim_A: float
    dt_s: float
    onset_s: float
    fault: float
    mag: float


def boost(p: VehicleParams, V_m_s: float) -> float:
    """The assist's gain on the driver's torque at speed V: boost0 / (1 + (V / boost_v)^2)."""
    return p.boost0 / (1.0 + (V_m_s / p.boost_v_m_s) ** 2)


def is_eps(p: VehicleParams) -> bool:
    """A parameter file of a car with a steering column, torsion bar and boost curve."""
    return p.r_c > 0 and p.k_tb_N_m_rad > 0 and p.boost_v_m_s > 0


def eps_params(
    truth: VehicleParams, nominal: VehicleParams, V_m_s: float, fault: str, mag_si: float, onset_s: float,
    extras: EpsExtras,
) -> tuple[plant.PlantParams, EpsParams]:  # fmt: skip
    """The integrator's two records: the tyres and friction of the truth (its torque per
    ampere 1: `plant._deriv` takes the total road-wheel torque), and the EPS's own."""
    if not is_eps(nominal):
        raise ValueError("the EPS plant needs a vehicle file with r_c, k_tb_N_m_rad, boost0 and boost_v_m_s")
    tyres = plant.plant_params(truth, nominal, V_m_s, "none", 0.0, math.inf, plant.DEFAULT_EXTRAS)
    tyres = tyres._replace(
        k_t_N_m_A=1.0, mu=extras.mu, F_c_N_m=extras.coulomb_N_m, eps_rad_s=extras.coulomb_eps_rad_s
    )
    per_amp_nominal = nominal.r_p * nominal.r_g * nominal.eta * nominal.k_m_N_m_A  # column N m per A
    eps = EpsParams(
        r_c=truth.r_c,
        k_tb_N_m_rad=truth.k_tb_N_m_rad,
        c_tb_N_m_s_rad=extras.c_tb_N_m_s_rad,
        boost=boost(nominal, V_m_s),
        i_per_N_m=boost(nominal, V_m_s) / per_amp_nominal,
        i_lim_A=extras.current_limit_A,
        dt_s=extras.dt_s,
        onset_s=onset_s,
        fault=float(FAULTS.index(fault)),
        mag=mag_si,
    )
    return tyres, eps


# The carried state between pieces: the truth x; the EPS holds no integral.
N_CARRY = plant.N_X


# nogil: the emulator's thread that simulates pieces ahead must not stall its sender
@njit(cache=True, nogil=True)
def _integrate(tp, ep, k_t_truth, hw, s0, tq_noise, carry, n_sub, x_log, i_log, tq_log, ay_log):
    """RK4 at the controller's 1 kHz from step s0, logging every `n_sub`-th step.

    hw[j]: the handwheel angle (rad) the driver holds at step s0 - 1 + j (a neighbour
    each side for its rate); tq_noise[j]: the torque sensor's noise at step s0 + j;
    k_t_truth: the truth's road-wheel torque per assist ampere. Logs: x, the commanded
    current, the sensed driver torque (bias included), lateral acceleration."""
    dt = ep.dt_s
    fault = int(ep.fault)
    x = carry[:N_CARRY].copy()
    k1 = np.empty(plant.N_X)
    k2 = np.empty(plant.N_X)
    k3 = np.empty(plant.N_X)
    k4 = np.empty(plant.N_X)
    xt = np.empty(plant.N_X)
    for j in range(x_log.shape[0] * n_sub):
        s = s0 + j
        t = s * dt
        faulted = t >= ep.onset_s
        th = hw[j + 1]
        th_dot = (hw[j + 2] - hw[j]) / (2.0 * dt) if s > 0 else 0.0
        tau_d = ep.k_tb_N_m_rad * (th - ep.r_c * x[plant.DELTA])
        tau_d += ep.c_tb_N_m_s_rad * (th_dot - ep.r_c * x[plant.DELTA_DOT])
        sensed = tau_d + tq_noise[j]
        if faulted and fault == FAULT_TORQUE_BIAS:
            sensed += ep.mag
        i_cmd = min(max(ep.i_per_N_m * sensed, -ep.i_lim_A), ep.i_lim_A)
        scale = 1.0 - ep.mag if (faulted and fault == FAULT_MOTOR_CONSTANT_DROP) else 1.0
        if faulted and fault == FAULT_MOTOR_FADE:
            scale = max(0.0, 1.0 - ep.mag * (t - ep.onset_s) / 60.0)
        assist = k_t_truth * i_cmd * scale  # road-wheel N m, held over the step (the controller's)
        # the torsion bar is a spring: its torque follows the state within the step
        ay = _stage(tp, ep, x, th, th_dot, assist, k1)
        for q in range(plant.N_X):
            xt[q] = x[q] + 0.5 * dt * k1[q]
        _stage(tp, ep, xt, th, th_dot, assist, k2)
        for q in range(plant.N_X):
            xt[q] = x[q] + 0.5 * dt * k2[q]
        _stage(tp, ep, xt, th, th_dot, assist, k3)
        for q in range(plant.N_X):
            xt[q] = x[q] + dt * k3[q]
        _stage(tp, ep, xt, th, th_dot, assist, k4)
        if j % n_sub == 0:
            r = j // n_sub
            for q in range(plant.N_X):
                x_log[r, q] = x[q]
            i_log[r] = i_cmd
            tq_log[r] = sensed
            ay_log[r] = ay
        for q in range(plant.N_X):
            x[q] += dt / 6.0 * (k1[q] + 2.0 * k2[q] + 2.0 * k3[q] + k4[q])
    carry[:N_CARRY] = x


@njit(cache=True)
def _stage(tp, ep, x, th, th_dot, assist, out):
    """Derivative of the truth at x: the torsion bar's and the assist's road-wheel torque
    into the steer-by-wire plant's tyres and friction; returns the lateral acceleration."""
    tau_d = ep.k_tb_N_m_rad * (th - ep.r_c * x[plant.DELTA])
    tau_d += ep.c_tb_N_m_s_rad * (th_dot - ep.r_c * x[plant.DELTA_DOT])
    return plant._deriv(tp, x, ep.r_c * tau_d + assist, out)


flush_stale(globals(), KERNEL_SOURCES)
