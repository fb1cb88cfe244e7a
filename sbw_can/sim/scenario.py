"""Scenarios and measurements: the plain data of a run, with nothing heavy to import.

The emulator, the command line and the campaigns share these names; the truth plant
(numba) and the driver model (scipy) that produce `Measurements` load only when a
scenario is actually simulated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The paper's sudden faults, then slow ones: each a ramp from the onset at a rate (the
# magnitude), the same sensor or motor fault growing (issue 13's drifts)
FAULTS = (
    "none", "steer-angle-bias", "yaw-rate-bias", "current-sensor-bias", "motor-constant-drop",
    "steer-angle-drift", "yaw-rate-drift", "current-sensor-drift", "motor-constant-fade",
    "driver-torque-bias",  # the EPS plant's torque sensor (sbw_can.sim.eps)
)  # fmt: skip
FAULT_UNITS = {
    "none": "",
    "steer-angle-bias": "deg",
    "yaw-rate-bias": "deg/s",
    "current-sensor-bias": "A",
    "motor-constant-drop": "fraction of k_m lost",
    "steer-angle-drift": "deg/s",
    "yaw-rate-drift": "deg/s per s",
    "current-sensor-drift": "A/s",
    "motor-constant-fade": "fraction of k_m lost per minute",
    "driver-torque-bias": "N·m",
}
# The paper's sizes; the drifts issue 13's (0.1 deg/s, 0.1 deg/s per s, 10 %/min), the
# current's reaching the paper's 5 A in 50 s
DEFAULT_MAGNITUDE = {
    "none": 0.0,
    "steer-angle-bias": 1.0,
    "yaw-rate-bias": 2.8,
    "current-sensor-bias": 5.0,
    "motor-constant-drop": 0.5,
    "steer-angle-drift": 0.1,
    "yaw-rate-drift": 0.1,
    "current-sensor-drift": 0.1,
    "motor-constant-fade": 0.1,
    "driver-torque-bias": 1.0,  # 16 N m at the road wheels through the column, 1.7 A's worth
}
DRIFTS = {  # a slow fault and the sudden one it ramps
    "steer-angle-drift": "steer-angle-bias",
    "yaw-rate-drift": "yaw-rate-bias",
    "current-sensor-drift": "current-sensor-bias",
    "motor-constant-fade": "motor-constant-drop",
}
MANEUVERS = ("slalom", "slalom-1hz", "lane-change", "constant-radius", "straight")
NO_FAULT_SET = ("slalom", "slalom-1hz", "lane-change", "constant-radius")
# The spread of the truth plant's parameters about the parameter file that the shipped
# calibration is fit over (each seed draws one vehicle within it): the design's assumption.
DESIGN_MISMATCH = 0.10


@dataclass(frozen=True)
class Scenario:
    """One simulated run. Magnitude in the fault's unit (FAULT_UNITS)."""

    fault: str = "none"
    magnitude: float | None = None  # None: the fault's default (paper values)
    onset_s: float = 5.0
    speed_m_s: float = 6.5
    maneuver: str = "slalom"
    duration_s: float = 10.0
    seed: int = 0
    mismatch: float = DESIGN_MISMATCH  # spread of the truth's parameters about the file's
    # the vehicle: its parameters drawn within the spread from this seed (None: the run's)
    vehicle_seed: int | None = None
    lat_accel_m_s2: float = 4.0
    # sensor noise (1 sigma) in place of the plant's (sbw_can.sim.plant.Sensors); None: its own
    yaw_noise_deg_s: float | None = None
    steer_noise_deg: float | None = None

    @property
    def magnitude_value(self) -> float:
        return DEFAULT_MAGNITUDE[self.fault] if self.magnitude is None else self.magnitude

    @property
    def vehicle(self) -> int:
        """The seed the truth's parameters are drawn from."""
        return self.seed if self.vehicle_seed is None else self.vehicle_seed


@dataclass(frozen=True)
class Measurements:
    """What the monitor receives, one row per T_s step, in SI units.

    Each signal is sampled at its message's cycle, held in between, quantised at the
    bus resolution; `t_s` is the step time. Truth values ride along for plots and tests.
    """

    t_s: np.ndarray
    current_A: np.ndarray
    yaw_rate_rad_s: np.ndarray
    steer_angle_rad: np.ndarray
    speed_m_s: np.ndarray
    lat_accel_m_s2: np.ndarray
    handwheel_rad: np.ndarray
    true_state: np.ndarray  # (n, 4) beta, r, delta, delta_dot
    true_current_A: np.ndarray
    driver_torque_N_m: np.ndarray  # the column's torque sensor (EPS); NaN on steer-by-wire

    def core_inputs(self) -> tuple[np.ndarray, ...]:
        """The core's inputs in `firmware_model.run`'s order: current, yaw rate, steer
        angle, speed, handwheel angle, driver torque."""
        return (
            self.current_A, self.yaw_rate_rad_s, self.steer_angle_rad, self.speed_m_s, self.handwheel_rad,
            self.driver_torque_N_m,
        )  # fmt: skip
