"""The diagnostic core as ECU firmware holds it (Gadda, Yih & Gerdes, AVEC'04).

Calibration constants in, one fixed step out; no I/O and no allocation per step.
Per step, at sample k with measured motor current i, yaw rate r, steer angle delta
and speed V:

1. interpolate the speed-scheduled calibration between the two rows around V on a
   logarithmic grid (A(V) of eq. (4) depends on 1/V and 1/V^2);
2. form the residuals of the two observers of eq. (5),
   rho_j[k] = delta_hat_j[k|k-1] - delta[k]  (rad), and, beyond the paper, two
   structured ones: rho3 = delta_hat_1 - delta_hat_3 (a third observer; no measured
   steer angle in it) and rho_b = r_hat_b - r (rad/s; the bicycle model of eq. (1)-(2)
   on the measured steer angle, no current in it);
3. advance each observer by its zero-order-hold discretisation,
   x_hat[k+1] = Phi x_hat[k] + Gamma_i i[k] + Gamma_r r[k], and the bicycle model,
   x_b[k+1] = Phi_b x_b[k] + Gamma_d delta[k];
4. filter each residual with the bilinear discretisation of eq. (6),
   H(s) = s^2 / (s^2 + 20 s + 100);
5. compare |rho_j'| with thresholds and isolate (section 2.2). The thresholds are
   scheduled by speed and, beyond the paper, may grow with the driver's steering
   activity: thr_j = thr0_j(V) + g_j(V) E, where E is a decaying peak of
   |H(s) delta_cmd|, the driver's road-wheel command (handwheel / r_s) through the
   same filter. Model error (tyre saturation, friction) is driven by that command,
   while the command does not react to a fault in the sensors or the motor; with
   g_j = 0 this is the paper's fixed threshold. The bicycle residual's threshold also
   grows by a share of the yaw activity the bicycle itself predicts from the measured
   angle (`blocks.model_activity`): its model error scales with what it predicts.
   Decisions (`firmware_model.isolation`): the paper's rule on rho1, rho2, or the
   signature rule on rho_b, rho3, rho1, which names a component only when its signature
   fits by a margin (else FAULT_UNISOLATED), on |rho'| / thr or the larger of it and a
   CUSUM (`firmware_model.cusum`). The first crossing opens an isolation window; the
   decision is latched until `reset`, because the high-pass filter returns the residuals
   to zero while the fault persists.
6. beside them, where the calibration has one, the slow channel (`firmware_model.drift`):
   forgetting estimates of the raw structured residuals' offsets, for drifts the
   high-pass filter hides, in the same signature test with a window of seconds.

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

from firmware_model.blocks import (
    bicycle,
    biquad,
    biquad_start,
    command_start,
    excitation,
    grid,
    model_activity,
    observer,
    threshold,
)
from firmware_model.calibration import Calibration
from firmware_model.cusum import cusum, cusum_clear
from firmware_model.drift import slow_clear, slow_rule, slow_track
from firmware_model.enums import Diagnosis, Status
from firmware_model.isolation import paper_rule, signature_rule
from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import (
    ALLOW_B,
    BETA,
    C_BIKE,
    C_CAP,
    C_CUSUM,
    C_DRIVER,
    C_JUMP,
    C_OBS,
    C_RIDE,
    C_RULE,
    C_SETTLE,
    C_SLOW,
    C_THR,
    C_TWIST,
    C_VMAX,
    C_VMIN,
    C_WARMUP,
    CU_1,
    CU_3,
    CU_B,
    DELTA,
    DELTA_DOT,
    EXC,
    FILT1,
    FILT2,
    FILT3,
    FILTB,
    ISO_SIGNATURE,
    N_BROW,
    N_ROW,
    N_S,
    PRED_B,
    RAW1,
    RAW2,
    RAW3,
    RAWB,
    S_D1,
    S_D_HOLD,
    S_DIAG,
    S_EXC_STANDIN,
    S_GAP,
    S_GAP_RUN,
    S_I_HOLD,
    S_NEED_INIT,
    S_PENDING,
    S_R_HOLD,
    S_SLOW,
    S_STATUS,
    S_STEPS,
    S_V_HOLD,
    S_WARM,
    T_GAIN1,
    T_GAIN2,
    T_GAIN3,
    T_GAINB,
    T_THR1,
    T_THR2,
    T_THR3,
    T_THRB,
    THR1,
    THR2,
    THR3,
    THRB,
    W1,
    W2,
    W3,
    W4,
    W5,
    W6,
    X1,
    X2,
    X3,
    XB,
    R,
)  # fmt: skip
from firmware_model.ride import restore_missed, ride_through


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
    def slow(self) -> bool:
        """The diagnosis was drawn by the slow channel (firmware_model.drift)."""
        return self.s[S_SLOW] != 0.0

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
def _not_running(s, status):
    """No diagnosis this step (status, an int Status value): re-initialise on the next."""
    s[S_STATUS] = status
    s[S_NEED_INIT] = 1.0
    for q in (FILT1, FILT2, FILT3, FILTB, RAW1, RAW2, RAW3, RAWB):
        s[q] = 0.0
    return 0.0, 0.0, int(s[S_DIAG]), status


@njit(cache=True, nogil=True)
def _advance(c, s, n, k0, w, i, r, d):
    """Advance observers 1-3 (eq. (5)) on current i and yaw rate r, and the bicycle model
    on steer angle d, at the speed row k0 + w."""
    obs = C_OBS + k0 * N_ROW
    observer(c, obs, w, s, X1, i, r)
    observer(c, obs + n * N_ROW, w, s, X2, i, r)
    observer(c, obs + 2 * n * N_ROW, w, s, X3, i, r)
    bicycle(c, int(c[C_BIKE]) + k0 * N_BROW, w, s, XB, d)


@njit(cache=True, nogil=True)
def step_kernel(
    c: np.ndarray, s: np.ndarray, i: float, r: float, d: float, v: float, hw: float, tq: float
) -> tuple[float, float, int, int]:
    """One fixed step of the core: the entry point for compiled callers (the monitor
    engine, `sbw_can.diag.engine`, calls it from its own kernel); Python calls `step`.

    c: `Calibration.buffer`; s: `State.s`, advanced in place. Inputs: current i (A),
    yaw rate r (rad/s), steer angle d (rad), speed v (m/s), handwheel angle hw (rad,
    NaN when unknown), the driver's column torque tq (N m; read only by a calibration with
    a second input, there a required one). Returns (rho1', rho2', diagnosis, status): the filtered
    residuals in rad (float) and the Diagnosis and Status values (int). Raw residuals,
    thresholds and excitation of the step stay in s (RAW1, THR1, EXC, ...).
    """
    s[S_STEPS] += 1.0
    if c[C_DRIVER] != 0.0:
        # u = [i, tq] through B's two parallel columns: one effort, i + kappa tq (eq. (3));
        # without a second input the current is taken as it is, bit for bit. An angle read
        # above the torsion bar is the road wheels' plus the bar's twist, tq / (k_tb r_c).
        i = i + c[C_DRIVER] * tq
        d = d - c[C_TWIST] * tq
    # IntEnum members compile to int64 constants; .value keeps the returned types
    # (float, float, int, int) that compiled callers unpack (int() of a member does not compile).
    if not (math.isfinite(i) and math.isfinite(r) and math.isfinite(d) and math.isfinite(v)):
        if s[S_NEED_INIT] == 0.0 and s[S_GAP] < c[C_RIDE]:
            s[S_GAP] += 1.0
            return ride_through(c, s, hw)
        return _not_running(s, Status.INPUT_INVALID.value)
    if not (v >= c[C_VMIN] and v <= c[C_VMAX]):
        return _not_running(s, Status.SUSPENDED.value)
    n, k0, w, k = grid(c, v)
    if not math.isfinite(c[int(c[C_THR]) + k]):  # a speed the calibration had no data for
        return _not_running(s, Status.SUSPENDED.value)
    if s[S_GAP] > 0.0:
        if s[S_STATUS] == Status.INPUT_INVALID.value:
            restore_missed(c, s, i, r, d)  # the lost sample's share of the prediction
        if s[S_STATUS] == Status.INPUT_INVALID.value and s[S_WARM] < c[C_SETTLE]:
            # back from a gap: what the restore cannot know (samples a stalled bus left
            # stale) is a transient of the residuals, not a fault; decisions wait (INIT)
            s[S_WARM] = c[C_SETTLE]
        s[S_GAP] -= 1.0  # a valid step pays back one step of the ride-through budget
    s[S_I_HOLD] = i
    s[S_R_HOLD] = r
    s[S_V_HOLD] = v
    s[S_D_HOLD] = d
    if s[S_NEED_INIT] != 0.0:
        # Start the observers and the bicycle model on the measured yaw rate and steer
        # angle, with zero sideslip and steer rate; the warm-up hides their convergence.
        for o in (X1, X2, X3):
            s[o + BETA] = 0.0
            s[o + R] = r
            s[o + DELTA] = d
            s[o + DELTA_DOT] = 0.0
        s[XB] = 0.0
        s[XB + 1] = r
        s[RAW1] = 0.0  # residuals start at zero: no step between them
        s[S_D1] = 0.0
        for q in range(W1, W3):  # the residual filters' states (the command's is set below)
            s[q] = 0.0
        for q in range(W4, W5 + 2):
            s[q] = 0.0
        biquad_start(c, s, W6, r)  # the bicycle starts on r: no burst of predicted activity
        s[PRED_B] = 0.0
        if math.isfinite(hw):
            command_start(c, s, hw)
        else:
            s[EXC] = c[C_CAP]
            s[S_EXC_STANDIN] = 1.0
        cusum_clear(s, True)
        slow_clear(s)
        s[S_NEED_INIT] = 0.0
        s[S_GAP] = 0.0
        s[S_GAP_RUN] = 0.0
        s[S_WARM] = c[C_WARMUP]
        s[S_PENDING] = 0.0

    # residuals of the prediction x_hat[k|k-1] against the measurement of step k
    rho1 = s[X1 + DELTA] - d
    rho2 = s[X2 + DELTA] - d
    rho3 = s[X1 + DELTA] - s[X3 + DELTA]  # no measured steer angle in it
    rho_b = s[XB + 1] - r  # rad/s; no current in it
    # second difference of the raw rho1: a step of the measured angle shows in it at once
    # (observer 1 barely reacts to the yaw rate, so its prediction is smooth); across a
    # gap ridden through (previous step INPUT_INVALID) the spacing is not one step: none
    d1 = rho1 - s[RAW1]
    jump = abs(d1 - s[S_D1]) >= c[C_JUMP] and s[S_STATUS] != Status.INPUT_INVALID.value
    s[S_D1] = d1
    allow_b = model_activity(c, s, s[XB + 1])  # on the prediction rho_b is formed from
    _advance(c, s, n, k0, w, i, r, d)
    y1 = biquad(c, s, W1, rho1)
    y2 = biquad(c, s, W2, rho2)
    y3 = biquad(c, s, W4, rho3)
    yb = biquad(c, s, W5, rho_b)
    e = excitation(c, s, hw)
    t = int(c[C_THR]) + k
    t1 = threshold(c, t, n, T_THR1, T_GAIN1, e)
    t2 = threshold(c, t, n, T_THR2, T_GAIN2, e)
    s[THR1] = t1
    s[THR2] = t2
    s[THR3] = threshold(c, t, n, T_THR3, T_GAIN3, e)
    s[THRB] = threshold(c, t, n, T_THRB, T_GAINB, e) + allow_b
    s[ALLOW_B] = allow_b
    s[RAW1] = rho1
    s[RAW2] = rho2
    s[RAW3] = rho3
    s[RAWB] = rho_b
    s[FILT1] = y1
    s[FILT2] = y2
    s[FILT3] = y3
    s[FILTB] = yb
    # the signature rule's normalised residuals; with change detection on, each is the
    # larger of |rho'| / thr and its CUSUM statistic g / h (firmware_model.cusum)
    zb, z3, z1 = yb / s[THRB], y3 / s[THR3], y1 / t1
    gb = g3 = g1 = 0.0
    if c[C_CUSUM] != 0.0:
        gb, g3, g1 = cusum(c, s, CU_B, zb), cusum(c, s, CU_3, z3), cusum(c, s, CU_1, z1)

    if s[S_WARM] > 0.0:
        s[S_WARM] -= 1.0
        s[S_STATUS] = Status.INIT.value
        cusum_clear(s, False)  # the observers' transient is no change to accumulate
        return y1, y2, int(s[S_DIAG]), Status.INIT.value
    s[S_STATUS] = Status.ACTIVE.value
    if c[C_SLOW] != 0.0:  # the offsets' estimates go on after a diagnosis: they size it
        slow_track(c, s, rho_b, rho3, rho1, hw)
    if s[S_DIAG] != Diagnosis.NONE.value:
        return y1, y2, int(s[S_DIAG]), Status.ACTIVE.value
    if c[C_RULE] == ISO_SIGNATURE:
        signature_rule(c, s, max(abs(zb), gb), max(abs(z3), g3), max(abs(z1), g1), jump)
        if c[C_SLOW] != 0.0 and s[S_DIAG] == Diagnosis.NONE.value:
            slow_rule(c, s, k, n, hw)
    else:
        paper_rule(c, s, abs(y1) > t1, abs(y2) > t2)
    return y1, y2, int(s[S_DIAG]), Status.ACTIVE.value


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
    driver_torque_N_m: float = math.nan,
) -> tuple[float, float, Diagnosis, Status]:
    """Advance the core by one step T_s; returns (rho1', rho2' in rad, diagnosis, status).

    rho1', rho2' are the residuals of eq. (5)-(6) after the high-pass filter H(s).
    `handwheel_angle_rad` (the driver's command) scales adaptive thresholds; when it
    is unknown (NaN) the calibration's worst-case excitation is assumed.
    `driver_torque_N_m`, the second known input of a calibration designed with one (EPS),
    is ignored by one without. A non-finite input flags `INPUT_INVALID`; a speed outside
    the calibration range, or one its thresholds are NaN at (no calibration data there), flags `SUSPENDED`; in
    both cases no diagnosis is drawn and the observers are re-initialised from the next
    valid sample.
    """
    y1, y2, dg, st = step_kernel(
        cal.buffer, state.s, current_A, yaw_rate_rad_s, steer_angle_rad, speed_m_s, handwheel_angle_rad,
        driver_torque_N_m,
    )  # fmt: skip
    return y1, y2, _DIAGNOSES[dg], _STATUSES[st]


# The kernels above compile in the layout's constants and the enums: their cached code is
# stale when any file of this package changes, not only this one.
flush_stale(globals(), Path(__file__).parent.glob("*.py"))
