"""The diagnostic core as ECU firmware holds it (Gadda, Yih & Gerdes, AVEC'04).

Calibration constants in, one fixed step out; no I/O and no allocation per step.
Per step, at sample k with measured motor current i, yaw rate r, steer angle delta
and speed V:

1. select the speed-scheduled calibration row nearest to V on a logarithmic grid
   (A(V) of eq. (4) depends on 1/V and 1/V^2);
2. form the residuals of the two observers of eq. (5),
   rho_j[k] = delta_hat_j[k|k-1] - delta[k]  (rad);
3. advance each observer by its zero-order-hold discretisation,
   x_hat[k+1] = Phi x_hat[k] + Gamma_i i[k] + Gamma_r r[k];
4. filter each residual with the bilinear discretisation of eq. (6),
   H(s) = s^2 / (s^2 + 20 s + 100);
5. compare |rho_j'| with thresholds and isolate (section 2.2). The thresholds are
   scheduled by speed and, beyond the paper, may grow with the driver's steering
   activity: thr_j = thr0_j(V) + g_j(V) E, where E is a decaying peak of
   |H(s) delta_cmd|, the driver's road-wheel command (handwheel / r_s) through the
   same filter. Model error (tyre saturation, friction) is driven by that command,
   while the command does not react to a fault in the sensors or the motor; with
   g_j = 0 this is the paper's fixed threshold. Decisions:
   both -> steer-angle sensor, only rho2 -> yaw-rate sensor, only rho1 -> motor or
   current sensor. The first crossing opens an isolation window; the decision is
   latched until `reset`, because the high-pass filter returns the residuals to zero
   while the fault persists.

The arithmetic is a numba-compiled kernel over preallocated float64/int64 arrays:
the same kernel serves one step at a time (`step`, the live monitor) and a whole
log at once (`run`, replay and simulation), so both give the same bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from functools import cached_property

import numpy as np
from numba import njit

N_STATE = 4  # x = [beta, r, delta, delta_dot] of eq. (4)
N_ROW = N_STATE * N_STATE + 2 * N_STATE  # Phi (row major), Gamma_i, Gamma_r


class Diagnosis(IntEnum):
    """Isolated fault, as the DBC's `Diagnosis` value table."""

    NONE = 0
    STEER_ANGLE_SENSOR = 1
    YAW_RATE_SENSOR = 2
    MOTOR_OR_CURRENT_SENSOR = 3


class Status(IntEnum):
    """Core status, as the DBC's `MonitorState` value table."""

    INIT = 0  # observers and filters settling after start or re-initialisation
    ACTIVE = 1
    SUSPENDED = 2  # speed outside the calibrated range: no diagnosis
    INPUT_INVALID = 3  # a non-finite input: no diagnosis, re-initialise on recovery


@dataclass(frozen=True)
class Calibration:
    """Calibration constants produced at design time (`sbw_can.design`).

    Plain floats, ints and tuples only, so that it can be serialised, compared and
    frozen. Rows of `obs1`/`obs2` are the ZOH-discretised observers of eq. (5) at the
    speeds of the grid: 16 entries of Phi (row major), 4 of Gamma_i (per A), 4 of
    Gamma_r (per rad/s). Thresholds are in rad, on the filtered residuals; the gains
    g_j (rad of residual per rad of filtered command) scale the excitation E.
    """

    T_s_s: float
    v_min_m_s: float
    v_max_m_s: float
    n_grid: int
    obs1: tuple[tuple[float, ...], ...]
    obs2: tuple[tuple[float, ...], ...]
    threshold1_rad: tuple[float, ...]
    threshold2_rad: tuple[float, ...]
    filter_ba: tuple[float, float, float, float, float]  # b0, b1, b2, a1, a2 of H(z)
    isolation_window_steps: int
    warmup_steps: int
    threshold_gain1: tuple[float, ...] = ()  # empty: zero gain (fixed thresholds)
    threshold_gain2: tuple[float, ...] = ()
    handwheel_ratio: float = 16.0  # r_s: handwheel angle per road-wheel angle
    excitation_decay: float = 0.995  # per step, of the peak hold E
    excitation_cap_rad: float = 0.0  # E assumed when the handwheel angle is unknown (NaN)
    ratio1: float = 1e-4
    ratio2: float = 1e4
    variant: str = ""
    meta: tuple[tuple[str, str], ...] = field(default=())

    def speed_grid_m_s(self) -> tuple[float, ...]:
        """Speeds of the calibration rows: logarithmic from v_min to v_max."""
        n = self.n_grid
        q = math.log(self.v_max_m_s / self.v_min_m_s) / (n - 1)
        return tuple(self.v_min_m_s * math.exp(q * k) for k in range(n))

    @cached_property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The calibration as read-only arrays for the kernel, built once per object."""
        obs = np.array([self.obs1, self.obs2], dtype=np.float64)
        if obs.shape != (2, self.n_grid, N_ROW):
            raise ValueError(f"observer tables have shape {obs.shape}, expected (2, {self.n_grid}, {N_ROW})")
        zeros = (0.0,) * self.n_grid
        thr = np.array(
            [
                self.threshold1_rad,
                self.threshold2_rad,
                self.threshold_gain1 or zeros,
                self.threshold_gain2 or zeros,
            ],
            dtype=np.float64,
        )
        if thr.shape != (4, self.n_grid):
            raise ValueError(f"threshold tables have shape {thr.shape}, expected (4, {self.n_grid})")
        log_v0 = math.log(self.v_min_m_s)
        inv_dlog = (self.n_grid - 1) / math.log(self.v_max_m_s / self.v_min_m_s)
        par = np.array(
            [
                self.v_min_m_s,
                self.v_max_m_s,
                log_v0,
                inv_dlog,
                *self.filter_ba,
                1.0 / self.handwheel_ratio,
                self.excitation_decay,
                self.excitation_cap_rad,
            ],
            dtype=np.float64,
        )
        ipar = np.array([self.n_grid, self.isolation_window_steps, self.warmup_steps], dtype=np.int64)
        for a in (obs, thr, par, ipar):
            a.flags.writeable = False
        return obs, thr, par, ipar


# Layout of the preallocated state arrays.
X1, X2 = 0, 4  # observer states
W1, W2 = 8, 10  # filter states (transposed direct form II), two per residual
RAW1, RAW2, FILT1, FILT2 = 12, 13, 14, 15  # last residuals, raw and filtered (rad)
W3, EXC, THR1, THR2 = 16, 18, 19, 20  # command filter states, excitation E, thresholds in force
N_X = 21
Z_STATUS, Z_DIAG, Z_NEED_INIT, Z_WARM, Z_PENDING, Z_WAITED, Z_SEEN1, Z_SEEN2, Z_STEPS = range(9)
N_Z = 9


@dataclass(slots=True)
class State:
    """Preallocated mutable state of the core; `step` writes into it in place."""

    x: np.ndarray = field(default_factory=lambda: np.zeros(N_X, dtype=np.float64))
    z: np.ndarray = field(default_factory=lambda: _fresh_z())

    @property
    def diagnosis(self) -> Diagnosis:
        return Diagnosis(int(self.z[Z_DIAG]))

    @property
    def status(self) -> Status:
        return Status(int(self.z[Z_STATUS]))

    @property
    def rho_raw_rad(self) -> tuple[float, float]:
        """Unfiltered residuals rho1, rho2 of the last step (rad)."""
        return float(self.x[RAW1]), float(self.x[RAW2])


def _fresh_z() -> np.ndarray:
    z = np.zeros(N_Z, dtype=np.int64)
    z[Z_STATUS] = Status.INIT
    z[Z_NEED_INIT] = 1
    return z


def reset(state: State) -> None:
    """Clear the latched diagnosis and re-initialise observers and filters."""
    state.x[:] = 0.0
    state.z[:] = _fresh_z()


@njit(cache=True, nogil=True)
def _observer(obs, j, k, x, o, i, r):
    """Advance observer j in x[o:o+4] by one step with row k (eq. (5), ZOH)."""
    x0 = x[o]
    x1 = x[o + 1]
    x2 = x[o + 2]
    x3 = x[o + 3]
    for q in range(N_STATE):
        p = N_STATE * q
        x[o + q] = (
            obs[j, k, p] * x0
            + obs[j, k, p + 1] * x1
            + obs[j, k, p + 2] * x2
            + obs[j, k, p + 3] * x3
            + obs[j, k, 16 + q] * i
            + obs[j, k, 20 + q] * r
        )


@njit(cache=True, nogil=True)
def _biquad(par, x, w, u):
    """One step of H(z) (transposed direct form II) on input u with states x[w], x[w+1]."""
    y = par[4] * u + x[w]
    x[w] = par[5] * u - par[7] * y + x[w + 1]
    x[w + 1] = par[6] * u - par[8] * y
    return y


@njit(cache=True, nogil=True)
def _kernel(obs, thr, par, ipar, x, z, i, r, d, v, hw):
    """One fixed step of the core. Returns (rho1', rho2', diagnosis, status)."""
    z[Z_STEPS] += 1
    if not (math.isfinite(i) and math.isfinite(r) and math.isfinite(d) and math.isfinite(v)):
        z[Z_STATUS] = 3
        z[Z_NEED_INIT] = 1
        x[FILT1] = 0.0
        x[FILT2] = 0.0
        return 0.0, 0.0, z[Z_DIAG], z[Z_STATUS]
    if not (v >= par[0] and v <= par[1]):
        z[Z_STATUS] = 2
        z[Z_NEED_INIT] = 1
        x[FILT1] = 0.0
        x[FILT2] = 0.0
        return 0.0, 0.0, z[Z_DIAG], z[Z_STATUS]
    if z[Z_NEED_INIT] != 0:
        # Start both observers on the measured yaw rate and steer angle, with zero
        # sideslip and steer rate; the warm-up hides their convergence transient.
        for o in (X1, X2):
            x[o] = 0.0
            x[o + 1] = r
            x[o + 2] = d
            x[o + 3] = 0.0
        for w in range(W1, W2 + 2):
            x[w] = 0.0
        # Command filter starts in its steady state for the present command (output 0),
        # so a command held at start-up does not read as a burst of steering activity.
        u0 = hw * par[9] if math.isfinite(hw) else 0.0
        x[W3] = -par[4] * u0
        x[W3 + 1] = par[6] * u0
        x[EXC] = 0.0 if math.isfinite(hw) else par[11]
        z[Z_NEED_INIT] = 0
        z[Z_WARM] = ipar[2]
        z[Z_PENDING] = 0

    n_grid = ipar[0]
    k = int((math.log(v) - par[2]) * par[3] + 0.5)
    if k < 0:
        k = 0
    elif k > n_grid - 1:
        k = n_grid - 1

    rho1 = x[X1 + 2] - d
    rho2 = x[X2 + 2] - d
    _observer(obs, 0, k, x, X1, i, r)
    _observer(obs, 1, k, x, X2, i, r)

    y1 = _biquad(par, x, W1, rho1)
    y2 = _biquad(par, x, W2, rho2)
    # Excitation: decaying peak of the filtered driver command; unknown -> the cap.
    e = par[10] * x[EXC]
    if math.isfinite(hw):
        u = abs(_biquad(par, x, W3, hw * par[9]))
        if u > e:
            e = u
    elif par[11] > e:
        e = par[11]
    x[EXC] = e
    t1 = thr[0, k] + thr[2, k] * e
    t2 = thr[1, k] + thr[3, k] * e
    x[THR1] = t1
    x[THR2] = t2
    x[RAW1] = rho1
    x[RAW2] = rho2
    x[FILT1] = y1
    x[FILT2] = y2

    if z[Z_WARM] > 0:
        z[Z_WARM] -= 1
        z[Z_STATUS] = 0
        return y1, y2, z[Z_DIAG], z[Z_STATUS]
    z[Z_STATUS] = 1
    if z[Z_DIAG] != 0:
        return y1, y2, z[Z_DIAG], z[Z_STATUS]

    c1 = abs(y1) > t1
    c2 = abs(y2) > t2
    if z[Z_PENDING] == 0:
        if c1 or c2:
            z[Z_PENDING] = 1
            z[Z_WAITED] = 0
            z[Z_SEEN1] = 1 if c1 else 0
            z[Z_SEEN2] = 1 if c2 else 0
    else:
        z[Z_WAITED] += 1
        if c1:
            z[Z_SEEN1] = 1
        if c2:
            z[Z_SEEN2] = 1
    if z[Z_PENDING] != 0:
        if z[Z_SEEN1] != 0 and z[Z_SEEN2] != 0:
            z[Z_DIAG] = 1
        elif z[Z_WAITED] >= ipar[1]:
            z[Z_DIAG] = 3 if z[Z_SEEN1] != 0 else 2
    return y1, y2, z[Z_DIAG], z[Z_STATUS]


@njit(cache=True, nogil=True)
def _run(obs, thr, par, ipar, x, z, i, r, d, v, hw, out_f, out_raw, out_thr, out_exc, out_diag, out_status):
    for n in range(i.shape[0]):
        y1, y2, dg, st = _kernel(obs, thr, par, ipar, x, z, i[n], r[n], d[n], v[n], hw[n])
        out_f[n, 0] = y1
        out_f[n, 1] = y2
        out_raw[n, 0] = x[RAW1]
        out_raw[n, 1] = x[RAW2]
        out_thr[n, 0] = x[THR1]
        out_thr[n, 1] = x[THR2]
        out_exc[n] = x[EXC]
        out_diag[n] = dg
        out_status[n] = st


_DIAGNOSES = tuple(Diagnosis)
_STATUSES = tuple(Status)


def step(
    cal: Calibration,
    state: State,
    current_A: float,
    yaw_rate_rad_s: float,
    steer_angle_rad: float,
    speed_m_s: float,
    handwheel_angle_rad: float = math.nan,
) -> tuple[float, float, Diagnosis, Status]:
    """Advance the core by one step T_s; returns (rho1', rho2' in rad, diagnosis, status).

    rho1', rho2' are the residuals of eq. (5)-(6) after the high-pass filter H(s).
    `handwheel_angle_rad` (the driver's command) scales adaptive thresholds; when it
    is unknown (NaN) the calibration's worst-case excitation is assumed.
    A non-finite input flags `INPUT_INVALID`; a speed outside the calibration range
    flags `SUSPENDED`; in both cases no diagnosis is drawn and the observers are
    re-initialised from the next valid sample.
    """
    obs, thr, par, ipar = cal.arrays
    y1, y2, dg, st = _kernel(
        obs, thr, par, ipar, state.x, state.z, current_A, yaw_rate_rad_s, steer_angle_rad, speed_m_s,
        handwheel_angle_rad,
    )
    return y1, y2, _DIAGNOSES[dg], _STATUSES[st]


@dataclass(frozen=True, slots=True)
class Trace:
    """Per-step outputs of `run`: residuals and thresholds (rad), diagnosis, status."""

    rho_f_rad: np.ndarray  # (n, 2)
    rho_raw_rad: np.ndarray  # (n, 2)
    threshold_rad: np.ndarray  # (n, 2) thresholds in force
    excitation_rad: np.ndarray  # (n,) steering activity E that scaled them
    diagnosis: np.ndarray  # (n,) int64, Diagnosis values
    status: np.ndarray  # (n,) int64, Status values


def run(
    cal: Calibration,
    state: State,
    current_A: np.ndarray,
    yaw_rate_rad_s: np.ndarray,
    steer_angle_rad: np.ndarray,
    speed_m_s: np.ndarray,
    handwheel_angle_rad: np.ndarray | None = None,
) -> Trace:
    """Run `step` over whole input sequences with the same kernel (batch form)."""
    n = np.shape(current_A)[0]
    if handwheel_angle_rad is None:
        handwheel_angle_rad = np.full(n, math.nan)
    arrs = [
        np.ascontiguousarray(a, dtype=np.float64)
        for a in (current_A, yaw_rate_rad_s, steer_angle_rad, speed_m_s, handwheel_angle_rad)
    ]
    if any(a.shape != (n,) for a in arrs):
        raise ValueError("inputs must be one-dimensional and of equal length")
    trace = Trace(
        np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n), np.empty(n, np.int64), np.empty(n, np.int64)
    )
    _run(*cal.arrays, state.x, state.z, *arrs, trace.rho_f_rad, trace.rho_raw_rad, trace.threshold_rad,
         trace.excitation_rad, trace.diagnosis, trace.status)
    return trace
