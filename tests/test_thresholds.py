"""Threshold calibration: the fitted lines lie above every fault-free sample."""

import math
import shutil

import numpy as np
import pytest

import firmware_model as fm
from firmware_model.layout import SC_RHO3, SC_RHOB, SC_THR3, SC_THRB
from sbw_can.sim.campaign import N_RES, fit_thresholds, no_fault_stats, shipped_choice, with_thresholds
from sbw_can.sim.design import choice_from_settings, design
from sbw_can.sim.params import load_settings, load_vehicle
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import run_scenario
from sbw_can.sim.thresholds import bundled_settings_path, format_table, write_section


@pytest.fixture(scope="module")
def small_campaign():
    choice = shipped_choice()
    stats = no_fault_stats(
        choice, speeds=(10.0,), maneuvers=("slalom", "slalom-1hz"), seeds=range(2), duration_s=12.0
    )
    return choice, stats


def test_fixed_threshold_is_margin_times_worst_peak(small_campaign):
    _, stats = small_campaign
    fixed = fit_thresholds(stats, adaptive=False, margin=1.25)
    np.testing.assert_allclose(fixed.thr0[0], 1.25 * stats.peak[0, :N_RES])
    assert np.all(fixed.gain == 0.0)


def test_adaptive_line_covers_every_fault_free_sample(small_campaign):
    choice, stats = small_campaign
    thr = fit_thresholds(stats, adaptive=True, margin=1.25)
    cal = design(load_vehicle(), with_thresholds(choice, thr))
    for maneuver in stats.maneuvers:
        for seed in range(2):
            tr = run_scenario(
                Scenario(speed_m_s=10.0, maneuver=maneuver, seed=seed, duration_s=12.0), cal
            ).trace
            act = tr.status == fm.Status.ACTIVE
            # thresholds in force are >= 1.25 x every residual sample (up to the grid-row rounding)
            assert np.all(1.25 * np.abs(tr.rho_f_rad[act]) <= tr.threshold_rad[act] * 1.02 + 1e-6)
            # and the structured ones: rho_b's whole threshold, its model-error allowance
            # included, stands the margin above its samples, not the fitted line alone
            st = tr.structured[act]
            for rho, thr in ((SC_RHO3, SC_THR3), (SC_RHOB, SC_THRB)):
                assert np.all(1.25 * np.abs(st[:, rho]) <= st[:, thr] * 1.02 + 1e-6)
            assert tr.diagnosis[-1] == fm.Diagnosis.NONE


def test_adaptive_mean_threshold_not_above_fixed(small_campaign):
    _, stats = small_campaign
    fixed, adaptive = fit_thresholds(stats, False), fit_thresholds(stats, True)
    mean_adaptive = adaptive.thr0[0] + adaptive.gain[0] * stats.mean_excitation[0]
    assert np.all(mean_adaptive <= fixed.thr0[0] + 1e-12)
    assert "unfiltered" in format_table(stats, fixed, adaptive)


def test_written_section_reads_back(tmp_path, small_campaign):
    _, stats = small_campaign
    thr = fit_thresholds(stats, adaptive=True)
    path = tmp_path / "calibration.toml"
    shutil.copy(bundled_settings_path(), path)
    write_section(path, "shipped", thr)
    choice = choice_from_settings(load_settings(path), "shipped")
    assert choice.threshold_speeds_m_s == (10.0,)
    assert choice.threshold1_rad[0] == pytest.approx(thr.thr0[0, 0], rel=1e-3)
    assert choice.threshold_gain2[0] == pytest.approx(thr.gain[0, 1], abs=1e-4)
    # the other variant's block is untouched
    assert choice_from_settings(load_settings(path), "paper") == choice_from_settings(
        load_settings(), "paper"
    )
    assert math.isfinite(choice.threshold2_rad[0])
