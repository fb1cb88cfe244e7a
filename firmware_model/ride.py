"""Riding through a gap: the core's answer to an invalid step within its budget (compiled,
no allocation; firmware_model.core calls these).

- `ride_through`, the invalid step itself: each observer predicts open loop, on the last
  valid current and its own yaw-rate estimate in place of the measurement (so the
  innovation L (r_hat - r) of eq. (5) is zero), the bicycle model on the last valid steer
  angle, all at the last valid speed; each residual filter runs on, on its last residual
  held. No decision: a gap costs no warm-up, and a fault that starts in it shows once the
  inputs return.
- `restore_missed`, the first valid step after a one-step gap: the gap cost each observer
  one correction by the measured yaw rate and current, and the bicycle model one steer
  angle. The models are linear, so the lost sample's share of the prediction is
  Gamma_r (r_g - r_used) + Gamma_i (i_g - i_hold), and Gamma_d (d_g - d_hold) for the
  bicycle. With the lost sample estimated as the mean of its two neighbours (the inputs
  are smooth beside the step), it is added to the prediction before the step's residuals
  are formed. Without it the transient of the missed correction is read by the residuals
  for 2-4 steps (rho2 and rho3 reached their thresholds on a 10 ms profile with one lost
  yaw frame every 0.5 s; docs/isolation.md).
"""

from __future__ import annotations

from pathlib import Path

from numba import njit

from firmware_model.blocks import bicycle, biquad, excitation, grid, observer
from firmware_model.enums import Status
from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import (  # fmt: skip
    C_BIKE,
    C_OBS,
    FILT1,
    FILT2,
    FILT3,
    FILTB,
    G_I,
    G_R,
    GB_D,
    N_BROW,
    N_OBS,
    N_ROW,
    N_STATE,
    RAW1,
    RAW2,
    RAW3,
    RAWB,
    S_D_HOLD,
    S_DIAG,
    S_GAP_RUN,
    S_I_HOLD,
    S_R_HOLD,
    S_R_USED,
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
    for j in range(N_OBS):
        o = _OBSERVERS[j]
        s[S_R_USED + j] = s[o + R]  # the stand-in for the yaw rate, kept for restore_missed
        observer(c, obs + j * n * N_ROW, w, s, o, i_hold, s[o + R])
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
    """The first valid step after a gap ridden through, before its residuals: after a
    one-step gap, add the lost sample's correction (see the module); after a longer one,
    nothing (the mean of the neighbours no longer stands for the samples lost)."""
    if s[S_GAP_RUN] == 1.0:
        n, k0, w, _ = grid(c, s[S_V_HOLD])  # the row the gap step was predicted at
        di = 0.5 * (i - s[S_I_HOLD])  # the lost current, the neighbours' mean, less the held one
        r_lost = 0.5 * (r + s[S_R_HOLD])
        for j in range(N_OBS):
            row = C_OBS + k0 * N_ROW + j * n * N_ROW
            dr = r_lost - s[S_R_USED + j]
            o = _OBSERVERS[j]
            for q in range(N_STATE):
                gi = c[row + G_I + q] + w * (c[row + G_I + q + N_ROW] - c[row + G_I + q])
                gr = c[row + G_R + q] + w * (c[row + G_R + q + N_ROW] - c[row + G_R + q])
                s[o + q] += gi * di + gr * dr
        brow = int(c[C_BIKE]) + k0 * N_BROW
        dd = 0.5 * (d - s[S_D_HOLD])
        for q in range(2):
            g = c[brow + GB_D + q] + w * (c[brow + GB_D + q + N_BROW] - c[brow + GB_D + q])
            s[XB + q] += g * dd
    s[S_GAP_RUN] = 0.0


flush_stale(globals(), Path(__file__).parent.glob("*.py"))
