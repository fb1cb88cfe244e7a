"""The calibration of the core: constants made at design time, one flat buffer at run time."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from firmware_model.layout import (
    C_A2,
    C_B0,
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
    N_ROW,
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

    def __post_init__(self) -> None:
        n = self.n_grid
        problems = []
        if not (self.T_s_s > 0 and n >= 2 and 0 < self.v_min_m_s < self.v_max_m_s):
            problems.append("need T_s > 0, n_grid >= 2 and 0 < v_min < v_max")
        for name in ("obs1", "obs2"):
            rows = getattr(self, name)
            if len(rows) != n or any(len(row) != N_ROW for row in rows):
                problems.append(f"observer tables: {name} must hold {n} rows of {N_ROW}")
        for name in ("threshold1_rad", "threshold2_rad", "threshold_gain1", "threshold_gain2"):
            values = getattr(self, name)
            if len(values) != n and not (name.startswith("threshold_gain") and not values):
                problems.append(f"threshold tables: {name} must hold {n} values")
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
        obs = np.array([self.obs1, self.obs2], dtype=np.float64)
        zeros = (0.0,) * n
        tables = (  # rows T_THR1, T_THR2, T_GAIN1, T_GAIN2
            self.threshold1_rad,
            self.threshold2_rad,
            self.threshold_gain1 or zeros,
            self.threshold_gain2 or zeros,
        )
        thr = np.array(tables, dtype=np.float64)
        # NaN thresholds mark speeds without calibration data (the core is SUSPENDED there),
        # in all four rows alike; infinities are never a threshold.
        gap = np.isnan(thr)
        if not (np.all(np.isfinite(obs)) and not np.any(np.isinf(thr)) and np.all(gap == gap[0])):
            raise ValueError("calibration: tables hold non-finite values (NaN only for all four at a speed)")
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
        buf = np.concatenate([head, obs.ravel(), thr.ravel()])
        buf.flags.writeable = False
        return buf
