"""Riding through a gap: the core's answer to an invalid step within its budget (compiled,
no allocation; firmware_model.core calls these).

- `ride_through`, the invalid step itself: each observer predicts open loop, on the last
  valid current and its own yaw-rate estimate in place of the measurement (so the
  innovation L (r_hat - r) of eq. (5) is zero), the bicycle model on the last valid steer
  angle, all at the last valid speed; each residual filter runs on, on its last residual
  held. No decision: a gap costs no warm-up, and a fault that starts in it shows once the
  inputs return.
- `restore_missed`, the first valid step after the gap: the gap cost each observer its
  corrections by the measured yaw rate and current, and the bicycle model its steer
  angles. The models are linear, so the lost samples' share of the prediction is each
  one's Gamma_r (r_g - r_used) + Gamma_i (i_g - i_hold) (Gamma_d (d_g - d_hold) for the
  bicycle), propagated by the model's own step through the rest of the gap. With the lost
  samples estimated on the line between the two valid neighbours (the inputs are smooth
  beside the step), it is added to the prediction before the step's residuals are
  formed. Without it the missed corrections' transient is read by the residuals: rho2 and
  rho3 reached their thresholds on a 10 ms profile with one lost yaw frame every 0.5 s,
  and 4-step gaps drew false diagnoses (docs/isolation.md, docs/coverage.md).
"""

from __future__ import annotations

from pathlib import Path

from numba import njit

from firmware_model.blocks import bicycle, biquad, excitation, grid, model_activity, observer
from firmware_model.enums import Status
from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import (  # fmt: skip
    C_BIKE,
    C_OBS,
    FILT1,
    FILT2,
    FILT3,
    FILTB,
    N_BROW,
    N_OBS,
    N_ROW,
    N_STATE,
    RAW1,
    RAW2,
    RAW3,
    RAWB,
    RIDE_MAX,
    S_D_HOLD,
    S_DIAG,
    S_GAP_RUN,
    S_I_HOLD,
    S_R_HOLD,
    S_R_USED,
    S_SCRATCH,
    S_STATUS,
    S_V_HOLD,
    W1,
    W2,
    W4,
    W5,
    X1,
    X2,
    X3,
    XB,
    R,
)

_OBSERVERS = (X1, X2, X3)


@njit(cache=True, nogil=True)
def ride_through(c, s, hw):
    """The invalid step within the budget (see the module): returns the step's outputs
    (rho1' 0, rho2' 0, the latched diagnosis, INPUT_INVALID)."""
    n, k0, w, _ = grid(c, s[S_V_HOLD])
    obs = C_OBS + k0 * N_ROW
    i_hold = s[S_I_HOLD]
    m = int(s[S_GAP_RUN])  # the gap's steps before this one
    for j in range(N_OBS):
        o = _OBSERVERS[j]
        if m < RIDE_MAX:  # the stand-in for the yaw rate, kept for restore_missed
            s[S_R_USED + m * N_OBS + j] = s[o + R]
        observer(c, obs + j * n * N_ROW, w, s, o, i_hold, s[o + R])
    model_activity(c, s, s[XB + 1])
    bicycle(c, int(c[C_BIKE]) + k0 * N_BROW, w, s, XB, s[S_D_HOLD])
    biquad(c, s, W1, s[RAW1])
    biquad(c, s, W2, s[RAW2])
    biquad(c, s, W4, s[RAW3])
    biquad(c, s, W5, s[RAWB])
    excitation(c, s, hw)
    s[S_GAP_RUN] += 1.0
    s[S_STATUS] = Status.INPUT_INVALID.value
    for q in (FILT1, FILT2, FILT3, FILTB):
        s[q] = 0.0
    return 0.0, 0.0, int(s[S_DIAG]), Status.INPUT_INVALID.value


@njit(cache=True, nogil=True)
def restore_missed(c, s, i, r, d):
    """The first valid step after a gap ridden through, before its residuals: add what the
    lost samples, interpolated linearly between the last valid sample and this one, would
    have added to each prediction (see the module), each propagated by the models' own
    step through the rest of the gap; nothing after a gap longer than RIDE_MAX."""
    m = int(s[S_GAP_RUN])
    s[S_GAP_RUN] = 0.0
    if m < 1 or m > RIDE_MAX:
        return
    n, k0, w, _ = grid(c, s[S_V_HOLD])  # the row the gap's steps were predicted at
    for j in range(N_OBS):
        row = C_OBS + k0 * N_ROW + j * n * N_ROW
        for q in range(N_STATE):
            s[S_SCRATCH + q] = 0.0
        for g in range(m):  # e <- Phi e + Gamma_i di_g + Gamma_r dr_g: the linear step itself
            a = (g + 1.0) / (m + 1.0)  # the lost sample's place between its neighbours
            di = a * (i - s[S_I_HOLD])
            dr = s[S_R_HOLD] + a * (r - s[S_R_HOLD]) - s[S_R_USED + g * N_OBS + j]
            observer(c, row, w, s, S_SCRATCH, di, dr)
        o = _OBSERVERS[j]
        for q in range(N_STATE):
            s[o + q] += s[S_SCRATCH + q]
    brow = int(c[C_BIKE]) + k0 * N_BROW
    s[S_SCRATCH] = 0.0
    s[S_SCRATCH + 1] = 0.0
    for g in range(m):
        bicycle(c, brow, w, s, S_SCRATCH, (g + 1.0) / (m + 1.0) * (d - s[S_D_HOLD]))
    s[XB] += s[S_SCRATCH]
    s[XB + 1] += s[S_SCRATCH + 1]


flush_stale(globals(), Path(__file__).parent.glob("*.py"))
