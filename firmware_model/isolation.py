"""Isolation: which component a crossing of the residuals names (compiled, no allocation).

Two rules, chosen by the calibration (`Calibration.isolation`):

- `paper_rule`, section 2.2 of the paper on rho1 and rho2: both cross -> steer-angle
  sensor, only rho2 -> yaw-rate sensor, only rho1 -> motor or current sensor, decided
  once the isolation window after the first crossing closes.
- `signature_rule`, on three structured residuals, each blind to one component by the
  model's structure (docs/method.md, "Isolation that does not guess"):

      residual                           steer-angle  yaw-rate  motor/current
      rho_b  bicycle model on delta       1            1         0
      rho3   delta_hat1 - delta_hat3      0            1         1
      rho1   observer 1 (current-driven)  1            0         1

  The first crossing of any opens a window; over it the peaks p of |rho| / threshold are
  kept. A component is named once both residuals its fault enters have crossed (p >= 1)
  and the one it cannot enter stays below their smaller peak divided by the margin M;
  with M > 1 at most one component can fit so. When the window closes with none that
  fits, the fault is FAULT_UNISOLATED: detected, component unknown.

  One shortcut, for the step of a steer-angle sensor: the measured angle enters the raw
  rho1 at once, so its second difference jumps by the step in the step the window opens,
  while rho3 stays a margin below rho1. An actuator fault moves the measured angle only
  through the steering's inertia: its second difference by at most T^2 tau_max / J_w
  (0.41 deg at 5 ms for the whole 60 A), the floor of the jump threshold
  (`sbw_can.sim.design`); observer 1 leans on the current, not on the yaw rate, so its
  prediction is as smooth. Without the shortcut the name waits for the bicycle's yaw
  residual, which the yaw dynamics build in 15-40 ms.
"""

from __future__ import annotations

from pathlib import Path

from numba import njit

from firmware_model.enums import Diagnosis
from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import (  # fmt: skip
    C_MARGIN,
    C_SIGWIN,
    C_WINDOW,
    PK_B,
    S_DIAG,
    S_PENDING,
    S_SEEN1,
    S_SEEN2,
    S_WAITED,
)


@njit(cache=True, nogil=True)
def paper_rule(c, s, c1, c2):
    """The paper's decision on the crossings c1 (|rho1'| > thr1) and c2 of this step."""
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


@njit(cache=True, nogil=True)
def fits(zero, one_a, one_b, margin):
    """Both residuals the fault enters crossed, the one it cannot enter a margin below them."""
    lo = min(one_a, one_b)
    return lo >= 1.0 and zero * margin <= lo


@njit(cache=True, nogil=True)
def window_update(s, pending, waited, peaks, zb, z3, z1):
    """Open an isolation window at the first crossing of zb, z3 or z1 (|rho| / threshold of
    rho_b, rho3, rho1), or advance the open one: steps waited in s[waited], peaks in
    s[peaks:peaks + 3] (order b, 3, 1). False while no window is open."""
    if s[pending] == 0.0:
        if not (zb > 1.0 or z3 > 1.0 or z1 > 1.0):
            return False
        s[pending] = 1.0
        s[waited] = 0.0
        s[peaks], s[peaks + 1], s[peaks + 2] = zb, z3, z1
    else:
        s[waited] += 1.0
        s[peaks] = max(s[peaks], zb)
        s[peaks + 1] = max(s[peaks + 1], z3)
        s[peaks + 2] = max(s[peaks + 2], z1)
    return True


@njit(cache=True, nogil=True)
def window_verdict(s, waited, peaks, margin, window):
    """The Diagnosis value of an open window: the component whose signature fits its
    peaks, FAULT_UNISOLATED once `window` steps passed without one, else NONE."""
    pb, p3, p1 = s[peaks], s[peaks + 1], s[peaks + 2]
    if fits(p3, pb, p1, margin):
        return Diagnosis.STEER_ANGLE_SENSOR.value
    if fits(p1, pb, p3, margin):
        return Diagnosis.YAW_RATE_SENSOR.value
    if fits(pb, p3, p1, margin):
        return Diagnosis.MOTOR_OR_CURRENT_SENSOR.value
    if s[waited] >= window:
        return Diagnosis.FAULT_UNISOLATED.value
    return Diagnosis.NONE.value


@njit(cache=True, nogil=True)
def signature_rule(c, s, zb, z3, z1, jump):
    """The signature decision on this step's normalised residuals |rho| / threshold of the
    bicycle residual (zb), rho3 (z3) and rho1 (z1); `jump`: the raw rho1's second difference
    reached the calibration's C_JUMP this step."""
    opening = s[S_PENDING] == 0.0
    if not window_update(s, S_PENDING, S_WAITED, PK_B, zb, z3, z1):
        return
    if opening and jump and z1 >= 1.0 and z3 * c[C_MARGIN] <= z1:  # the step of a steer-angle sensor
        s[S_DIAG] = Diagnosis.STEER_ANGLE_SENSOR.value
        return
    s[S_DIAG] = window_verdict(s, S_WAITED, PK_B, c[C_MARGIN], c[C_SIGWIN])


flush_stale(globals(), Path(__file__).parent.glob("*.py"))
