"""Truth plant of the simulation: deliberately not the design model of eq. (4).

What differs from the observers' model, as on the real car:
- each design parameter off by a random factor (default +-10 %);
- Coulomb friction in the steering (default 10 N m at the road wheels);
- saturating tyres (Fiala brush model, friction coefficient mu), with the pneumatic
  trail collapsing as the tyre saturates;
- a PID position controller closing the loop on the *measured* steer angle produces
  the motor current from the driver's command, at 1 kHz, with a current limit;
- sensor noise, sample-and-hold at each CAN message's cycle, and quantisation at
  the bus resolution.

Sudden faults are injected at an onset: steer-angle sensor bias (deg), yaw-rate sensor
bias (deg/s), current-sensor bias (A), motor-constant drop (fraction lost).

The integration runs compiled (numba) at 1 ms with RK4, in pieces that carry its state
(sbw_can.sim.stream); the sensors are sampled at the monitor's T_s and held at the
message cycles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numba import njit

from firmware_model.kernel_cache import flush_stale
from sbw_can._jit import KERNEL_SOURCES
from sbw_can.sim.params import G_M_S2, VehicleParams
from sbw_can.sim.scenario import FAULTS

MISMATCHED = (
    "m_kg",
    "a_m",
    "b_m",
    "Iz_kg_m2",
    "C_af_N_rad",
    "C_ar_N_rad",
    "t_p_m",
    "t_m_m",
    "J_w_kg_m2",
    "b_w_N_m_s_rad",
    "eta",
    "k_m_N_m_A",
)


@dataclass(frozen=True)
class Sensors:
    """Noise (1 sigma) of each measured signal, and its bus resolution (LSB) and message
    cycle (s). `default_sensors()` takes the resolutions and cycles from the bus contract,
    dbc/sbw.dbc; the noise levels are the plant's:

    - steer angle 0.01 deg: a 14-bit absolute encoder on the pinion, through the ratio;
    - current 0.2 A: shunt amplifier noise of a 60 A drive;
    - yaw rate 0.05 deg/s: automotive MEMS rate sensors are specified near
      0.005-0.01 deg/s/sqrt(Hz); over the ESC cluster's ~40 Hz bandwidth that is
      0.03-0.06 deg/s rms;
    - speed 0.02 m/s: wheel-speed based, at steady speed.
    """

    steer_lsb_deg: float
    current_lsb_A: float
    yaw_lsb_deg_s: float
    speed_lsb_m_s: float
    handwheel_lsb_deg: float
    actuator_cycle_s: float
    yaw_cycle_s: float
    speed_cycle_s: float
    driver_cycle_s: float
    steer_noise_deg: float = 0.01
    current_noise_A: float = 0.2
    yaw_noise_deg_s: float = 0.05
    speed_noise_m_s: float = 0.02


@lru_cache(maxsize=1)
def default_sensors() -> Sensors:
    """Sensors with the resolutions and cycle times of the bundled DBC."""
    from sbw_can.bus.contract import load_contract

    c = load_contract()
    return Sensors(
        steer_lsb_deg=c.lsb("SBW_Actuator", "SteerAngle"),
        current_lsb_A=c.lsb("SBW_Actuator", "MotorCurrent"),
        yaw_lsb_deg_s=c.lsb("ESC_Yaw", "YawRate"),
        speed_lsb_m_s=c.lsb("ESC_Speed", "VehicleSpeed"),
        handwheel_lsb_deg=c.lsb("SBW_DriverCmd", "HandwheelAngle"),
        actuator_cycle_s=c.cycle_s("SBW_Actuator"),
        yaw_cycle_s=c.cycle_s("ESC_Yaw"),
        speed_cycle_s=c.cycle_s("ESC_Speed"),
        driver_cycle_s=c.cycle_s("SBW_DriverCmd"),
    )


@dataclass(frozen=True)
class PlantExtras:
    """Truth-plant properties that the design model leaves out."""

    coulomb_N_m: float = 10.0
    coulomb_eps_rad_s: float = 0.02  # smoothing of sign(delta_dot) for the integrator
    mu: float = 1.0
    current_limit_A: float = 60.0
    # PID on the measured steer angle; the design's closed-loop bandwidth 40 rad/s.
    ctrl_omega_rad_s: float = 40.0
    ctrl_zeta: float = 0.8
    ctrl_dt_s: float = 0.001


DEFAULT_EXTRAS = PlantExtras()

# The truth state x = [beta, r, delta, delta_dot] (eq. (4)'s order, as `true_state`).
N_X = 4
BETA, R, DELTA, DELTA_DOT = range(N_X)

# Fault codes as the kernel reads them: the index in FAULTS (numba freezes module-level
# ints as constants at compile time). Yaw and current biases are added after integration.
FAULT_STEER_BIAS = FAULTS.index("steer-angle-bias")
FAULT_MOTOR_CONSTANT_DROP = FAULTS.index("motor-constant-drop")
FAULT_STEER_DRIFT = FAULTS.index("steer-angle-drift")
FAULT_MOTOR_FADE = FAULTS.index("motor-constant-fade")


class PlantParams(NamedTuple):
    """What the compiled integrator reads, by name, in SI units. All floats (the fault
    code too), so that numba sees one type whatever the caller passed."""

    m_kg: float
    a_m: float
    b_m: float
    Iz_kg_m2: float
    C_af_N_rad: float
    C_ar_N_rad: float
    t_p_m: float
    t_m_m: float
    J_w_kg_m2: float
    b_w_N_m_s_rad: float
    k_t_N_m_A: float  # road-wheel torque per motor ampere, truth
    V_m_s: float
    mu: float
    F_c_N_m: float  # Coulomb friction
    eps_rad_s: float  # smoothing of sign(delta_dot)
    Kp_N_m_rad: float  # PID gains of the position controller
    Ki_N_m_rad_s: float  # N m per (rad s)
    Kd_N_m_s_rad: float
    J_ff_kg_m2: float  # feedforward of the command's acceleration and rate (nominal)
    b_ff_N_m_s_rad: float
    k_t_nom_N_m_A: float  # torque per ampere the controller assumes (nominal)
    i_lim_A: float
    dt_s: float  # controller and integration step
    onset_s: float
    fault: float  # index in FAULTS
    mag: float  # fault magnitude in SI: rad, rad/s, A or fraction of k_m lost


@njit(cache=True)
def _fiala(alpha, C, Fz, mu):
    """Lateral force of a brush-model tyre (N) and its saturation level 0..1."""
    Fmax = mu * Fz
    t = math.tan(alpha)
    a_sl = 3.0 * Fmax / C
    if abs(t) >= a_sl:
        return math.copysign(Fmax, t), 1.0
    s = abs(t) / a_sl
    F = C * t * (1.0 - s + s * s / 3.0)
    return F, s


@njit(cache=True)
def _deriv(p, x, i_true, out):
    m = p.m_kg
    a = p.a_m
    b = p.b_m
    Iz = p.Iz_kg_m2
    V = p.V_m_s
    L = a + b
    alpha_f = x[DELTA] - x[BETA] - a * x[R] / V
    alpha_r = -x[BETA] + b * x[R] / V
    Ff, sf = _fiala(alpha_f, p.C_af_N_rad, m * G_M_S2 * b / L, p.mu)
    Fr, _ = _fiala(alpha_r, p.C_ar_N_rad, m * G_M_S2 * a / L, p.mu)
    # Aligning torque: pneumatic trail falls to zero as the front tyre saturates.
    tau_a = (p.t_p_m * (1.0 - sf) + p.t_m_m) * Ff
    out[BETA] = (Ff + Fr) / (m * V) - x[R]
    out[R] = (a * Ff - b * Fr) / Iz
    out[DELTA] = x[DELTA_DOT]
    friction = p.F_c_N_m * math.tanh(x[DELTA_DOT] / p.eps_rad_s)
    out[DELTA_DOT] = (p.k_t_N_m_A * i_true - p.b_w_N_m_s_rad * x[DELTA_DOT] - tau_a - friction) / p.J_w_kg_m2
    return (Ff + Fr) / m


# The carried state of a run between pieces: the truth x, then the PID's integral.
INTEG = N_X
N_CARRY = N_X + 1


# nogil: the emulator's thread that simulates pieces ahead must not stall its sender
@njit(cache=True, nogil=True)
def _integrate(p, cmd, s0, steer_noise, carry, n_sub, x_log, i_log, ay_log, steer_meas_log):
    """RK4 over the 1 kHz controller grid from controller step s0, logging every
    `n_sub`-th step into the logs' rows; `carry` holds x and the PID integral in and out,
    so a run integrated in pieces is the run integrated whole.

    cmd[j]: road-wheel command (rad) at controller step s0 - 1 + j (one neighbour each
    side of the piece for the command's rate and acceleration, taken as 0 at step 0);
    steer_noise[j]: noise of the angle sensor as the controller reads it at step s0 + j.
    Faults acting here: FAULT_STEER_BIAS on the angle the controller reads (rad),
    FAULT_MOTOR_CONSTANT_DROP on the torque (fraction), and their ramps FAULT_STEER_DRIFT
    (rad/s) and FAULT_MOTOR_FADE (fraction per minute, down to no torque); the yaw-rate
    and current faults touch only the reported values.
    """
    dt = p.dt_s
    fault = int(p.fault)
    x = carry[:N_X].copy()
    integ = carry[INTEG]
    k1 = np.empty(N_X)
    k2 = np.empty(N_X)
    k3 = np.empty(N_X)
    k4 = np.empty(N_X)
    xt = np.empty(N_X)
    for j in range(x_log.shape[0] * n_sub):
        s = s0 + j
        t = s * dt
        faulted = t >= p.onset_s
        meas = x[DELTA] + steer_noise[j]
        if faulted and fault == FAULT_STEER_BIAS:
            meas += p.mag
        elif faulted and fault == FAULT_STEER_DRIFT:
            meas += p.mag * (t - p.onset_s)
        c = cmd[j + 1]
        c_dot = (cmd[j + 2] - cmd[j]) / (2.0 * dt) if s > 0 else 0.0
        c_ddot = (cmd[j + 2] - 2.0 * c + cmd[j]) / (dt * dt) if s > 0 else 0.0
        e = c - meas
        # Rate from the motor's own encoder (not the diagnosed angle sensor).
        torque = (
            p.Kp_N_m_rad * e
            + p.Ki_N_m_rad_s * integ
            + p.Kd_N_m_s_rad * (c_dot - x[DELTA_DOT])
            + p.J_ff_kg_m2 * c_ddot
            + p.b_ff_N_m_s_rad * c_dot
        )
        i_cmd = torque / p.k_t_nom_N_m_A
        lim = p.i_lim_A
        if i_cmd > lim:
            i_cmd = lim
        elif i_cmd < -lim:
            i_cmd = -lim
        else:
            integ += e * dt  # anti-windup: integrate only when not saturated
        kt_scale = 1.0 - p.mag if (faulted and fault == FAULT_MOTOR_CONSTANT_DROP) else 1.0
        if faulted and fault == FAULT_MOTOR_FADE:  # mag: the fraction lost per minute
            kt_scale = max(0.0, 1.0 - p.mag * (t - p.onset_s) / 60.0)
        i_true = i_cmd
        ay = _deriv(p, x, i_true * kt_scale, k1)
        for q in range(N_X):
            xt[q] = x[q] + 0.5 * dt * k1[q]
        _deriv(p, xt, i_true * kt_scale, k2)
        for q in range(N_X):
            xt[q] = x[q] + 0.5 * dt * k2[q]
        _deriv(p, xt, i_true * kt_scale, k3)
        for q in range(N_X):
            xt[q] = x[q] + dt * k3[q]
        _deriv(p, xt, i_true * kt_scale, k4)
        if j % n_sub == 0:
            r = j // n_sub
            for q in range(N_X):
                x_log[r, q] = x[q]
            i_log[r] = i_true
            ay_log[r] = ay
            steer_meas_log[r] = meas
        for q in range(N_X):
            x[q] += dt / 6.0 * (k1[q] + 2.0 * k2[q] + 2.0 * k3[q] + k4[q])
    carry[:N_X] = x
    carry[INTEG] = integ


def mismatched(p: VehicleParams, rng: np.random.Generator, spread: float) -> VehicleParams:
    """The truth vehicle: each parameter of MISMATCHED scaled by U(1-spread, 1+spread)."""
    return p.scaled(**{n: float(rng.uniform(1.0 - spread, 1.0 + spread)) for n in MISMATCHED})


def fault_si(fault: str, magnitude: float) -> float:
    """A fault's magnitude in SI units (rad, rad/s, A or fraction of k_m lost; a drift's
    per second, the motor's fade per minute)."""
    if fault not in FAULTS:
        raise ValueError(f"unknown fault {fault!r}; one of {FAULTS}")
    if fault in ("steer-angle-bias", "yaw-rate-bias", "steer-angle-drift", "yaw-rate-drift"):
        return math.radians(magnitude)
    return 0.0 if fault == "none" else magnitude


def plant_params(
    truth: VehicleParams,
    nominal: VehicleParams,
    V_m_s: float,
    fault: str,
    magnitude: float,
    onset_s: float,
    extras: PlantExtras,
) -> PlantParams:
    """What the integrator reads: the truth vehicle, and a controller tuned on the nominal
    parameters (it does not know the truth) to the extras' closed-loop bandwidth."""
    w, z = extras.ctrl_omega_rad_s, extras.ctrl_zeta
    J, bw = nominal.J_w_kg_m2, nominal.b_w_N_m_s_rad
    Kp = J * w * w
    values = {
        "m_kg": truth.m_kg,
        "a_m": truth.a_m,
        "b_m": truth.b_m,
        "Iz_kg_m2": truth.Iz_kg_m2,
        "C_af_N_rad": truth.C_af_N_rad,
        "C_ar_N_rad": truth.C_ar_N_rad,
        "t_p_m": truth.t_p_m,
        "t_m_m": truth.t_m_m,
        "J_w_kg_m2": truth.J_w_kg_m2,
        "b_w_N_m_s_rad": truth.b_w_N_m_s_rad,
        "k_t_N_m_A": truth.torque_per_amp_N_m_A,
        "V_m_s": V_m_s,
        "mu": extras.mu,
        "F_c_N_m": extras.coulomb_N_m,
        "eps_rad_s": extras.coulomb_eps_rad_s,
        "Kp_N_m_rad": Kp,
        "Ki_N_m_rad_s": Kp * w / 5.0,
        "Kd_N_m_s_rad": max(2.0 * z * w * J - bw, 0.0),
        "J_ff_kg_m2": J,
        "b_ff_N_m_s_rad": bw,
        "k_t_nom_N_m_A": nominal.torque_per_amp_N_m_A,
        "i_lim_A": extras.current_limit_A,
        "dt_s": extras.ctrl_dt_s,
        "onset_s": onset_s,
        "fault": FAULTS.index(fault),
        "mag": fault_si(fault, magnitude),
    }
    return PlantParams(**{name: float(v) for name, v in values.items()})


flush_stale(globals(), KERNEL_SOURCES)  # cached kernels are stale when what they compile in changes
