"""Change detection beside the thresholds (issue 13, part 2): Page's CUSUM on whitened
structured residuals, against theory and against the thresholds it stands beside."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import firmware_model as fm
from firmware_model.cusum import cusum
from firmware_model.layout import CU_B, N_CU_S, N_S, S_CU, SG_DOWN, SG_UP
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.cusum import (
    h_for_arl,
    horizon_threshold,
    kernel_constants,
    siegmund_arl,
)
from sbw_can.sim.params import load_settings
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import run_scenario

WHITE = ((0.0, 0.0, 1.0),) * 3  # no whitening: the samples are white already


def test_h_for_a_horizon_matches_the_anchor_table():
    """Siegmund's h for ARL0 = 7.2e6 and 7.2e7 samples (10 h at 200 Hz, and 10x that) at
    changes nu of 1, 2, 3 sigma (k = nu / 2), as tabulated independently in the anchors'
    section 4.4, and the detection delays it lists at 200 Hz."""
    for arl0, k, h, delay_ms in [
        (7.2e6, 1.0, 7.1, 39),
        (7.2e7, 0.5, 16.2, 164),
        (7.2e7, 1.0, 8.2, 44),
        (7.2e7, 1.5, 5.4, 21),
    ]:
        got = h_for_arl(arl0, k)
        assert got == pytest.approx(h, abs=0.05)
        assert 5.0 * siegmund_arl(2 * k, k, got) == pytest.approx(delay_ms, rel=0.06)
    # 10 h over six one-sided tests at 5 ms: the run length each must reach is 6 x 7.2e6
    assert horizon_threshold(1.0, 10.0, 0.005) == pytest.approx(h_for_arl(6 * 7.2e6, 1.0))


def _run_lengths(k: float, h: float, mu: float, runs: int, seed: int) -> np.ndarray:
    """Steps until the core's two-sided CUSUM kernel reaches h on white N(mu, 1) samples."""
    rng = np.random.default_rng(seed)
    c = kernel_constants(k, WHITE, (h,) * 3)
    out = np.empty(runs)
    for j in range(runs):
        s, n = np.zeros(N_S), 0
        while True:
            n += 1
            if cusum(c, s, 0, mu + rng.standard_normal()) >= 1.0:
                break
        out[j] = n
    return out


def test_the_kernel_run_lengths_are_siegmunds():
    """In control, a two-sided CUSUM (max of g+ and g-) runs half the one-sided length
    (the two tests are symmetric and nearly independent); after a shift of mu it runs the
    one-sided length of the side that sees it. k 0.5, h 3: 1000 runs each, means within 8 %
    (standard errors 3 % and 1.5 %)."""
    k, h = 0.5, 3.0
    in_control = _run_lengths(k, h, 0.0, 1000, seed=1).mean()
    assert in_control == pytest.approx(siegmund_arl(0.0, k, h) / 2, rel=0.08)
    shifted = _run_lengths(k, h, 1.0, 1000, seed=2).mean()
    assert shifted == pytest.approx(siegmund_arl(1.0, k, h), rel=0.08)


def test_the_whitening_undoes_a_known_ar2():
    """z from a known AR(2) (a1 0.6, a2 0.3, innovations 0.1): the kernel's prediction error
    with those coefficients over sigma_e is the innovations over 0.1, sample for sample."""
    rng = np.random.default_rng(3)
    a1, a2, sigma_e = 0.6, 0.3, 0.1
    w = sigma_e * rng.standard_normal(5000)
    z = np.zeros_like(w)
    for n in range(2, z.size):
        z[n] = a1 * z[n - 1] + a2 * z[n - 2] + w[n]
    # k = 0 from g+ = g- = 0: one step leaves g+ = max(0, e) and g- = max(0, -e), so e = g+ - g-
    c = kernel_constants(0.0, ((a1, a2, sigma_e),) * 3)
    s = np.zeros(N_S)
    up, down = S_CU + CU_B * N_CU_S + SG_UP, S_CU + CU_B * N_CU_S + SG_DOWN
    e = np.empty(z.size)
    for n in range(z.size):
        s[up] = s[down] = 0.0
        cusum(c, s, CU_B, z[n])
        e[n] = s[up] - s[down]
    assert np.allclose(e[2:], w[2:] / sigma_e, atol=1e-9)


@pytest.fixture(scope="module")
def cusum_cal() -> fm.Calibration:
    return default_calibration("cusum")


def test_the_bundled_fit_stands_on_the_horizon_or_the_runs():
    """The bundled [cusum.cusum]: h is at least the 10 h horizon's and MARGIN above the
    fault-free runs' peak g, as sbw_can.sim.cusum fits it."""
    fit = load_settings(None)["cusum"]["cusum"]
    h_theory = horizon_threshold(fit["k"], fit["horizon_h"], 0.005)
    for h, peak in zip(fit["h"], fit["peak"], strict=True):
        assert h >= h_theory - 1e-3 and h >= 1.25 * peak - 1e-3
    for name in ("b", "3", "1"):
        a1, a2, sigma_e = fit[f"ar_{name}"]
        assert abs(a2) < 1 and a1 + a2 < 1 and a2 - a1 < 1  # a stationary AR(2)
        assert 0 < sigma_e < 1  # z = rho' / thr stays below 1 fault-free


def test_with_no_fit_the_core_is_the_thresholds_alone(cusum_cal):
    """The same observers and thresholds without the change detection: every output of the
    shipped variant, bit for bit, and the cusum variant's differs only in decisions."""
    shipped = default_calibration("shipped")
    off = replace(cusum_cal, cusum_ar=(), cusum_h=(), variant="shipped")
    sc = Scenario(fault="yaw-rate-bias", magnitude=1.4, speed_m_s=15.0, seed=4)
    a, b = run_scenario(sc, shipped).trace, run_scenario(sc, off).trace
    assert np.array_equal(a.structured, b.structured) and np.array_equal(a.diagnosis, b.diagnosis)
    c = run_scenario(sc, cusum_cal).trace
    assert np.array_equal(a.structured, c.structured)  # the residuals themselves are untouched


def _named(cal: fm.Calibration, fault: str, magnitude: float, v: float, seeds: range) -> tuple[int, int]:
    """(named right, named wrong) over seeds, onset spread over a slalom period."""
    right = wrong = 0
    expect = {"steer-angle-bias": "STEER_ANGLE_SENSOR", "yaw-rate-bias": "YAW_RATE_SENSOR"}.get(
        fault, "MOTOR_OR_CURRENT_SENSOR"
    )
    for j, seed in enumerate(seeds):
        sc = Scenario(
            fault=fault, magnitude=magnitude, speed_m_s=v, seed=seed, onset_s=5.0 + 2.5 * j / len(seeds)
        )
        d = fm.Diagnosis(int(run_scenario(sc, cal).trace.diagnosis[-1]))
        right += d.name == expect
        wrong += d.names_component and d.name != expect
    return right, wrong


@pytest.mark.slow
def test_beside_the_thresholds_it_names_more_and_never_the_wrong_component(cusum_cal):
    """Faults at the thresholds' reach, 10 seeds each, onsets over a slalom period: with the
    change detection the right component is named at least as often in every case and more
    often over all (measured 22 against 20), never a wrong one; fault-free, 4 manoeuvres x
    3 speeds x 20 s, it raises nothing."""
    shipped = default_calibration("shipped")
    seeds = range(1000, 1010)
    total_thr = total_cu = 0
    for fault, magnitude, v in [
        ("yaw-rate-bias", 1.0, 6.5),
        ("steer-angle-bias", 0.3, 30.0),
        ("steer-angle-bias", 0.5, 15.0),
    ]:
        r_thr, w_thr = _named(shipped, fault, magnitude, v, seeds)
        r_cu, w_cu = _named(cusum_cal, fault, magnitude, v, seeds)
        assert w_thr == w_cu == 0 and r_cu >= r_thr, (fault, r_thr, r_cu)
        total_thr, total_cu = total_thr + r_thr, total_cu + r_cu
    assert total_cu > total_thr
    for v in (4.5, 15.0, 30.0):
        for m in ("slalom", "slalom-1hz", "lane-change", "constant-radius"):
            tr = run_scenario(Scenario(speed_m_s=v, maneuver=m, duration_s=20.0, seed=2000), cusum_cal).trace
            assert (tr.diagnosis == fm.Diagnosis.NONE).all(), (v, m)


def test_a_cusum_without_the_signature_rule_or_with_a_bad_fit_is_refused(cusum_cal):
    with pytest.raises(ValueError, match="CUSUM needs the signature rule"):
        replace(cusum_cal, isolation="paper")
    with pytest.raises(ValueError, match="positive and finite"):
        replace(cusum_cal, cusum_h=(1.0, math.inf, 1.0))
    with pytest.raises(ValueError, match="sigma_e > 0"):
        replace(cusum_cal, cusum_ar=((0.5, 0.2, 0.0),) * 3)


def test_the_fit_recovers_a_known_ar2_and_sets_h_above_its_peaks():
    """Three residuals from known AR(2) processes, in 20 runs of 3000 steps: the fit's a1, a2
    within 0.02, sigma_e within 2 %; h is the larger of the horizon's and 1.25 x the peak g."""
    from sbw_can.sim.cusum import fit_on_series

    rng = np.random.default_rng(5)
    truth = ((0.1, 0.7, 0.11), (0.67, 0.24, 0.087), (0.56, 0.39, 0.07))  # near the bundled fit
    runs = []
    for _ in range(20):
        z = np.zeros((3000, 3))
        w = rng.standard_normal((3000, 3)) * [t[2] for t in truth]
        for n in range(2, 3000):
            z[n] = [a1 * z[n - 1, q] + a2 * z[n - 2, q] + w[n, q] for q, (a1, a2, _) in enumerate(truth)]
        runs.append(z)
    fit = fit_on_series(runs, 0.005)
    for (a1, a2, sigma_e), (t1, t2, ts) in zip(fit.ar, truth, strict=True):
        assert a1 == pytest.approx(t1, abs=0.02) and a2 == pytest.approx(t2, abs=0.02)
        assert sigma_e == pytest.approx(ts, rel=0.02)
    for h, peak in zip(fit.h, fit.peak, strict=True):
        assert h == pytest.approx(max(fit.h_theory, 1.25 * peak))
    # white in, 60,000 steps: the peak g stays below the 10 h horizon's h (ARL0 ~ 4e7 steps)
    assert max(fit.peak) < fit.h_theory
    with pytest.raises(ValueError, match="fault-free steps"):
        fit_on_series([], 0.005)
