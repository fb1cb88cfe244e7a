"""Design time of the change detection (`firmware_model.cusum`): each structured residual's
AR(2) whitening and its CUSUM threshold h, from fault-free runs and a false-alarm horizon.

h is the larger of two figures:

- the horizon's: Siegmund's approximation of a one-sided CUSUM's average run length on
  white unit-variance samples, ARL(mu) ~ [exp(-2 D b) + 2 D b - 1] / (2 D^2) with D = mu - k
  and b = h + 1.166 (Basseville & Nikiforov, 1993), solved for ARL(0) = the horizon in
  steps times the number of one-sided tests that share it (two per residual);
- the fault-free runs': MARGIN x the largest g the runs reached. The whitening is a fit,
  and manoeuvres are not stationary noise, so the theory's h alone is not trusted.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np
from numba import njit

import firmware_model as fm
from firmware_model.calibration import write_constants
from firmware_model.cusum import cusum
from firmware_model.layout import (
    C_OBS,
    COL1,
    N_CU,
    N_S,
    SC_RHO3,
    SC_RHOB,
    SC_THR3,
    SC_THRB,
)
from sbw_can.sim.campaign import (
    CAL_SEEDS,
    MARGIN,
    THRESHOLD_SPEEDS_M_S,
    calibration_for,
    fault_free_runs,
    pool_map,
)
from sbw_can.sim.design import CUSUM_RESIDUALS, DesignChoice
from sbw_can.sim.scenario import DESIGN_MISMATCH, NO_FAULT_SET, Scenario
from sbw_can.sim.simulate import run_scenario

CUSUM_K = 1.0  # Page's reference: half the 2 sigma_e change the detector is tuned to
HORIZON_H = 10.0  # one false alarm per this many hours of driving (the horizon)
N_TESTS = 2 * N_CU  # a g+ and a g- per structured residual share the horizon
RESIDUAL_NAMES = ("rhob", "rho3", "rho1")  # CUSUM_RESIDUALS as sbw_can.sim.campaign.RESIDUALS names them
_SIEGMUND_B = 1.166  # the overshoot correction of Siegmund's approximation


def siegmund_arl(mu: float, k: float, h: float) -> float:
    """Average run length (samples) of a one-sided CUSUM with reference k and threshold h
    on white unit-variance Gaussian samples of mean mu (Siegmund's approximation)."""
    d, b = mu - k, h + _SIEGMUND_B
    if abs(d) < 1e-9:
        return b * b
    return (math.exp(-2.0 * d * b) + 2.0 * d * b - 1.0) / (2.0 * d * d)


def h_for_arl(arl0: float, k: float) -> float:
    """The threshold h whose in-control run length (mu = 0) is arl0 samples."""
    if not arl0 > 1.0 or k < 0:
        raise ValueError("the run length must exceed one sample and k must be >= 0")
    lo, hi = 0.0, 1.0
    while siegmund_arl(0.0, k, hi) < arl0:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if siegmund_arl(0.0, k, mid) < arl0 else (lo, mid)
    return hi


def horizon_threshold(k: float, horizon_h: float, T_s_s: float, n_tests: int = N_TESTS) -> float:
    """h for one false alarm per `horizon_h` hours at step T_s over `n_tests` one-sided tests."""
    return h_for_arl(n_tests * horizon_h * 3600.0 / T_s_s, k)


def normalised(trace: fm.Trace) -> np.ndarray:
    """(n, 3) the structured residuals over their thresholds in force, z = rho' / thr, in
    the order rho_b, rho3, rho1 (firmware_model.layout's CU_B, CU_3, CU_1)."""
    f = trace.structured
    return np.column_stack(
        [
            f[:, SC_RHOB] / f[:, SC_THRB],
            f[:, SC_RHO3] / f[:, SC_THR3],
            trace.rho_f_rad[:, COL1] / trace.threshold_rad[:, COL1],
        ]
    )


@njit(cache=True, nogil=True)
def _peaks(c, z):
    """The largest CUSUM statistic g of each residual over the rows of z, by the core's own
    kernel (c: a header with h = 1)."""
    s = np.zeros(N_S)
    out = np.zeros(z.shape[1])
    for n in range(z.shape[0]):
        for q in range(z.shape[1]):
            out[q] = max(out[q], cusum(c, s, q, z[n, q]))
    return out


def kernel_constants(
    k: float, ar: tuple[tuple[float, float, float], ...], h: tuple[float, ...] = (1.0,) * N_CU
) -> np.ndarray:
    """A calibration header holding only the change detection's constants, as the design's
    own buffer holds them: what `firmware_model.cusum.cusum` reads."""
    c = np.zeros(C_OBS)
    write_constants(c, k, ar, h)
    return c


@dataclass(frozen=True)
class Ar2Sums:
    """The AR(2) regression's sums over some runs, per residual: X'X, X'y, y'y, samples."""

    xtx: np.ndarray  # (N_CU, 2, 2)
    xty: np.ndarray  # (N_CU, 2)
    yty: np.ndarray  # (N_CU,)
    n: int

    def __add__(self, other: Ar2Sums) -> Ar2Sums:
        return Ar2Sums(self.xtx + other.xtx, self.xty + other.xty, self.yty + other.yty, self.n + other.n)


def ar2_sums(z: np.ndarray) -> Ar2Sums:
    """The sums of one run's (n, N_CU) normalised residuals, y = z[k] on z[k-1], z[k-2]."""
    X = np.stack([z[1:-1], z[:-2]], axis=-1)  # (n - 2, N_CU, 2)
    y = z[2:]
    return Ar2Sums(
        np.einsum("nqi,nqj->qij", X, X), np.einsum("nqi,nq->qi", X, y), np.einsum("nq,nq->q", y, y), len(y)
    )


def fit_ar2(sums: Ar2Sums) -> tuple[tuple[float, float, float], ...]:
    """Per residual the least-squares a1, a2 and the prediction error's rms sigma_e."""
    ar = []
    for q in range(N_CU):
        a = np.linalg.solve(sums.xtx[q], sums.xty[q])
        sigma_e = math.sqrt(max(sums.yty[q] - a @ sums.xty[q], 0.0) / sums.n)  # residual sum of squares
        ar.append((float(a[0]), float(a[1]), sigma_e))
    return tuple(ar)


def peak_g(z: np.ndarray, k: float, ar: tuple[tuple[float, float, float], ...]) -> np.ndarray:
    """(N_CU,) the largest CUSUM statistic g each residual reaches over one run's z."""
    return _peaks(kernel_constants(k, ar), np.ascontiguousarray(z))


@dataclass(frozen=True)
class CusumFit:
    """A variant's change detection, fitted: per residual (rho_b, rho3, rho1)."""

    k: float
    horizon_h: float
    ar: tuple[tuple[float, float, float], ...]  # a1, a2, sigma_e
    h_theory: float
    peak: tuple[float, ...]  # the largest g of the fault-free runs
    h: tuple[float, ...]  # max(h_theory, margin x peak)
    samples: int
    margin: float = MARGIN


def finish(
    sums: Ar2Sums, ar: tuple, peaks: np.ndarray, k: float, horizon_h: float, T_s_s: float, margin: float
) -> CusumFit:
    """The fit from its two passes: h = max(the horizon's, margin x the fault-free peak)."""
    h_theory = horizon_threshold(k, horizon_h, T_s_s)
    h = tuple(max(h_theory, margin * float(p)) for p in peaks)
    return CusumFit(k, horizon_h, ar, h_theory, tuple(float(p) for p in peaks), h, sums.n, margin)


def fit_on_series(
    runs: list[np.ndarray],
    T_s_s: float,
    k: float = CUSUM_K,
    horizon_h: float = HORIZON_H,
    margin: float = MARGIN,
) -> CusumFit:
    """The fit on fault-free runs' (n, N_CU) normalised residuals (a vehicle's logs)."""
    if not runs or sum(len(z) for z in runs) < 10:
        raise ValueError("the CUSUM fit needs fault-free steps to whiten the residuals on")
    sums = sum((ar2_sums(z) for z in runs[1:]), ar2_sums(runs[0]))
    ar = fit_ar2(sums)
    peaks = np.max([peak_g(z, k, ar) for z in runs], axis=0)
    return finish(sums, ar, peaks, k, horizon_h, T_s_s, margin)


def _active_z(choice: DesignChoice, sc: Scenario) -> np.ndarray:
    tr = run_scenario(sc, calibration_for(choice)).trace
    return normalised(tr)[tr.status == fm.Status.ACTIVE]


def _sums_job(args: tuple[DesignChoice, Scenario]) -> Ar2Sums:
    return ar2_sums(_active_z(*args))


def _peak_job(args: tuple[DesignChoice, Scenario, float, tuple]) -> np.ndarray:
    choice, sc, k, ar = args
    return peak_g(_active_z(choice, sc), k, ar)


def fit_cusum(
    choice: DesignChoice,
    speeds: Iterable[float] = THRESHOLD_SPEEDS_M_S,
    maneuvers: Iterable[str] = NO_FAULT_SET,
    seeds: Iterable[int] = CAL_SEEDS,
    duration_s: float = 60.0,
    k: float = CUSUM_K,
    horizon_h: float = HORIZON_H,
    noise: float = 1.0,
    mismatch: float = DESIGN_MISMATCH,
    vehicle_seed: int | None = None,
) -> CusumFit:
    """Fit the whitening on fault-free runs of `choice`'s observers and thresholds (its own
    change detection off), then h over the same runs (two passes, each run simulated in a
    worker: only sums and peaks come back); `noise`, `mismatch` and `vehicle_seed` as in
    `fault_free_runs`."""
    base = replace(choice, cusum_ar=(), cusum_h=())
    runs = fault_free_runs(speeds, maneuvers, seeds, duration_s, noise, mismatch, vehicle_seed)
    parts = pool_map(_sums_job, [(base, sc) for sc in runs])
    sums = sum(parts[1:], parts[0])
    ar = fit_ar2(sums)
    peaks = np.max(pool_map(_peak_job, [(base, sc, k, ar) for sc in runs]), axis=0)
    return finish(sums, ar, peaks, k, horizon_h, choice.T_s_s, MARGIN)


def render_section(variant: str, fit: CusumFit) -> str:
    """The [cusum.<variant>] section of the settings file, between markers."""
    lines = [
        f"# BEGIN cusum.{variant}",
        f"[cusum.{variant}]",
        f"# AR(2) a1, a2, sigma_e per residual over {fit.samples} fault-free steps; h = max(the "
        f"{fit.horizon_h:g} h horizon's {fit.h_theory:.2f}, {fit.margin:g} x the runs' peak g)",
        f"k = {fit.k:g}",
        f"horizon_h = {fit.horizon_h:g}",
    ]
    for name, (a1, a2, sigma_e) in zip(CUSUM_RESIDUALS, fit.ar, strict=True):
        lines.append(f"ar_{name} = [{a1:.6f}, {a2:.6f}, {sigma_e:.6f}]")
    lines.append(f"peak = [{', '.join(f'{p:.3f}' for p in fit.peak)}]")
    lines.append(f"h = [{', '.join(f'{h:.3f}' for h in fit.h)}]")
    lines.append(f"# END cusum.{variant}")
    return "\n".join(lines)


def format_fit(fit: CusumFit) -> str:
    """What a user reads of the fit: whitening, h from theory and from the runs, per residual."""
    lines = [
        f"CUSUM, reference k {fit.k:g} sigma_e, {fit.horizon_h:g} h horizon: h {fit.h_theory:.2f} by "
        f"Siegmund ({N_TESTS} one-sided tests); fault-free steps {fit.samples}",
        f"{'residual':>9s} | {'a1':>8s} {'a2':>8s} {'sigma_e':>8s} | {'peak g':>7s} {'h':>7s}",
    ]
    for name, (a1, a2, sigma_e), p, h in zip(CUSUM_RESIDUALS, fit.ar, fit.peak, fit.h, strict=True):
        lines.append(f"{'rho' + name:>9s} | {a1:8.4f} {a2:8.4f} {sigma_e:8.4f} | {p:7.2f} {h:7.2f}")
    return "\n".join(lines)
