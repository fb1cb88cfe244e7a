"""Slow faults: offsets that grow over seconds to minutes (compiled, no allocation).

The high-pass filter of eq. (6) takes a ramp's residual to zero within ~0.3 s, so a
drifting sensor passes the thresholds unseen. The raw structured residuals keep it: a
steer-angle offset b enters the raw rho1 as -b exactly (no observer takes the measured
angle) and the bicycle's rho_b through its yaw gain; a yaw-rate offset enters rho_b as
-b exactly and rho3 through the observers' yaw gains; an actuator fault enters rho3 and
rho1 and never rho_b. The signatures of `firmware_model.isolation` hold for the offsets.

Per structured residual a recursive least-squares estimate of its offset, regressor 1,
forgetting factor lambda: theta[k] = theta[k-1] + (1 - lambda) (rho[k] - theta[k-1]),
started at its steady-state gain from theta = 0 (a prior of no offset weighted as the
window 1 / (1 - lambda)), i.e. an exponentially weighted mean. The driver's road-wheel
command gets the same estimate: the raw residuals' model error under parameter mismatch
grows with steady cornering, not with the weaving the fast thresholds' E measures.

Decision: |theta_j| over its slow threshold thr0_j(V) + g_j(V) |command's estimate|,
fitted as the fast thresholds are on fault-free runs (`sbw_can.sim.campaign.fit_slow`;
`sbw-can calibrate` on a vehicle's logs), in the signature rule's test with a window of
seconds (a drift grows into its second residual). A name drawn so is flagged `slow`
(S_SLOW) with the same Diagnosis values.
"""

from __future__ import annotations

import math
from pathlib import Path

from numba import njit

from firmware_model.blocks import threshold
from firmware_model.enums import Diagnosis
from firmware_model.isolation import window_update, window_verdict
from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import (  # fmt: skip
    C_INV_RS,
    C_MARGIN,
    C_SL_ALPHA,
    C_SL_CAP,
    C_SL_THR,
    C_SL_WIN,
    S_DIAG,
    S_SL,
    S_SL_PENDING,
    S_SL_WAITED,
    S_SLOW,
    SL_1,
    SL_3,
    SL_B,
    SL_CMD,
    SL_GAIN_1,
    SL_GAIN_3,
    SL_GAIN_B,
    SL_THR_1,
    SL_THR_3,
    SL_THR_B,
    SPK_B,
)


@njit(cache=True, nogil=True)
def slow_clear(s):
    """Forget every slow estimate and close the slow window (a re-initialisation)."""
    for q in range(S_SL, S_SLOW):
        s[q] = 0.0


@njit(cache=True, nogil=True)
def slow_track(c, s, rho_b, rho3, rho1, hw):
    """Advance the offsets' estimates by this step's raw residuals and the command (hw,
    the handwheel angle in rad, NaN when unknown: its estimate holds)."""
    a = c[C_SL_ALPHA]
    s[SL_B] += a * (rho_b - s[SL_B])
    s[SL_3] += a * (rho3 - s[SL_3])
    s[SL_1] += a * (rho1 - s[SL_1])
    if math.isfinite(hw):
        s[SL_CMD] += a * (hw * c[C_INV_RS] - s[SL_CMD])


@njit(cache=True, nogil=True)
def slow_level(c, s, hw):
    """The command's slow level the slow thresholds scale with (rad): its estimate's size,
    or the calibration's cap while the handwheel angle (hw) is unknown."""
    return abs(s[SL_CMD]) if math.isfinite(hw) else c[C_SL_CAP]


@njit(cache=True, nogil=True)
def slow_rule(c, s, k, n, hw):
    """The slow decision at grid row k (n rows): the signature test on the normalised
    offsets; a component named writes S_DIAG and raises S_SLOW."""
    e = slow_level(c, s, hw)
    t = int(c[C_SL_THR]) + k
    zb = abs(s[SL_B]) / threshold(c, t, n, SL_THR_B, SL_GAIN_B, e)
    z3 = abs(s[SL_3]) / threshold(c, t, n, SL_THR_3, SL_GAIN_3, e)
    z1 = abs(s[SL_1]) / threshold(c, t, n, SL_THR_1, SL_GAIN_1, e)
    if not window_update(s, S_SL_PENDING, S_SL_WAITED, SPK_B, zb, z3, z1):
        return
    s[S_DIAG] = window_verdict(s, S_SL_WAITED, SPK_B, c[C_MARGIN], c[C_SL_WIN])
    if s[S_DIAG] != Diagnosis.NONE.value:
        s[S_SLOW] = 1.0


flush_stale(globals(), Path(__file__).parent.glob("*.py"))
