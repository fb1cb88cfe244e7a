"""The diagnostic core as ECU firmware holds it (Gadda, Yih & Gerdes, AVEC'04).

Calibration constants in, one fixed step out; no I/O and no allocation per step.
Per step, at sample k with measured motor current i, yaw rate r, steer angle delta
and speed V:

1. interpolate the speed-scheduled calibration between the two rows around V on a
   logarithmic grid (A(V) of eq. (4) depends on 1/V and 1/V^2);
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

The arithmetic is a numba-compiled kernel over two preallocated float64 buffers,
the calibration's and the state's (two arguments keep the call from Python cheap):
the same kernel serves one step at a time (`step`, the live monitor) and a whole
log at once (`run`, replay and simulation), so both give the same bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from firmware_model.calibration import Calibration
from firmware_model.enums import Diagnosis, Status
from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import (
    BETA,
    C_A1,
    C_A2,
    C_B0,
    C_B1,
    C_B2,
    C_CAP,
    C_DECAY,
    C_INV_RS,
    C_INVDLOG,
    C_LOGV0,
    C_NGRID,
    C_OBS,
    C_RIDE,
    C_SETTLE,
    C_THR,
    C_VMAX,
    C_VMIN,
    C_WARMUP,
    C_WINDOW,
    COL1,
    COL2,
    DELTA,
    DELTA_DOT,
    EXC,
    FILT1,
    FILT2,
    G_I,
    G_R,
    N_ROW,
    N_S,
    N_STATE,
    RAW1,
    RAW2,
    S_DIAG,
    S_GAP,
    S_I_HOLD,
    S_NEED_INIT,
    S_PENDING,
    S_SEEN1,
    S_SEEN2,
    S_STATUS,
    S_STEPS,
    S_V_HOLD,
    S_WAITED,
    S_WARM,
    T_GAIN1,
    T_GAIN2,
    T_THR1,
    T_THR2,
    THR1,
    THR2,
    W1,
    W2,
    W3,
    X1,
    X2,
    R,
)


def _fresh() -> np.ndarray:
    s = np.zeros(N_S, dtype=np.float64)
    s[S_STATUS] = Status.INIT  # as reset_kernel sets it
    s[S_NEED_INIT] = 1.0
    return s


@dataclass(slots=True)
class State:
    """Preallocated mutable state of the core; `step` writes into it in place."""

    s: np.ndarray = field(default_factory=_fresh)

    @property
    def diagnosis(self) -> Diagnosis:
        return Diagnosis(int(self.s[S_DIAG]))

    @property
    def status(self) -> Status:
        return Status(int(self.s[S_STATUS]))

    @property
    def rho_raw_rad(self) -> tuple[float, float]:
        """Unfiltered residuals rho1, rho2 of the last step (rad)."""
        return float(self.s[RAW1]), float(self.s[RAW2])

    @property
    def threshold_rad(self) -> tuple[float, float]:
        """Thresholds applied at the last step (rad)."""
        return float(self.s[THR1]), float(self.s[THR2])


def reset(state: State) -> None:
    """Clear the latched diagnosis and re-initialise observers and filters."""
    reset_kernel(state.s)


@njit(cache=True, nogil=True)
def reset_kernel(s: np.ndarray) -> None:
    """`reset` for compiled callers: the state as `State()` makes it."""
    s[:] = 0.0
    s[S_STATUS] = Status.INIT.value
    s[S_NEED_INIT] = 1.0


@njit(cache=True, nogil=True)
def _observer(c, row, w, s, o, i, r):
    """Advance the observer in s[o:o+N_STATE] by one step (eq. (5), ZOH), with its matrices
    interpolated linearly (weight w, in log speed) between the rows at c[row:] and
    c[row + N_ROW:]: A(V) varies smoothly, and nearest-row selection would leave a
    speed error of up to half a grid step in the model."""
    # x_hat[k], copied: the loop overwrites s[o:o+N_STATE] component by component.
    x0 = s[o]
    x1 = s[o + 1]
    x2 = s[o + 2]
    x3 = s[o + 3]
    # x_hat[k+1] = Phi x_hat[k] + Gamma_i i[k] + Gamma_r r[k]  (eq. 5, ZOH), row q of each
    for q in range(N_STATE):
        acc = 0.0
        p = row + N_STATE * q
        for m, xm in ((0, x0), (1, x1), (2, x2), (3, x3)):
            a = c[p + m]
            acc += (a + w * (c[p + m + N_ROW] - a)) * xm
        g = c[row + G_I + q]
        acc += (g + w * (c[row + G_I + q + N_ROW] - g)) * i
        g = c[row + G_R + q]
        acc += (g + w * (c[row + G_R + q + N_ROW] - g)) * r
        s[o + q] = acc


@njit(cache=True, nogil=True)
def _biquad(c, s, w, u):
    """One step of H(z) (transposed direct form II) on input u with states s[w], s[w+1]."""
    y = c[C_B0] * u + s[w]
    s[w] = c[C_B1] * u - c[C_A1] * y + s[w + 1]
    s[w + 1] = c[C_B2] * u - c[C_A2] * y
    return y


@njit(cache=True, nogil=True)
def _not_running(s, status):
    """No diagnosis this step (status, an int Status value): re-initialise on the next."""
    s[S_STATUS] = status
    s[S_NEED_INIT] = 1.0
    s[FILT1] = 0.0
    s[FILT2] = 0.0
    s[RAW1] = 0.0
    s[RAW2] = 0.0
    return 0.0, 0.0, int(s[S_DIAG]), status


@njit(cache=True, nogil=True)
def _grid(c, v):
    """(rows n, row k0 below v, weight w of the row above, in log speed; nearest row k)."""
    n = int(c[C_NGRID])
    pos = (math.log(v) - c[C_LOGV0]) * c[C_INVDLOG]  # position on the grid, 0 .. n-1
    k0 = int(pos)
    if k0 > n - 2:
        k0 = n - 2
    w = pos - k0
    k = k0 + 1 if w >= 0.5 else k0  # nearest row, for the thresholds
    return n, k0, w, k


@njit(cache=True, nogil=True)
def _excitation(c, s, hw):
    """E: the decaying peak of the filtered driver command; unknown -> the cap."""
    e = c[C_DECAY] * s[EXC]
    if math.isfinite(hw):
        u = abs(_biquad(c, s, W3, hw * c[C_INV_RS]))
        if u > e:
            e = u
    elif c[C_CAP] > e:
        e = c[C_CAP]
    s[EXC] = e
    return e


@njit(cache=True, nogil=True)
def _ride_through(c, s, hw):
    """An invalid step within the ride-through budget: each observer predicts open loop,
    on the last valid current and its own yaw-rate estimate in place of the measurement
    (so the innovation L (r_hat - r) of eq. (5) is zero), at the last valid speed; each
    residual filter runs on, on its last residual held. No decision: a gap of a few
    steps costs no warm-up, and a fault that starts in it shows once the inputs return."""
    n, k0, w, _ = _grid(c, s[S_V_HOLD])
    _observer(c, C_OBS + k0 * N_ROW, w, s, X1, s[S_I_HOLD], s[X1 + R])
    _observer(c, C_OBS + (n + k0) * N_ROW, w, s, X2, s[S_I_HOLD], s[X2 + R])
    _biquad(c, s, W1, s[RAW1])
    _biquad(c, s, W2, s[RAW2])
    _excitation(c, s, hw)
    s[S_STATUS] = Status.INPUT_INVALID.value
    s[FILT1] = 0.0
    s[FILT2] = 0.0
    return 0.0, 0.0, int(s[S_DIAG]), Status.INPUT_INVALID.value


@njit(cache=True, nogil=True)
def step_kernel(
    c: np.ndarray, s: np.ndarray, i: float, r: float, d: float, v: float, hw: float
) -> tuple[float, float, int, int]:
    """One fixed step of the core: the entry point for compiled callers (the monitor
    engine, `sbw_can.diag.engine`, calls it from its own kernel); Python calls `step`.

    c: `Calibration.buffer`; s: `State.s`, advanced in place. Inputs: current i (A),
    yaw rate r (rad/s), steer angle d (rad), speed v (m/s), handwheel angle hw (rad,
    NaN when unknown). Returns (rho1', rho2', diagnosis, status): the filtered
    residuals in rad (float) and the Diagnosis and Status values (int). Raw residuals,
    thresholds and excitation of the step stay in s (RAW1, THR1, EXC, ...).
    """
    s[S_STEPS] += 1.0
    # IntEnum members compile to int64 constants; .value keeps the returned types
    # (float, float, int, int) that compiled callers unpack (int() of a member does not compile).
    if not (math.isfinite(i) and math.isfinite(r) and math.isfinite(d) and math.isfinite(v)):
        if s[S_NEED_INIT] == 0.0 and s[S_GAP] < c[C_RIDE]:
            s[S_GAP] += 1.0
            return _ride_through(c, s, hw)
        return _not_running(s, Status.INPUT_INVALID.value)
    if not (v >= c[C_VMIN] and v <= c[C_VMAX]):
        return _not_running(s, Status.SUSPENDED.value)
    n, k0, w, k = _grid(c, v)
    if not math.isfinite(c[int(c[C_THR]) + k]):  # a speed the calibration had no data for
        return _not_running(s, Status.SUSPENDED.value)
    if s[S_GAP] > 0.0:
        if s[S_STATUS] == Status.INPUT_INVALID.value and s[S_WARM] < c[C_SETTLE]:
            # back from a gap: the observers' correction of what they predicted is a
            # transient of the residuals, not a fault; decisions wait it out (INIT)
            s[S_WARM] = c[C_SETTLE]
        s[S_GAP] -= 1.0  # a valid step pays back one step of the ride-through budget
    s[S_I_HOLD] = i
    s[S_V_HOLD] = v
    if s[S_NEED_INIT] != 0.0:
        # Start both observers on the measured yaw rate and steer angle, with zero
        # sideslip and steer rate; the warm-up hides their convergence transient.
        for o in (X1, X2):
            s[o + BETA] = 0.0
            s[o + R] = r
            s[o + DELTA] = d
            s[o + DELTA_DOT] = 0.0
        for w in range(W1, W3):  # the residual filters' states (the command's is set below)
            s[w] = 0.0
        # Command filter starts in its steady state for the present command (output 0),
        # so a command held at start-up does not read as a burst of steering activity.
        u0 = hw * c[C_INV_RS] if math.isfinite(hw) else 0.0
        s[W3] = -c[C_B0] * u0
        s[W3 + 1] = c[C_B2] * u0
        s[EXC] = 0.0 if math.isfinite(hw) else c[C_CAP]
        s[S_NEED_INIT] = 0.0
        s[S_GAP] = 0.0
        s[S_WARM] = c[C_WARMUP]
        s[S_PENDING] = 0.0

    rho1 = s[X1 + DELTA] - d
    rho2 = s[X2 + DELTA] - d
    _observer(c, C_OBS + k0 * N_ROW, w, s, X1, i, r)
    _observer(c, C_OBS + (n + k0) * N_ROW, w, s, X2, i, r)
    y1 = _biquad(c, s, W1, rho1)
    y2 = _biquad(c, s, W2, rho2)
    e = _excitation(c, s, hw)
    t = int(c[C_THR]) + k
    t1 = c[t + T_THR1 * n] + c[t + T_GAIN1 * n] * e
    t2 = c[t + T_THR2 * n] + c[t + T_GAIN2 * n] * e
    s[THR1] = t1
    s[THR2] = t2
    s[RAW1] = rho1
    s[RAW2] = rho2
    s[FILT1] = y1
    s[FILT2] = y2

    if s[S_WARM] > 0.0:
        s[S_WARM] -= 1.0
        s[S_STATUS] = Status.INIT.value
        return y1, y2, int(s[S_DIAG]), Status.INIT.value
    s[S_STATUS] = Status.ACTIVE.value
    if s[S_DIAG] != Diagnosis.NONE.value:
        return y1, y2, int(s[S_DIAG]), Status.ACTIVE.value

    c1 = abs(y1) > t1
    c2 = abs(y2) > t2
    if s[S_PENDING] == 0.0:
        if c1 or c2:
            s[S_PENDING] = 1.0
            s[S_WAITED] = 0.0
            s[S_SEEN1] = 1.0 if c1 else 0.0
            s[S_SEEN2] = 1.0 if c2 else 0.0
    else:
        s[S_WAITED] += 1.0
        if c1:
            s[S_SEEN1] = 1.0
        if c2:
            s[S_SEEN2] = 1.0
    if s[S_PENDING] != 0.0:
        if s[S_SEEN1] != 0.0 and s[S_SEEN2] != 0.0:
            s[S_DIAG] = Diagnosis.STEER_ANGLE_SENSOR.value
        elif s[S_WAITED] >= c[C_WINDOW]:  # window over, one residual crossed: which one isolates
            seen1 = s[S_SEEN1] != 0.0
            s[S_DIAG] = Diagnosis.MOTOR_OR_CURRENT_SENSOR.value if seen1 else Diagnosis.YAW_RATE_SENSOR.value
    return y1, y2, int(s[S_DIAG]), Status.ACTIVE.value


@njit(cache=True, nogil=True)
def _run(c, s, i, r, d, v, hw, out_f, out_raw, out_thr, out_exc, out_diag, out_status):
    for n in range(i.shape[0]):
        y1, y2, dg, st = step_kernel(c, s, i[n], r[n], d[n], v[n], hw[n])
        out_f[n, COL1] = y1
        out_f[n, COL2] = y2
        out_raw[n, COL1] = s[RAW1]
        out_raw[n, COL2] = s[RAW2]
        out_thr[n, COL1] = s[THR1]
        out_thr[n, COL2] = s[THR2]
        out_exc[n] = s[EXC]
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
    A non-finite input flags `INPUT_INVALID`; a speed outside the calibration range, or
    one its thresholds are NaN at (no calibration data there), flags `SUSPENDED`; in
    both cases no diagnosis is drawn and the observers are re-initialised from the next
    valid sample.
    """
    y1, y2, dg, st = step_kernel(
        cal.buffer, state.s, current_A, yaw_rate_rad_s, steer_angle_rad, speed_m_s, handwheel_angle_rad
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
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        np.zeros(n),
        np.empty(n, np.int64),
        np.empty(n, np.int64),
    )
    _run(
        cal.buffer,
        state.s,
        *arrs,
        trace.rho_f_rad,
        trace.rho_raw_rad,
        trace.threshold_rad,
        trace.excitation_rad,
        trace.diagnosis,
        trace.status,
    )
    return trace


# The kernels above compile in the layout's constants and the enums: their cached code is
# stale when any file of this package changes, not only this one.
flush_stale(globals(), Path(__file__).parent.glob("*.py"))
