"""The calibration of the core: constants made at design time, one flat buffer at run time."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from firmware_model.layout import (
    C_A2,
    C_B0,
    C_BIKE,
    C_CAP,
    C_CU_AR,
    C_CU_K,
    C_CUSUM,
    C_DECAY,
    C_DRIVER,
    C_INV_RS,
    C_INVDLOG,
    C_JUMP,
    C_LOGV0,
    C_MARGIN,
    C_NGRID,
    C_OBS,
    C_RIDE,
    C_RULE,
    C_SETTLE,
    C_SHARE_B,
    C_SIGWIN,
    C_SL_ALPHA,
    C_SL_CAP,
    C_SL_THR,
    C_SL_WIN,
    C_SLOW,
    C_THR,
    C_TWIST,
    C_VMAX,
    C_VMIN,
    C_WARMUP,
    C_WINDOW,
    CU_A1,
    CU_A2,
    CU_INV_H,
    CU_INV_SIGMA,
    ISO_PAPER,
    ISO_SIGNATURE,
    N_BROW,
    N_CU,
    N_CU_C,
    N_ROW,
)  # fmt: skip


def write_constants(
    head: np.ndarray, k: float, ar: tuple[tuple[float, float, float], ...], h: tuple[float, ...]
) -> None:
    """Write the change detection's constants into a calibration header (on when h is
    given): Page's k, and per residual its whitening a1, a2, 1 / sigma_e and 1 / h."""
    head[C_CUSUM], head[C_CU_K] = (1.0 if h else 0.0), k
    for q, ((a1, a2, sigma_e), h_q) in enumerate(zip(ar, h, strict=False)):
        cq = C_CU_AR + q * N_CU_C
        head[cq + CU_A1], head[cq + CU_A2] = a1, a2
        head[cq + CU_INV_SIGMA], head[cq + CU_INV_H] = 1.0 / sigma_e, 1.0 / h_q


_RULES = {"paper": ISO_PAPER, "signature": ISO_SIGNATURE}
# the slow thresholds' block in its rows' order (SL_THR_B, SL_THR_3, SL_THR_1, then gains)
_SLOW_TABLES = (
    "slow_threshold_b_rad_s", "slow_threshold3_rad", "slow_threshold1_rad",
    "slow_gain_b", "slow_gain3", "slow_gain1",
)  # fmt: skip
_TABLES = (
    "threshold1_rad", "threshold2_rad", "threshold_gain1", "threshold_gain2",
    "threshold3_rad", "threshold_gain3", "threshold_b_rad_s", "threshold_gain_b",
)  # fmt: skip


@dataclass(frozen=True)
class Calibration:
    """Calibration constants produced at design time (`sbw_can.sim.design`).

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
    # Invalid steps the core predicts through (inputs held, filters and decisions frozen)
    # before it re-initialises; a leaky bucket, paid back one step per valid step.
    ride_through_steps: int = 0
    settle_steps: int = 0  # after a gap ridden through: decisions held off (status INIT)
    ratio1: float = 1e-4
    ratio2: float = 1e4
    variant: str = ""
    # Structured residuals (firmware_model.isolation): observer 3's rows as obs1's, the
    # bicycle model's rows (Phi_b row major, Gamma_d), thresholds of rho3 (rad) and of the
    # bicycle's yaw residual (rad/s) with their gains, as the paper's pair.
    obs3: tuple[tuple[float, ...], ...] = ()  # empty: observer 2's rows (paper rule only)
    bicycle: tuple[tuple[float, ...], ...] = ()  # empty: zeros (paper rule only)
    threshold3_rad: tuple[float, ...] = ()  # empty: observer 1's thresholds
    threshold_b_rad_s: tuple[float, ...] = ()  # empty: observer 1's, read as rad/s
    threshold_gain3: tuple[float, ...] = ()
    threshold_gain_b: tuple[float, ...] = ()
    isolation: str = "paper"  # "paper" (section 2.2) or "signature"
    isolation_margin: float = 2.0  # signature rule: factor by which a fit beats the rest
    signature_window_steps: int = 12  # signature rule: steps before FAULT_UNISOLATED
    ratio3: float = 1e6
    # The shortcut for a steer-angle sensor's step (rad): a second difference of the raw
    # rho1 beyond what the whole motor torque can give (0: no shortcut).
    jump_rad: float = 0.0
    # Change detection beside the thresholds (firmware_model.cusum, signature rule only):
    # Page's reference k (whitened sigmas), per structured residual (rho_b, rho3, rho1) its
    # AR(2) whitening (a1, a2, sigma_e) and threshold h; off when `cusum_h` is empty.
    cusum_k: float = 1.0
    cusum_ar: tuple[tuple[float, float, float], ...] = ()
    cusum_h: tuple[float, ...] = ()
    # Slow faults (firmware_model.drift, signature rule only; off at slow_alpha 0): the
    # forgetting weight 1 - lambda per step, the slow window (steps), the command level
    # assumed while the handwheel is unknown (rad), and per grid row the slow thresholds
    # thr0 + g |command| of the offsets of rho_b (rad/s), rho3 and rho1 (rad); empty
    # thresholds: the estimates run and decide nothing (a campaign that fits them).
    slow_alpha: float = 0.0
    slow_window_steps: int = 0
    slow_cap_rad: float = 0.0
    slow_threshold_b_rad_s: tuple[float, ...] = ()
    slow_threshold3_rad: tuple[float, ...] = ()
    slow_threshold1_rad: tuple[float, ...] = ()
    slow_gain_b: tuple[float, ...] = ()
    slow_gain3: tuple[float, ...] = ()
    slow_gain1: tuple[float, ...] = ()
    # The bicycle residual's model-error allowance: thr_b grows by this share of the yaw
    # activity the bicycle model predicts (firmware_model.blocks.model_activity); 0: none.
    model_share_b: float = 0.0
    # The driver's column torque as the second known input u = [effort, driver torque]
    # (EPS): B's second column over its first, effort units per N m; 0: one input.
    driver_effort_per_N_m: float = 0.0
    # The torsion bar's twist in the measured angle (rad per N m of the driver's torque,
    # 1 / (k_tb r_c)): subtracted where the angle sensor sits above the bar; 0: none.
    twist_rad_per_N_m: float = 0.0

    def __post_init__(self) -> None:
        n = self.n_grid
        problems = []
        if not (self.T_s_s > 0 and n >= 2 and 0 < self.v_min_m_s < self.v_max_m_s):
            problems.append("need T_s > 0, n_grid >= 2 and 0 < v_min < v_max")
        for name in ("obs1", "obs2"):
            rows = getattr(self, name)
            if len(rows) != n or any(len(row) != N_ROW for row in rows):
                problems.append(f"observer tables: {name} must hold {n} rows of {N_ROW}")
        if self.obs3 and (len(self.obs3) != n or any(len(row) != N_ROW for row in self.obs3)):
            problems.append(f"observer tables: obs3 must hold {n} rows of {N_ROW}")
        if self.bicycle and (len(self.bicycle) != n or any(len(row) != N_BROW for row in self.bicycle)):
            problems.append(f"bicycle table must hold {n} rows of {N_BROW}")
        for name in _TABLES:
            values = getattr(self, name)
            if len(values) != n and not (name not in ("threshold1_rad", "threshold2_rad") and not values):
                problems.append(f"threshold tables: {name} must hold {n} values")
        if self.isolation not in _RULES:
            problems.append(f"isolation must be one of {sorted(_RULES)}, not {self.isolation!r}")
        elif self.isolation == "signature":
            if not (self.obs3 and self.bicycle and self.threshold3_rad and self.threshold_b_rad_s):
                problems.append(
                    "the signature rule needs obs3, bicycle, threshold3_rad and threshold_b_rad_s"
                )
            if not self.isolation_margin > 1.0:
                problems.append("the signature rule's margin must exceed 1 (else two components can fit)")
            if self.signature_window_steps < 1:
                problems.append("the signature rule's window must be >= 1 step")
        if self.cusum_h:
            ar_ok = len(self.cusum_ar) == N_CU and all(len(a) == 3 and a[2] > 0 for a in self.cusum_ar)
            if self.isolation != "signature" or len(self.cusum_h) != N_CU or not ar_ok:
                problems.append(
                    "CUSUM needs the signature rule, and per structured residual an AR(2) whitening "
                    "(a1, a2, sigma_e > 0) and a threshold h"
                )
            elif not (min(self.cusum_h) > 0 and self.cusum_k >= 0 and all(map(math.isfinite, self.cusum_h))):
                problems.append("CUSUM thresholds h must be positive and finite, the reference k >= 0")
        if self.slow_alpha:
            tables = [getattr(self, name) for name in _SLOW_TABLES]
            if self.isolation != "signature" or not 0.0 < self.slow_alpha < 1.0 or self.slow_window_steps < 1:
                problems.append(
                    "slow faults need the signature rule, 0 < slow_alpha < 1 and a window >= 1 step"
                )
            elif any(tables) and not all(len(t) == n for t in tables):
                problems.append(f"slow threshold tables must hold {n} values each (or be empty)")
            elif any(tables) and not all(x > 0 for t in tables[:3] for x in t if not math.isnan(x)):
                problems.append("slow thresholds must be positive")
        if not (math.isfinite(self.model_share_b) and 0.0 <= self.model_share_b < 1.0):
            problems.append("model_share_b must be in [0, 1): a share of the bicycle's prediction")
        if not math.isfinite(self.driver_effort_per_N_m):
            problems.append("driver_effort_per_N_m must be finite (0: no driver torque input)")
        if not (math.isfinite(self.twist_rad_per_N_m) and self.twist_rad_per_N_m >= 0.0):
            problems.append("twist_rad_per_N_m must be finite and >= 0")
        if self.twist_rad_per_N_m and not self.driver_effort_per_N_m:
            problems.append("a torsion bar's twist needs the driver's torque as an input")
        if len(self.filter_ba) != 5:
            problems.append("filter_ba must hold b0, b1, b2, a1, a2")
        steps = (self.isolation_window_steps, self.warmup_steps, self.ride_through_steps, self.settle_steps)
        if min(steps) < 0 or self.handwheel_ratio <= 0:
            problems.append("isolation window, warm-up, ride-through must be >= 0 steps, handwheel ratio > 0")
        if problems:
            raise ValueError("calibration: " + "; ".join(problems))

    def speed_grid_m_s(self) -> tuple[float, ...]:
        """Speeds of the calibration rows: logarithmic from v_min to v_max."""
        n = self.n_grid
        q = math.log(self.v_max_m_s / self.v_min_m_s) / (n - 1)
        return tuple(self.v_min_m_s * math.exp(q * k) for k in range(n))

    @cached_property
    def buffer(self) -> np.ndarray:
        """The calibration as one read-only float64 vector for the kernel (built once)."""
        n = self.n_grid
        obs = np.array([self.obs1, self.obs2, self.obs3 or self.obs2], dtype=np.float64)  # N_OBS
        bike = np.array(self.bicycle or ((0.0,) * N_BROW,) * n, dtype=np.float64)
        zeros = (0.0,) * n
        tables = (  # rows T_THR1, T_THR2, T_GAIN1, T_GAIN2, T_THR3, T_GAIN3, T_THRB, T_GAINB
            self.threshold1_rad,
            self.threshold2_rad,
            self.threshold_gain1 or zeros,
            self.threshold_gain2 or zeros,
            self.threshold3_rad or self.threshold1_rad,
            self.threshold_gain3 or zeros,
            self.threshold_b_rad_s or self.threshold1_rad,
            self.threshold_gain_b or zeros,
        )
        thr = np.array(tables, dtype=np.float64)
        # NaN thresholds mark speeds without calibration data (the core is SUSPENDED there),
        # in all four rows alike; infinities are never a threshold.
        gap = np.isnan(thr)
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(bike))):
            raise ValueError("calibration: observer or bicycle tables hold non-finite values")
        if np.any(np.isinf(thr)) or not np.all(gap == gap[0]):
            raise ValueError(
                "calibration: threshold tables hold non-finite values (NaN only in all rows at a speed)"
            )
        if np.any(thr[[0, 1, 4, 6]][~gap[[0, 1, 4, 6]]] <= 0.0):
            raise ValueError("calibration: thresholds must be positive")
        head = np.zeros(C_OBS)
        head[C_VMIN], head[C_VMAX] = self.v_min_m_s, self.v_max_m_s
        head[C_LOGV0] = math.log(self.v_min_m_s)
        head[C_INVDLOG] = (n - 1) / math.log(self.v_max_m_s / self.v_min_m_s)
        head[C_B0 : C_A2 + 1] = self.filter_ba
        head[C_INV_RS] = 1.0 / self.handwheel_ratio
        head[C_DECAY] = self.excitation_decay
        head[C_CAP] = self.excitation_cap_rad
        head[C_NGRID], head[C_WINDOW], head[C_WARMUP] = n, self.isolation_window_steps, self.warmup_steps
        head[C_RIDE], head[C_SETTLE] = self.ride_through_steps, self.settle_steps
        head[C_THR] = C_OBS + obs.size
        head[C_BIKE] = head[C_THR] + thr.size
        head[C_RULE] = _RULES[self.isolation]
        head[C_MARGIN], head[C_SIGWIN] = self.isolation_margin, self.signature_window_steps
        head[C_JUMP] = self.jump_rad if self.jump_rad > 0.0 else math.inf
        write_constants(head, self.cusum_k, self.cusum_ar, self.cusum_h)
        # unfitted slow thresholds are infinite: the estimates run, nothing crosses
        slow = np.array(
            [getattr(self, t) or (math.inf if q < 3 else 0.0,) * n for q, t in enumerate(_SLOW_TABLES)]
        )
        head[C_SLOW], head[C_SL_ALPHA] = (1.0 if self.slow_alpha else 0.0), self.slow_alpha
        head[C_SL_WIN], head[C_SL_CAP] = self.slow_window_steps, self.slow_cap_rad
        head[C_SL_THR] = head[C_BIKE] + bike.size
        head[C_SHARE_B] = self.model_share_b
        head[C_DRIVER] = self.driver_effort_per_N_m
        head[C_TWIST] = self.twist_rad_per_N_m
        buf = np.concatenate([head, obs.ravel(), thr.ravel(), bike.ravel(), slow.ravel()])
        buf.flags.writeable = False
        return buf
