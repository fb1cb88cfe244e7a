"""Section 3 of the paper in simulation: the truth plant, the observers, the targets."""

from dataclasses import replace

import numpy as np
import pytest

import firmware_model as fm
from sbw_can.sim import plant
from sbw_can.sim.campaign import VAL_SEEDS, onset_for
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import run_scenario

SEEDS = tuple(VAL_SEEDS)[:5]


def test_paper_slalom_stays_under_5_m_s2(cal):
    """Section 4: the 6.5 m/s slalom kept peak lateral acceleration under 5 m/s^2."""
    for seed in SEEDS:
        res = run_scenario(Scenario(duration_s=20.0, seed=seed), cal)
        assert 3.0 < res.summary()["peak_lat_accel_m_s2"] < 5.0


def test_observers_of_an_exact_model_leave_no_residual(cal):
    """Truth = design model (no mismatch, friction, saturation, noise or quantisation, the
    current held over each step as ZOH assumes): observer 1, driven by the held current,
    reproduces the steer angle exactly. Observer 2 also takes the yaw rate as held over the
    step, which it is not; with its high gain that leaves a slow error of a few tenths of
    the signal's step-to-step change, which the filter removes."""
    quiet = replace(
        plant.default_sensors(),
        steer_noise_deg=0,
        current_noise_A=0,
        yaw_noise_deg_s=0,
        speed_noise_m_s=0,
        steer_lsb_deg=1e-9,
        current_lsb_A=1e-9,
        yaw_lsb_deg_s=1e-9,
        speed_lsb_m_s=1e-9,
        yaw_cycle_s=0.005,
        speed_cycle_s=0.005,
    )
    extras = plant.PlantExtras(coulomb_N_m=0.0, mu=1e4, ctrl_dt_s=cal.T_s_s)
    res = run_scenario(Scenario(duration_s=10.0, mismatch=0.0), cal, extras=extras, sensors=quiet)
    act = res.trace.status == fm.Status.ACTIVE
    raw = np.degrees(np.abs(res.trace.rho_raw_rad[act])).max(axis=0)
    filt = np.degrees(np.abs(res.trace.rho_f_rad[act])).max(axis=0)
    assert raw[0] < 0.005  # deg, against 1-2 deg with the real plant
    assert raw[1] < 0.2 and filt.max() < 0.02


def test_filter_removes_the_driver_command_from_the_residuals(cal):
    """Fig. 6 vs 7: the fault-free residual of the slalom falls by an order of magnitude."""
    tr = run_scenario(Scenario(duration_s=30.0, seed=SEEDS[0]), cal).trace
    act = tr.status == fm.Status.ACTIVE
    raw = np.abs(tr.rho_raw_rad[act, 0]).max()
    filt = np.abs(tr.rho_f_rad[act, 0]).max()
    assert raw > 5.0 * filt


def _runs(cal, fault, speed, seeds=SEEDS):
    out = []
    for j, seed in enumerate(seeds):
        sc = Scenario(
            fault=fault, speed_m_s=speed, seed=seed, duration_s=8.0, onset_s=onset_for(j, len(seeds))
        )
        out.append(run_scenario(sc, cal).summary())
    return out


@pytest.mark.parametrize("speed", [6.5, 15.0, 30.0])
def test_steer_angle_bias_1deg_isolated_within_20ms(cal, speed):
    for s in _runs(cal, "steer-angle-bias", speed):
        assert s["diagnosis"] == "STEER_ANGLE_SENSOR" and not s["false_alarm"]
        assert 0.0 <= s["detection_delay_s"] <= 0.020


@pytest.mark.parametrize("speed", [6.5, 15.0, 30.0])
def test_yaw_rate_bias_2_8deg_s_isolated_within_50ms_rho1_quiet(cal, speed):
    for s in _runs(cal, "yaw-rate-bias", speed):
        assert s["diagnosis"] == "YAW_RATE_SENSOR" and not s["false_alarm"]
        assert 0.0 <= s["detection_delay_s"] <= 0.050
        assert not s["rho1_crossed_after"]


@pytest.mark.parametrize(("fault", "least"), [("current-sensor-bias", 20), ("motor-constant-drop", 19)])
def test_the_papers_rule_names_motor_side_faults_within_60ms_at_15m_s(fault, least):
    """The 20 validation seeds of docs/method.md's targets table, the shipped observers
    and thresholds with the paper's rule (variant paper-rule). The motor-constant drop is
    read as a steer-angle fault in 1 of them: a 50 % drop leaks into rho2 within the
    isolation window and the rule reads "both" (the wrong-component case of issue 13)."""
    from sbw_can.sim.campaign import fault_runs, shipped_choice

    runs = fault_runs(shipped_choice("paper-rule"), fault, [15.0], tuple(VAL_SEEDS))
    right = [r for r in runs if r.diagnosis == "MOTOR_OR_CURRENT_SENSOR" and not r.false_alarm]
    assert len(right) >= least and len(runs) == 20
    assert all(r.diagnosis == "STEER_ANGLE_SENSOR" for r in runs if r not in right)
    assert all(r.delay_s is not None and 0.0 <= r.delay_s <= 0.060 for r in right)


@pytest.mark.parametrize("fault", ["current-sensor-bias", "motor-constant-drop"])
def test_the_signature_rule_never_names_another_component_for_motor_side_faults(fault):
    """The same runs with the shipped signature rule: the motor side or FAULT_UNISOLATED,
    never the steer-angle sensor; named ones after both rho1 and rho3 crossed, which takes
    longer than the paper's rho1 alone."""
    from sbw_can.sim.campaign import fault_runs, shipped_choice

    runs = fault_runs(shipped_choice("shipped"), fault, [6.5, 15.0, 30.0], tuple(VAL_SEEDS))
    assert {r.diagnosis for r in runs} <= {"MOTOR_OR_CURRENT_SENSOR", "FAULT_UNISOLATED", "NONE"}
    assert not any(r.false_alarm for r in runs)
    assert sum(r.diagnosis == "MOTOR_OR_CURRENT_SENSOR" for r in runs) >= len(runs) // 2


@pytest.mark.parametrize("maneuver", ["slalom", "slalom-1hz", "lane-change", "constant-radius"])
def test_no_diagnosis_without_fault(cal, maneuver):
    for speed in (6.5, 30.0):
        for seed in SEEDS[:3]:
            s = run_scenario(
                Scenario(maneuver=maneuver, speed_m_s=speed, seed=seed, duration_s=60.0), cal
            ).summary()
            assert s["diagnosis"] == "NONE", (maneuver, speed, seed)


def test_paper_ratio_misses_the_yaw_rate_fault(paper_cal):
    """The recorded finding: with the paper's 1e4 the 2.8 deg/s yaw bias is not isolated."""
    hits = sum(s["diagnosis"] == "YAW_RATE_SENSOR" for s in _runs(paper_cal, "yaw-rate-bias", 15.0))
    assert hits <= 1


def test_multiplicative_fault_is_invisible_without_current(cal):
    """A motor-constant drop scales the torque: on a straight road (no current) nothing changes."""
    s = run_scenario(
        Scenario(fault="motor-constant-drop", maneuver="straight", speed_m_s=15.0), cal
    ).summary()
    assert s["diagnosis"] == "NONE"
    assert s["peak_rho1_after"] < s["threshold1"]
