"""The core in batch form: `run` steps the same kernel over whole input sequences
(replay of a simulated run, campaigns), so batch and step give the same bits."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from firmware_model.calibration import Calibration
from firmware_model.core import State, step_kernel
from firmware_model.drift import slow_level
from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import (
    ALLOW_B,
    COL1,
    COL2,
    EXC,
    FILT3,
    FILTB,
    RAW1,
    RAW2,
    S_SLOW,
    SC_ALLOWB,
    SC_RHO3,
    SC_RHOB,
    SC_THR3,
    SC_THRB,
    SL_B,
    SLC_CMD,
    SLC_FLAG,
    THR1,
    THR2,
    THR3,
    THRB,
)

ABS_B = 3  # rho_b's column of Trace.structured_abs (and of a replay's residuals)


def less_allowance(rho_abs: np.ndarray, allowance_b: np.ndarray, margin: float) -> np.ndarray:
    """|residuals| (columns rho1, rho2, rho3, rho_b) less rho_b's model-error allowance over
    `margin`, floored at 0: the samples the scheduled line thr0 + g E is fitted above. The
    fit multiplies that line by the margin, so the whole threshold, margin (thr0 + g E) +
    allowance, stands the margin above every sample, as it does without an allowance."""
    out = rho_abs.copy()
    out[:, ABS_B] = np.maximum(out[:, ABS_B] - allowance_b / margin, 0.0)
    return out


@njit(cache=True, nogil=True)
def _run(
    c, s, i, r, d, v, hw, tq, out_f, out_raw, out_thr, out_exc, out_diag, out_status, out_struct, out_slow
):
    for n in range(i.shape[0]):
        y1, y2, dg, st = step_kernel(c, s, i[n], r[n], d[n], v[n], hw[n], tq[n])
        out_f[n, COL1] = y1
        out_f[n, COL2] = y2
        out_raw[n, COL1] = s[RAW1]
        out_raw[n, COL2] = s[RAW2]
        out_thr[n, COL1] = s[THR1]
        out_thr[n, COL2] = s[THR2]
        out_struct[n, SC_RHO3] = s[FILT3]
        out_struct[n, SC_RHOB] = s[FILTB]
        out_struct[n, SC_THR3] = s[THR3]
        out_struct[n, SC_THRB] = s[THRB]
        out_struct[n, SC_ALLOWB] = s[ALLOW_B]
        out_exc[n] = s[EXC]
        for q in range(SLC_CMD):
            out_slow[n, q] = s[SL_B + q]
        out_slow[n, SLC_CMD] = slow_level(c, s, hw[n])
        out_slow[n, SLC_FLAG] = s[S_SLOW]
        out_diag[n] = dg
        out_status[n] = st


@dataclass(frozen=True, slots=True)
class Trace:
    """Per-step outputs of `run`: residuals and thresholds (rad), diagnosis, status."""

    rho_f_rad: np.ndarray  # (n, 2)
    rho_raw_rad: np.ndarray  # (n, 2)
    threshold_rad: np.ndarray  # (n, 2) thresholds in force
    excitation_rad: np.ndarray  # (n,) steering activity E that scaled them
    diagnosis: np.ndarray  # (n,) int64, Diagnosis values
    status: np.ndarray  # (n,) int64, Status values
    # (n, 5) the structured residuals, filtered, and their thresholds (columns SC_*):
    # rho3' (rad), the bicycle's rho_b' (rad/s), thr3 (rad), thr_b (rad/s) and thr_b's
    # model-error allowance (rad/s, firmware_model.blocks.model_activity)
    structured: np.ndarray
    # (n, 5) the slow channel (columns SLC_*, firmware_model.drift): the offsets' estimates
    # of rho_b (rad/s), rho3, rho1 (rad), the command's slow level its thresholds used
    # (rad), the slow flag
    slow: np.ndarray

    def structured_abs(self) -> np.ndarray:
        """(n, 4) |rho1'|, |rho2'|, |rho3'| (rad) and |rho_b'| (rad/s): every residual a
        threshold is set on, in the order of the threshold tables."""
        f = self.structured
        return np.abs(np.column_stack([self.rho_f_rad, f[:, SC_RHO3], f[:, SC_RHOB]]))

    def uncovered_abs(self, margin: float) -> np.ndarray:
        """`structured_abs` less what the thresholds cover apart from their scheduled line
        thr0 + g E (rho_b's model-error allowance, over the fit's `margin`), floored at 0:
        the samples that line is fitted above."""
        return less_allowance(self.structured_abs(), self.structured[:, SC_ALLOWB], margin)


def run(
    cal: Calibration,
    state: State,
    current_A: np.ndarray,
    yaw_rate_rad_s: np.ndarray,
    steer_angle_rad: np.ndarray,
    speed_m_s: np.ndarray,
    handwheel_angle_rad: np.ndarray | None = None,
    driver_torque_N_m: np.ndarray | None = None,
) -> Trace:
    """Run `step` over whole input sequences with the same kernel (batch form); the
    handwheel angle and the driver's torque, when not given, are unknown (NaN)."""
    n = np.shape(current_A)[0]
    unknown = np.full(n, math.nan)
    given = (current_A, yaw_rate_rad_s, steer_angle_rad, speed_m_s, handwheel_angle_rad, driver_torque_N_m)
    arrs = [np.ascontiguousarray(unknown if a is None else a, dtype=np.float64) for a in given]
    if any(a.shape != (n,) for a in arrs):
        raise ValueError("inputs must be one-dimensional and of equal length")
    trace = Trace(
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        np.zeros((n, 2)),
        np.zeros(n),
        np.empty(n, np.int64),
        np.empty(n, np.int64),
        np.zeros((n, 5)),
        np.zeros((n, 5)),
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
        trace.structured,
        trace.slow,
    )
    return trace


flush_stale(globals(), Path(__file__).parent.glob("*.py"))
