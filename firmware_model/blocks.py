"""The core's building blocks: observer rows, the residual filter, the speed grid, the
driver's steering activity E and the thresholds it scales, and the bicycle model's own
activity P that sizes its residual's model-error allowance.

Compiled helpers of `firmware_model.core` over the flat calibration buffer c and state
buffer s (layouts in `firmware_model.layout`); no allocation.
"""

from __future__ import annotations

import math
from pathlib import Path

from numba import njit

from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import (  # fmt: skip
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
    C_SHARE_B,
    EXC,
    G_I,
    G_R,
    GB_D,
    N_BROW,
    N_ROW,
    N_STATE,
    PRED_B,
    S_EXC_STANDIN,
    W3,
    W6,
)


@njit(cache=True, nogil=True)
def observer(c, row, w, s, o, i, r):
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
def bicycle(c, row, w, s, o, d):
    """Advance the bicycle model of eq. (1)-(2) in s[o:o+2] = [beta, r] by one step, driven
    by the steer angle d (rad): x_b[k+1] = Phi_b x_b[k] + Gamma_d d[k] (ZOH), rows
    interpolated in log speed as the observers'. It takes no current, so a motor or
    current-sensor fault cannot reach its yaw-rate residual."""
    x0 = s[o]
    x1 = s[o + 1]
    for q in range(2):
        p = row + 2 * q
        a0 = c[p]
        a1 = c[p + 1]
        g = c[row + GB_D + q]
        acc = (a0 + w * (c[p + N_BROW] - a0)) * x0 + (a1 + w * (c[p + 1 + N_BROW] - a1)) * x1
        s[o + q] = acc + (g + w * (c[row + GB_D + q + N_BROW] - g)) * d


@njit(cache=True, nogil=True)
def biquad(c, s, w, u):
    """One step of H(z) (transposed direct form II) on input u with states s[w], s[w+1]."""
    y = c[C_B0] * u + s[w]
    s[w] = c[C_B1] * u - c[C_A1] * y + s[w + 1]
    s[w + 1] = c[C_B2] * u - c[C_A2] * y
    return y


@njit(cache=True, nogil=True)
def grid(c, v):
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
def biquad_start(c, s, w, u0):
    """H(z)'s states in the steady state for a held input u0: output 0 (H has no DC gain)."""
    s[w] = -c[C_B0] * u0
    s[w + 1] = c[C_B2] * u0


@njit(cache=True, nogil=True)
def command_start(c, s, hw):
    """The command filter in its steady state for command hw (output 0), E = 0: a command
    held at start-up does not read as a burst of steering activity."""
    biquad_start(c, s, W3, hw * c[C_INV_RS])
    s[EXC] = 0.0
    s[S_EXC_STANDIN] = 0.0


@njit(cache=True, nogil=True)
def excitation(c, s, hw):
    """E: the decaying peak of the filtered driver command; unknown -> the cap. The cap
    set at a start without the command stands in for it until its first value, from
    which E is the command's own (as at a start with it)."""
    if math.isfinite(hw) and s[S_EXC_STANDIN] != 0.0:
        command_start(c, s, hw)
    e = c[C_DECAY] * s[EXC]
    if math.isfinite(hw):
        u = abs(biquad(c, s, W3, hw * c[C_INV_RS]))
        if u > e:
            e = u
    elif c[C_CAP] > e:
        e = c[C_CAP]
    s[EXC] = e
    return e


@njit(cache=True, nogil=True)
def model_activity(c, s, r_hat_b):
    """The model-error allowance of thr_b (rad/s): share x P, P the decaying peak (E's
    decay) of |H(s) r_hat_b|, the bicycle model's predicted yaw rate filtered as its
    residual is. The model's error is a share of what it predicts, and it predicts from
    the measured angle: an actuator fault that moves the wheel against the command moves
    P; a yaw-rate sensor fault cannot; a steer-angle sensor fault barely does, since the
    steering controller holds the measured angle on the command while the wheel and the
    yaw rate move (docs/method.md, section 3)."""
    p = c[C_DECAY] * s[PRED_B]
    u = abs(biquad(c, s, W6, r_hat_b))
    s[PRED_B] = u if u > p else p
    return c[C_SHARE_B] * s[PRED_B]


@njit(cache=True, nogil=True)
def threshold(c, t, n, row, gain, e):
    """Threshold in force at grid row t (index into thr[0]): thr0 + g E of the table pair."""
    return c[t + row * n] + c[t + gain * n] * e


flush_stale(globals(), Path(__file__).parent.glob("*.py"))
