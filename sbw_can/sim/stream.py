"""A simulated run in pieces: the driver, the truth plant and the sensors, piece by piece.

Any split of a run gives the same samples: each noise source draws in order from a
generator of its own (spawned from the scenario's seed), and the driver's filter and the
plant's integrator carry their state from one piece to the next. So `measurements` of a
run held whole and the emulator streaming a long run to its output see the same values,
the latter with memory flat in the run's length.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import replace

import numpy as np

from sbw_can.sim import eps, plant
from sbw_can.sim.maneuvers import RoadWheelCommand
from sbw_can.sim.params import VehicleParams, load_vehicle
from sbw_can.sim.scenario import Measurements, Scenario

# the driver's torque on the bus: opendbc's Ford SteeringColumnTorque's resolution
TORQUE_LSB_N_M = 0.0625
PIECE_S = 10.0  # the emulator's piece: small beside memory, large beside the per-piece cost


def _sample_hold(values: np.ndarray, every: int) -> np.ndarray:
    """Each sample held for `every` steps from the piece's first (pieces start on a
    multiple of every message's cycle)."""
    return values[(np.arange(values.shape[0]) // every) * every]


def _quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    return np.round(x / lsb) * lsb


class PlantStream:
    """The measurements of scenario `sc` every T_s, in consecutive pieces (`take`).

    The truth vehicle is drawn from `default_rng(seed)`; the driver's corrections and the
    noise of the steer-angle, yaw-rate, current and speed sensors each from a generator
    spawned from the seed. The controller is tuned on the nominal parameters.
    """

    def __init__(
        self,
        sc: Scenario,
        T_s: float,
        nominal: VehicleParams | None = None,
        extras: plant.PlantExtras | None = None,
        sensors: plant.Sensors | None = None,
    ) -> None:
        self.extras = extras or plant.DEFAULT_EXTRAS
        self.sensors = sensors or plant.default_sensors()
        noise = {"yaw_noise_deg_s": sc.yaw_noise_deg_s, "steer_noise_deg": sc.steer_noise_deg}
        self.sensors = replace(self.sensors, **{k: v for k, v in noise.items() if v is not None})
        self.nominal = nominal or load_vehicle()
        dt = self.extras.ctrl_dt_s
        self.n_sub = round(T_s / dt)
        if self.n_sub < 1 or abs(self.n_sub * dt - T_s) > 1e-12:
            raise ValueError("T_s must be a multiple of the controller period")
        self.T_s = T_s
        self.onset_s = sc.onset_s if sc.fault != "none" else math.inf
        self.fault = sc.fault
        self.fault_si = plant.fault_si(sc.fault, sc.magnitude_value)
        # a parameter file with a steering column, torsion bar and boost curve: the EPS plant
        self.eps = eps.is_eps(self.nominal)
        if sc.fault == "driver-torque-bias" and not self.eps:
            raise ValueError("driver-torque-bias is a fault of the EPS plant's torque sensor (--vehicle eps)")
        rng = np.random.default_rng(sc.vehicle)
        if self.eps:
            truth = self.nominal.scaled(**{n: float(rng.uniform(1 - sc.mismatch, 1 + sc.mismatch))
                                           for n in eps.MISMATCHED})  # fmt: skip
            self.params, self.eps_params = eps.eps_params(
                truth, self.nominal, sc.speed_m_s, sc.fault, self.fault_si, self.onset_s, eps.DEFAULT_EPS
            )
            self.k_t_truth = truth.torque_per_amp_N_m_A
        else:
            truth = plant.mismatched(self.nominal, rng, sc.mismatch)
            self.params = plant.plant_params(
                truth, self.nominal, sc.speed_m_s, sc.fault, sc.magnitude_value, self.onset_s, self.extras
            )
        driver, self.steer_rng, self.yaw_rng, self.current_rng, self.speed_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(sc.seed).spawn(5)
        )
        # the torque sensor's own generator, spawned after the others: theirs stay as they were
        self.torque_rng = np.random.default_rng(np.random.SeedSequence(sc.seed).spawn(6)[5])
        self.command = RoadWheelCommand(
            sc.maneuver, self.nominal, sc.speed_m_s, dt, driver, lat_accel_m_s2=sc.lat_accel_m_s2
        )
        self.V_m_s = sc.speed_m_s
        s = self.sensors
        self.every = {
            name: round(cycle / T_s)
            for name, cycle in (
                ("actuator", s.actuator_cycle_s),
                ("yaw", s.yaw_cycle_s),
                ("speed", s.speed_cycle_s),
                ("driver", s.driver_cycle_s),
            )
        }
        self.alignment = math.lcm(*self.every.values())
        # The run has round(duration / dt) + 1 controller samples, T_s steps of them whole.
        self.n_steps = (round(sc.duration_s / dt) + 1) // self.n_sub
        self.next_step = 0
        self.carry = np.zeros(eps.N_CARRY if self.eps else plant.N_CARRY)
        self.cmd_tail = np.array([0.0, *self.command.take(1)])  # steps -1 (unused) and 0

    def pieces(self, piece_steps: int | None = None) -> Iterator[Measurements]:
        """The rest of the run in pieces of `piece_steps` (default PIECE_S; rounded up to a
        whole number of every message's cycle) and a shorter last one."""
        n = piece_steps or round(PIECE_S / self.T_s)
        n = -(-n // self.alignment) * self.alignment
        while self.next_step < self.n_steps:
            yield self.take(min(n, self.n_steps - self.next_step))

    def take(self, m: int) -> Measurements:
        """The next m steps' measurements. Unless the run ends with it, a piece must be a
        whole number of every message's cycle (sample-and-hold restarts at a piece)."""
        if m % self.alignment and self.next_step + m < self.n_steps:
            raise ValueError(f"a piece of {m} steps splits a message cycle ({self.alignment} steps)")
        k0, sub, s = self.next_step, self.n_sub, self.sensors
        cmd = np.concatenate([self.cmd_tail, self.command.take(m * sub)])  # steps k0 sub - 1 ...
        self.cmd_tail = cmd[-2:].copy()
        steer_noise = self.steer_rng.normal(0.0, math.radians(s.steer_noise_deg), m * sub)
        x_log = np.zeros((m, plant.N_X))
        i_log, ay_log, steer_log, tq_log = np.zeros(m), np.zeros(m), np.zeros(m), np.full(m, math.nan)
        t = (k0 + np.arange(m)) * self.T_s
        after = t >= self.onset_s
        since = t - self.onset_s  # a drift's ramp
        if self.eps:
            # the driver holds the handwheel on the command; the column sensor reads it
            tq_noise = self.torque_rng.normal(0.0, eps.DEFAULT_EPS.torque_noise_N_m, m * sub)
            eps._integrate(
                self.params, self.eps_params, self.k_t_truth, cmd * self.nominal.r_s, k0 * sub, tq_noise,
                self.carry, sub, x_log, i_log, tq_log, ay_log,
            )  # fmt: skip
            steer_log = cmd[1::sub][:m] + steer_noise[::sub]
            if self.fault == "steer-angle-bias":
                steer_log = steer_log + np.where(after, self.fault_si, 0.0)
            elif self.fault == "steer-angle-drift":
                steer_log = steer_log + np.where(after, self.fault_si * since, 0.0)
        else:
            plant._integrate(
                self.params, cmd, k0 * sub, steer_noise, self.carry, sub, x_log, i_log, ay_log, steer_log
            )
        self.next_step += m

        # The angle the controller read is the one the Actuator frame reports.
        yaw = x_log[:, plant.R] + self.yaw_rng.normal(0.0, math.radians(s.yaw_noise_deg_s), m)
        cur = i_log + self.current_rng.normal(0.0, s.current_noise_A, m)
        spd = self.V_m_s + self.speed_rng.normal(0.0, s.speed_noise_m_s, m)
        if self.fault == "yaw-rate-bias":
            yaw = yaw + np.where(after, self.fault_si, 0.0)
        elif self.fault == "current-sensor-bias":
            cur = cur + np.where(after, self.fault_si, 0.0)
        elif self.fault == "yaw-rate-drift":
            yaw = yaw + np.where(after, self.fault_si * since, 0.0)
        elif self.fault == "current-sensor-drift":
            cur = cur + np.where(after, self.fault_si * since, 0.0)
        # on the EPS car one sensor gives both: the handwheel is the steer angle's source
        handwheel_deg = np.degrees((steer_log if self.eps else cmd[1::sub][:m]) * self.nominal.r_s)
        every = self.every
        return Measurements(
            t_s=t,
            current_A=_sample_hold(_quantise(cur, s.current_lsb_A), every["actuator"]),
            yaw_rate_rad_s=_sample_hold(
                np.radians(_quantise(np.degrees(yaw), s.yaw_lsb_deg_s)), every["yaw"]
            ),
            steer_angle_rad=_sample_hold(
                np.radians(_quantise(np.degrees(steer_log), s.steer_lsb_deg)), every["actuator"]
            ),
            speed_m_s=_sample_hold(_quantise(spd, s.speed_lsb_m_s), every["speed"]),
            lat_accel_m_s2=_sample_hold(ay_log, every["yaw"]),
            handwheel_rad=_sample_hold(
                np.radians(_quantise(handwheel_deg, s.handwheel_lsb_deg)), every["driver"]
            ),
            true_state=x_log,
            true_current_A=i_log,
            driver_torque_N_m=_sample_hold(_quantise(tq_log, TORQUE_LSB_N_M), every["driver"]),
        )
