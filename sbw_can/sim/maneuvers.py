"""Driver commands: road-wheel steer angle programs sampled at the controller rate.

Amplitudes are set for a target peak lateral acceleration through the linear
bicycle model's gain at the manoeuvre's frequency, so one set of names means the
same severity at every speed. A small band-limited driver correction rides on top.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

from sbw_can.sim.model import A_matrix
from sbw_can.sim.params import VehicleParams
from sbw_can.sim.scenario import MANEUVERS

MAX_ROAD_WHEEL_RAD = math.radians(30.0)  # near full lock of a road car


def lat_accel_gain(p: VehicleParams, V_m_s: float, f_hz: float) -> float:
    """|a_y / delta| (m/s^2 per rad) of the linear bicycle model, eq. (2), at f_hz."""
    A = A_matrix(p, V_m_s)
    Av, Bv = A[:2, :2], A[:2, 2]
    w = 2.0 * math.pi * f_hz
    xv = np.linalg.solve(1j * w * np.eye(2) - Av, Bv)
    # a_y = V (beta_dot + r)
    return float(abs(V_m_s * (1j * w * xv[0] + xv[1])))


def _sine(t: np.ndarray, f: float) -> np.ndarray:
    return np.sin(2.0 * math.pi * f * t)


def _program(name: str, t: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit-amplitude shape of each manoeuvre and the frequency that sets its gain."""
    if name == "slalom":
        return _sine(t, 0.4), 0.4
    if name == "slalom-1hz":
        return _sine(t, 1.0), 1.0
    if name == "lane-change":
        # Out and back to the lane every 8 s from t = 1 s: one period of
        # sin(x) - sin(2x)/2 over 2 s, whose rate starts and ends at zero as a driver's
        # does (a bare sine period would start with a kink); 1/1.299 scales its peak to 1.
        tau = np.mod(t - 1.0, 8.0)
        x = 2.0 * math.pi * 0.5 * tau
        return np.where((t >= 1.0) & (tau < 2.0), (np.sin(x) - 0.5 * np.sin(2.0 * x)) / 1.299, 0.0), 0.5
    if name == "constant-radius":
        # Turn in smoothly (raised cosine) over 2 s from t = 1 s, then hold the radius.
        u = np.clip((t - 1.0) / 2.0, 0.0, 1.0)
        return 0.5 * (1.0 - np.cos(math.pi * u)), 0.0
    if name == "straight":
        return np.zeros_like(t), 0.0
    raise ValueError(f"unknown manoeuvre {name!r}; one of {MANEUVERS}")


class RoadWheelCommand:
    """The driver's road-wheel command (rad) at dt_s, peak lateral accel ~`lat_accel_m_s2`,
    handed out in consecutive pieces (`take`): any split of a run gives the same samples.

    The manoeuvre's shape is a function of time; the driver's corrections are white noise
    (drawn in order from `rng`) through a 1 Hz second-order low-pass whose state carries
    over between pieces, scaled to `driver_noise_deg` rms by the filter's stationary gain.
    """

    def __init__(
        self,
        name: str,
        p: VehicleParams,
        V_m_s: float,
        dt_s: float,
        rng: np.random.Generator,
        lat_accel_m_s2: float = 4.0,
        driver_noise_deg: float = 0.1,
    ) -> None:
        _, f = _program(name, np.zeros(1))  # an unknown name fails here, before any work
        self.name, self.dt_s, self.rng = name, dt_s, rng
        self.amp = min(lat_accel_m_s2 / lat_accel_gain(p, V_m_s, f), MAX_ROAD_WHEEL_RAD)
        self.b, self.a = scipy.signal.butter(2, 1.0, fs=1.0 / dt_s)
        # rms of the filter's output for unit white noise: sqrt(sum h_k^2) of its impulse
        # response, taken over 60 s (the 1 Hz poles have decayed by ~1e-160 by then).
        impulse = np.zeros(round(60.0 / dt_s))
        impulse[0] = 1.0
        rms = math.sqrt(float(np.sum(scipy.signal.lfilter(self.b, self.a, impulse) ** 2)))
        self.scale = math.radians(driver_noise_deg) / rms
        self.zi = np.zeros(max(len(self.a), len(self.b)) - 1)
        self.next_k = 0

    def take(self, n: int) -> np.ndarray:
        """The next n samples of the command."""
        t = np.arange(self.next_k, self.next_k + n) * self.dt_s
        self.next_k += n
        shape, _ = _program(self.name, t)
        corr, self.zi = scipy.signal.lfilter(self.b, self.a, self.rng.normal(0.0, 1.0, n), zi=self.zi)
        return self.amp * shape + self.scale * corr
