"""The slow channel (firmware_model.drift): its estimator against first principles, the
structure of the offsets it estimates, its calibration, and a campaign of drifts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import firmware_model as fm
from firmware_model.layout import C_SL_THR, SLC_1, SLC_3, SLC_B, SLC_FLAG
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.campaign import calibration_for, shipped_choice
from sbw_can.sim.model import A_matrix
from sbw_can.sim.params import load_settings, load_vehicle
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements, run_scenario

ONSET_S = 2.0  # after the core's 1 s warm-up: every step from here on is ACTIVE


@pytest.fixture(scope="module")
def slow_cal():
    return default_calibration("shipped")


def _run(cal, meas, **offset):
    """The core on measurements with a step offset added to one input from ONSET_S on."""
    arrs = {
        "current_A": meas.current_A, "yaw_rate_rad_s": meas.yaw_rate_rad_s,
        "steer_angle_rad": meas.steer_angle_rad, "speed_m_s": meas.speed_m_s,
    }  # fmt: skip
    for name, x in offset.items():
        arrs[name] = arrs[name] + np.where(meas.t_s >= ONSET_S, x, 0.0)
    return fm.run(cal, fm.State(), **arrs, handwheel_angle_rad=meas.handwheel_rad)


def _ramp_in(alpha: float, n: int) -> np.ndarray:
    """An exponentially weighted mean's answer to a unit step, k = 0 .. n-1 steps after it:
    1 - (1 - alpha)^(k + 1)."""
    return 1.0 - (1.0 - alpha) ** (np.arange(n) + 1.0)


def test_a_yaw_rate_offset_enters_the_bicycle_offset_exactly(slow_cal):
    """rho_b = r_hat_b - r and the bicycle takes no yaw rate after its start: a yaw-rate
    offset b moves its raw residual by -b at every step, so the estimate's difference is
    the recursive least-squares (forgetting) answer to a step, -b (1 - (1 - alpha)^(k+1)),
    to rounding; and it converges to -b (5 time constants: within 1 %)."""
    meas = measurements(Scenario(speed_m_s=15.0, duration_s=24.0, seed=2), slow_cal.T_s_s)
    b = math.radians(2.0)
    base, off = _run(slow_cal, meas), _run(slow_cal, meas, yaw_rate_rad_s=b)
    after = meas.t_s >= ONSET_S
    diff = off.slow[after, SLC_B] - base.slow[after, SLC_B]
    np.testing.assert_allclose(diff, -b * _ramp_in(slow_cal.slow_alpha, int(after.sum())), atol=1e-12)
    assert abs(diff[-1] + b) < 0.01 * b


def test_a_steer_angle_offset_enters_rho1_exactly_and_rho3_not_at_all(slow_cal):
    """No observer takes the measured steer angle: an offset b on it moves the raw rho1 by
    -b and leaves rho3 bit for bit; the bicycle's offset converges to its steady yaw gain
    times b, the gain of eq. (1)-(2) at that speed, -(A_bb^-1 A_b,delta)_r."""
    v = 15.0
    meas = measurements(Scenario(speed_m_s=v, duration_s=24.0, seed=2, maneuver="straight"), slow_cal.T_s_s)
    b = math.radians(1.0)
    base, off = _run(slow_cal, meas), _run(slow_cal, meas, steer_angle_rad=b)
    after = meas.t_s >= ONSET_S
    d1 = off.slow[after, SLC_1] - base.slow[after, SLC_1]
    np.testing.assert_allclose(d1, -b * _ramp_in(slow_cal.slow_alpha, int(after.sum())), atol=1e-12)
    assert np.array_equal(off.slow[:, SLC_3], base.slow[:, SLC_3])
    A = A_matrix(load_vehicle(), v)
    gain = -np.linalg.solve(A[:2, :2], A[:2, 2])[1]  # steady yaw rate per rad of steer angle
    db = off.slow[-1, SLC_B] - base.slow[-1, SLC_B]
    assert db == pytest.approx(gain * b, rel=0.03)  # the speed sensor's noise moves A(V) a little


def test_a_current_offset_never_reaches_the_bicycle_offset(slow_cal):
    meas = measurements(Scenario(speed_m_s=15.0, duration_s=10.0, seed=2), slow_cal.T_s_s)
    base, off = _run(slow_cal, meas), _run(slow_cal, meas, current_A=5.0)
    assert np.array_equal(off.slow[:, SLC_B], base.slow[:, SLC_B])
    assert np.abs(off.slow[:, SLC_1] - base.slow[:, SLC_1]).max() > math.radians(0.05)


def test_without_a_slow_channel_the_core_is_unchanged():
    """The variant without one (`fast`) keeps its estimates zero."""
    fast = default_calibration("fast")
    assert fast.slow_alpha == 0.0
    tr = run_scenario(Scenario(fault="steer-angle-drift", speed_m_s=15.0, duration_s=12.0), fast).trace
    assert not tr.slow.any()


@pytest.mark.parametrize(
    ("fault", "expected", "speed", "least"),
    [
        ("steer-angle-drift", "STEER_ANGLE_SENSOR", 15.0, 8),
        ("steer-angle-drift", "STEER_ANGLE_SENSOR", 30.0, 8),
        ("yaw-rate-drift", "YAW_RATE_SENSOR", 15.0, 8),
        ("yaw-rate-drift", "YAW_RATE_SENSOR", 30.0, 8),
        ("current-sensor-drift", "MOTOR_OR_CURRENT_SENSOR", 6.5, 5),
        ("current-sensor-drift", "MOTOR_OR_CURRENT_SENSOR", 15.0, 8),
    ],
)
def test_drifts_at_the_issues_rates_are_named_slow_within_20_s(fault, expected, speed, least):
    """0.1 deg/s, 0.1 deg/s per s and 0.1 A/s from the onset, four seeds over the slalom
    and the lane change at +-10 % mismatch: every run names the faulty component or
    nothing (FAULT_UNISOLATED, NONE), and at least `least` of the 8 name it within 20 s,
    flagged slow (the fast thresholds name none of them: docs/isolation.md)."""
    cal = calibration_for(shipped_choice("shipped"))
    named = 0
    for seed in range(4):
        for maneuver in ("slalom", "lane-change"):
            sc = Scenario(fault=fault, onset_s=5.0 + 0.3 * seed, speed_m_s=speed, maneuver=maneuver,
                          duration_s=30.0, seed=1000 + seed)  # fmt: skip
            res = run_scenario(sc, cal)
            s = res.summary()
            assert s["diagnosis"] in (expected, "FAULT_UNISOLATED", "NONE"), (seed, maneuver, s["diagnosis"])
            if s["diagnosis"] == expected and s["detection_delay_s"] <= 20.0:
                named += 1
                assert res.trace.slow[-1, SLC_FLAG] == 1.0
    assert named >= least, named


def test_no_slow_diagnosis_in_fault_free_driving():
    """Fault-free runs of 60 s, the manoeuvre set at three speeds, seeds never used to set
    the slow schedule: no diagnosis at all."""
    cal = calibration_for(shipped_choice("shipped"))
    for speed in (6.5, 15.0, 30.0):
        for maneuver in ("slalom", "slalom-1hz", "lane-change", "constant-radius"):
            sc = Scenario(speed_m_s=speed, maneuver=maneuver, duration_s=60.0, seed=2003)
            assert run_scenario(sc, cal).summary()["diagnosis"] == "NONE", (speed, maneuver)


def test_the_slow_channel_needs_the_signature_rule_and_sane_constants():
    cal = default_calibration("shipped")
    with pytest.raises(ValueError, match="signature rule"):
        dataclasses.replace(cal, isolation="paper")
    with pytest.raises(ValueError, match="slow_alpha"):
        dataclasses.replace(cal, slow_alpha=1.5)
    with pytest.raises(ValueError, match="positive"):
        dataclasses.replace(cal, slow_threshold1_rad=(-1.0,) * cal.n_grid)
    with pytest.raises(ValueError, match="hold"):
        dataclasses.replace(cal, slow_gain3=(0.0,))


def test_a_slow_variant_without_its_schedule_is_refused_by_name():
    """A settings file with a slow channel and no [slow.<variant>] block: the programs
    refuse it and name the command that makes one; the fitting campaign runs it undecided."""
    from sbw_can.sim.design import choice_from_settings

    settings = load_settings()
    settings = {**settings, "slow": {}}
    with pytest.raises(ValueError, match=r"no \[slow\.shipped\] fit.*thresholds --write --variant shipped"):
        choice_from_settings(settings, "shipped")
    undecided = choice_from_settings(settings, "shipped", cusum_fit=False)
    assert undecided.slow_tau_s > 0 and undecided.slow_speeds_m_s == ()
    cal = calibration_for(undecided)
    assert math.isinf(cal.buffer[int(cal.buffer[C_SL_THR])])
