"""Residual evaluation by change detection: Page's CUSUM on whitened residuals (compiled,
no allocation).

Each structured residual, normalised by its threshold in force, z = rho' / thr (so the
steering activity that scales the threshold scales z too), is coloured: the high-pass
filter of eq. (6) and the observers' own dynamics correlate it over tens of steps. An
AR(2) prediction error, fitted on fault-free runs at design time, whitens it:

    e[k] = (z[k] - a1 z[k-1] - a2 z[k-2]) / sigma_e

and the two-sided CUSUM with reference k accumulates what exceeds it:

    g+[k] = max(0, g+[k-1] + e[k] - k),   g-[k] = max(0, g-[k-1] - e[k] - k).

The statistic handed to the signature rule is max(g+, g-) / h, so that 1 means "crossed",
as |rho'| / thr does for the thresholds: the rule takes the larger of the two, so the
change detector stands beside the thresholds, not in place of them. h comes from the
false-alarm horizon (Siegmund's approximation of the average run length) or from the
fault-free peaks of g, whichever is larger (`sbw_can.sim.cusum`).
"""

from __future__ import annotations

from pathlib import Path

from numba import njit

from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import (  # fmt: skip
    C_CU_AR,
    C_CU_K,
    CU_A1,
    CU_A2,
    CU_INV_H,
    CU_INV_SIGMA,
    N_CU,
    N_CU_C,
    N_CU_S,
    S_CU,
    SG_DOWN,
    SG_UP,
    SZ1,
    SZ2,
)


@njit(cache=True, nogil=True)
def cusum(c, s, q, z):
    """Advance residual q's whitening and CUSUM by this step's normalised residual z;
    returns max(g+, g-) / h."""
    cq = C_CU_AR + q * N_CU_C
    sq = S_CU + q * N_CU_S
    e = (z - c[cq + CU_A1] * s[sq + SZ1] - c[cq + CU_A2] * s[sq + SZ2]) * c[cq + CU_INV_SIGMA]
    s[sq + SZ2] = s[sq + SZ1]
    s[sq + SZ1] = z
    k = c[C_CU_K]
    up = max(0.0, s[sq + SG_UP] + e - k)
    down = max(0.0, s[sq + SG_DOWN] - e - k)
    s[sq + SG_UP] = up
    s[sq + SG_DOWN] = down
    return max(up, down) * c[cq + CU_INV_H]


@njit(cache=True, nogil=True)
def cusum_clear(s, memory):
    """Zero every residual's g+ and g- (a warm-up or a settling: the observers' transient
    is no change to accumulate); with `memory`, the whitening's too (a re-initialisation)."""
    for q in range(N_CU):
        sq = S_CU + q * N_CU_S
        s[sq + SG_UP] = 0.0
        s[sq + SG_DOWN] = 0.0
        if memory:
            s[sq + SZ1] = 0.0
            s[sq + SZ2] = 0.0


flush_stale(globals(), Path(__file__).parent.glob("*.py"))
