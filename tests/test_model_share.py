"""The bicycle residual's model-error allowance (firmware_model.blocks.model_activity):
thr_b grows by a share of the yaw activity the bicycle model predicts from the measured
angle. Checked against an independent computation of that activity, on the property that
keeps a steer-angle sensor fault in rho_b, and on the runs of `sbw-can evaluate` that
named the steer-angle sensor for a 90 % motor drop before it."""

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import bilinear, lfilter

import firmware_model as fm
from firmware_model.layout import SC_ALLOWB, SC_RHOB, SC_THRB
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements, run_scenario

SHARE = 0.3  # [variant.shipped] model_share_b
EXCITATION_TAU_S = 1.0  # [core] excitation_tau_s: the allowance's peak hold decays as E's


def reference_allowance(yaw_rate_rad_s: np.ndarray, rho_b_f: np.ndarray, T_s: float) -> np.ndarray:
    """share x the decaying peak of |H(s) r_hat_b|, computed apart from the core: H of eq.
    (6) by scipy's bilinear transform, and H r_hat_b = H r + H rho_b (H is linear, rho_b =
    r_hat_b - r). The core starts r_hat_b on the first measured r in H's steady state, so
    the reference filters r - r[0] from rest."""
    b, a = bilinear([1.0, 0.0, 0.0], [1.0, 20.0, 100.0], 1.0 / T_s)
    hr = lfilter(b, a, yaw_rate_rad_s - yaw_rate_rad_s[0]) + rho_b_f
    decay, p, out = math.exp(-T_s / EXCITATION_TAU_S), 0.0, np.empty_like(hr)
    for k, u in enumerate(np.abs(hr)):
        p = max(decay * p, u)
        out[k] = p
    return SHARE * out


@pytest.mark.parametrize("maneuver", ["slalom", "constant-radius"])
def test_the_allowance_is_the_share_of_the_bicycles_filtered_prediction(cal, maneuver):
    assert cal.model_share_b == SHARE
    meas = measurements(Scenario(speed_m_s=15.0, maneuver=maneuver, duration_s=8.0, seed=2), cal.T_s_s)
    tr = fm.run(cal, fm.State(), meas.current_A, meas.yaw_rate_rad_s, meas.steer_angle_rad,
                meas.speed_m_s, meas.handwheel_rad)  # fmt: skip
    assert np.all(tr.status != fm.Status.INPUT_INVALID)
    want = reference_allowance(meas.yaw_rate_rad_s, tr.structured[:, SC_RHOB], cal.T_s_s)
    np.testing.assert_allclose(tr.structured[:, SC_ALLOWB], want, rtol=1e-9, atol=1e-12)
    assert want.max() > 1e-3  # the driving moves it: 1e-3 rad/s is a fifth of thr_b at 15 m/s
    # thr_b in force is the scheduled line plus the allowance
    line = replace(cal, model_share_b=0.0)
    tr0 = fm.run(line, fm.State(), meas.current_A, meas.yaw_rate_rad_s, meas.steer_angle_rad,
                 meas.speed_m_s, meas.handwheel_rad)  # fmt: skip
    np.testing.assert_allclose(tr.structured[:, SC_THRB], tr0.structured[:, SC_THRB] + want, atol=1e-12)


def _fault_and_clean(fault: str, magnitude: float, speed: float, maneuver: str):
    cal = default_calibration("shipped")
    sc = Scenario(fault=fault, magnitude=magnitude, speed_m_s=speed, maneuver=maneuver,
                  onset_s=5.0, duration_s=6.0, seed=1)  # fmt: skip
    a, b = run_scenario(sc, cal).trace, run_scenario(replace(sc, fault="none"), cal).trace
    w = slice(round(sc.onset_s / cal.T_s_s), round((sc.onset_s + 0.2) / cal.T_s_s))
    d_allow = np.abs(a.structured[w, SC_ALLOWB] - b.structured[w, SC_ALLOWB]).max()
    d_rho_b = np.abs(a.structured[w, SC_RHOB] - b.structured[w, SC_RHOB]).max()
    return a.structured[:, SC_ALLOWB], b.structured[:, SC_ALLOWB], d_allow, d_rho_b


@pytest.mark.parametrize("speed", [6.5, 15.0, 30.0])
def test_the_allowance_follows_the_wheel_not_a_sensor_fault(speed):
    """Over the 200 ms after each fault's onset, against the same run without it:
    - yaw-rate sensor: the bicycle takes no yaw rate, so the allowance is the same bit for bit;
    - steer-angle sensor: the steering controller holds the measured angle on the command,
      so the wheel, and the yaw rate, move by the bias while the prediction only blips: rho_b
      carries the fault and the allowance grows by less than the share of it;
    - 90 % motor drop: the wheel falls back, truly, and the bicycle predicts the yaw that
      follows, so rho_b moves by the model's error only and the allowance grows by more."""
    yaw = _fault_and_clean("yaw-rate-bias", 2.8, speed, "slalom")
    assert np.array_equal(yaw[0], yaw[1]) and yaw[3] > 0.04  # 2.8 deg/s = 0.049 rad/s
    for maneuver in ("slalom", "constant-radius"):
        _, _, d_allow, d_rho_b = _fault_and_clean("steer-angle-bias", 1.0, speed, maneuver)
        assert d_rho_b > 0.01 and d_allow < SHARE * d_rho_b, (maneuver, d_allow, d_rho_b)
    _, _, d_allow, d_rho_b = _fault_and_clean("motor-constant-drop", 0.9, speed, "constant-radius")
    assert d_allow > d_rho_b, (d_allow, d_rho_b)


@pytest.mark.slow
def test_a_90pct_motor_drop_is_not_read_as_the_steer_angle_sensor():
    """The two runs of the full `sbw-can evaluate` that named the steer-angle sensor for a
    90 % motor-constant drop (vehicle 1001 in a steady turn at 6.5 m/s, +-20 %; vehicle
    1019 in the slalom at 15 m/s, +-10 %), each vehicle calibrated on its own fault-free
    runs as evaluate does: with the allowance they are named the motor side or nothing;
    without it (the same design with model_share_b 0, refit) the steer-angle sensor, as
    in the report of 2026-12-20."""
    from sbw_can.sim import evaluate as ev
    from sbw_can.sim.campaign import calibration_for, current_flowing_onset, shipped_choice

    cases = [(1001, 0.2, 6.5, "constant-radius"), (1019, 0.1, 15.0, "slalom")]
    with_share, without = [], []
    for vehicle, mismatch, v, maneuver in cases:
        base = shipped_choice("shipped")
        for share, out in ((SHARE, with_share), (0.0, without)):
            choice = ev.vehicle_choices("shipped", 1.0, mismatch, [vehicle], ev.Plan.vehicle_seeds,
                                        base=replace(base, model_share_b=share))[vehicle]  # fmt: skip
            sc = ev._scenario("motor-constant-drop", 3.0, v, maneuver, vehicle, mismatch, 1.0)
            sc = replace(sc, onset_s=current_flowing_onset(sc, choice, vehicle - ev.FAULT_SEED, 20))
            out.append(run_scenario(sc, calibration_for(choice)).summary()["diagnosis"])
    assert set(with_share) <= {"MOTOR_OR_CURRENT_SENSOR", "FAULT_UNISOLATED", "NONE"}, with_share
    assert without == ["STEER_ANGLE_SENSOR", "STEER_ANGLE_SENSOR"], without


@pytest.mark.slow
def test_the_fault_free_alarm_of_the_full_evaluate_is_gone():
    """The one fault-free alarm of the full `sbw-can evaluate` of 2026-12-21 (vehicle 1004,
    run 2004, 2x sensor noise, +-10 %, 3.5 m/s lane change, the vehicle calibrated on its
    own runs): FAULT_UNISOLATED when the margin multiplied the fitted line alone, rho_b
    at 1.03 x its threshold. With the margin over the whole threshold, allowance included
    (firmware_model.batch.less_allowance), the drive passes with NONE."""
    from sbw_can.sim import evaluate as ev
    from sbw_can.sim.campaign import calibration_for

    vehicle, noise, mismatch, plan = 1004, 2.0, 0.1, ev.PLANS["full"]
    choice = ev.vehicle_choices("shipped", noise, mismatch, [vehicle], plan.vehicle_seeds)[vehicle]
    sc = replace(ev._scenario("none", 0.0, 3.5, "lane-change", ev.FAULT_FREE_SEED + 4, mismatch, noise),
                 duration_s=plan.fault_free_s, vehicle_seed=vehicle)  # fmt: skip
    tr = run_scenario(sc, calibration_for(choice)).trace
    act = tr.status == fm.Status.ACTIVE
    assert act.mean() > 0.9
    assert np.all(tr.diagnosis == fm.Diagnosis.NONE)
    assert np.all(np.abs(tr.structured[act, SC_RHOB]) < tr.structured[act, SC_THRB])
