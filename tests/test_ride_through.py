"""The core rides over a stated gap of invalid inputs instead of re-initialising (issue 11).

Before, any invalid step (a lost, late or failing frame) restarted the 1 s warm-up, and a
fault that began in that second was absorbed by the re-initialised observers and never
diagnosed. Now the core predicts through up to `ride_through_steps` invalid steps (a
leaky budget) and re-initialises only beyond.
"""

import math
from dataclasses import replace

import numpy as np
import pytest

import firmware_model as fm
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.gaps import GAP_EVERY_S, fault_campaign, no_fault_campaign, with_gaps
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements


@pytest.fixture(scope="module")
def run(cal):
    sc = Scenario(fault="yaw-rate-bias", onset_s=3.0, duration_s=5.0, seed=7)
    meas = measurements(sc, cal.T_s_s)

    def go(starts, length, ride, settle=cal.settle_steps):
        c = replace(cal, ride_through_steps=ride, settle_steps=settle)
        return fm.run(c, fm.State(), *with_gaps(meas, np.array(starts, dtype=int), length))

    return go


def test_shipped_calibration_rides_over_one_step(cal):
    assert cal.ride_through_steps == round(0.005 / cal.T_s_s) == 1
    # the signature variant waits 20 ms after a gap (rho3's transient); the paper's rule none
    assert default_calibration("shipped").settle_steps == round(0.02 / cal.T_s_s) == 4
    assert default_calibration("paper-rule").settle_steps == 0


def test_a_gap_within_the_budget_costs_no_warm_up(run, cal):
    k = 2 * cal.warmup_steps
    tr = run([k], 1, ride=1)
    settle = cal.settle_steps  # decisions held off after the gap (the paper's rule: none)
    assert tr.status[k] == fm.Status.INPUT_INVALID
    assert np.all(tr.status[k + 1 : k + 1 + settle] == fm.Status.INIT)
    assert tr.status[k + 1 + settle] == fm.Status.ACTIVE
    assert np.all(tr.status[cal.warmup_steps + 1 : k] == fm.Status.ACTIVE)


def test_a_gap_beyond_the_budget_re_initialises(run, cal):
    k = 2 * cal.warmup_steps
    tr = run([k], 2, ride=1)
    assert list(tr.status[k : k + 2]) == [fm.Status.INPUT_INVALID] * 2
    assert np.all(tr.status[k + 2 : k + 2 + cal.warmup_steps] == fm.Status.INIT)


def test_the_budget_leaks_back_one_step_per_valid_step(run, cal):
    """Gaps of one step every other step use the budget up and never pay it back beyond."""
    k = 2 * cal.warmup_steps
    tr = run(list(range(k, k + 40, 2)), 1, ride=2, settle=0)
    assert np.all(tr.status[k + 1 : k + 40 : 2] == fm.Status.ACTIVE)


def test_a_gap_right_before_the_onset_no_longer_hides_the_fault(run, cal):
    """The issue's case: without ride-through the gap's re-initialisation absorbs the
    3 s yaw-rate fault; with it, the fault is isolated as without the gap."""
    onset = round(3.0 / cal.T_s_s)
    clean = run([], 0, ride=0)
    before = run([onset - 1], 1, ride=0)
    after = run([onset - 1], 1, ride=1)
    assert fm.Diagnosis(clean.diagnosis[-1]) is fm.Diagnosis.YAW_RATE_SENSOR
    assert fm.Diagnosis(before.diagnosis[-1]) is fm.Diagnosis.NONE
    assert fm.Diagnosis(after.diagnosis[-1]) is fm.Diagnosis.YAW_RATE_SENSOR


@pytest.mark.slow
def test_campaign_one_step_gaps_no_false_diagnosis_and_faults_still_isolated(cal):
    """Fault-free: 3 speeds x 4 manoeuvres x 2 seeds x 20 s, a one-step gap every 0.5 s on
    average: no diagnosis. Faults: 4 faults x 3 speeds x 2 seeds x 3 placements of the
    gap at the onset: isolated as often as without any gap, but for at most one run, and
    no wrong component that the same runs without gaps do not name (the motor-constant
    drop's misreadings at 6.5 m/s are the paper's rule's, docs/method.md). The shipped
    calibration as it is: riding through one step, waiting its own 20 ms after a gap."""
    nf = no_fault_campaign(1, 1, None, seeds=range(2))
    assert nf.runs == 24 and nf.gaps > 800 and nf.false_diagnoses == 0
    # each gap leaves the gap and the 20 ms wait after it undiagnosed (5 % at one gap per
    # 0.5 s); without ride-through, the 1 s warm-up: over 0.8
    assert nf.blind_fraction < 2 * (1 + cal.settle_steps) * cal.T_s_s / GAP_EVERY_S
    ref = fault_campaign(0, 0, 0, seeds=range(2))
    gap = fault_campaign(1, 1, None, seeds=range(2))
    assert sum(r.isolated for r in gap) >= sum(r.isolated for r in ref) - 1
    assert sum(r.wrong for r in gap) <= sum(r.wrong for r in ref)
    worst = max(r.worst_delay_s for r in gap if r.worst_delay_s is not None)
    assert worst <= max(r.worst_delay_s for r in ref if r.worst_delay_s is not None) + 0.010
    assert all(math.isfinite(r.worst_delay_s) for r in gap if r.worst_delay_s is not None)


@pytest.mark.parametrize("length", [1, 2, 4])
def test_after_a_gap_the_observers_stand_where_the_interpolated_samples_put_them(cal, length):
    """The lost samples' corrections restored (firmware_model.ride): a run with `length`
    steps of inputs lost (NaN) from step k, ridden through, and one with them replaced by
    the line between steps k-1 and k+length leave every observer and the bicycle model in
    the same state after step k+length, to rounding, since the models are linear. Without
    the restore the states differ by the missed corrections: what the residuals read as
    a transient after each gap."""
    from firmware_model.layout import DELTA, X1, X2, X3, XB

    cal = replace(cal, ride_through_steps=length)
    sc = Scenario(speed_m_s=15.0, maneuver="slalom", duration_s=3.0, seed=3)
    meas = measurements(sc, cal.T_s_s)
    cols = [meas.current_A, meas.yaw_rate_rad_s, meas.steer_angle_rad, meas.speed_m_s, meas.handwheel_rad]
    k, end = 2 * cal.warmup_steps + 37, 2 * cal.warmup_steps + 37 + length
    lost = [c.copy() for c in cols]
    line = [c.copy() for c in cols]
    for c_lost, c_line in zip(lost[:4], line[:4], strict=True):
        c_lost[k:end] = math.nan
        a = np.arange(1, length + 1) / (length + 1)
        c_line[k:end] = c_line[k - 1] + a * (c_line[end] - c_line[k - 1])
    line[3][k:end] = cols[3][k - 1]  # the gap's steps run at the last valid speed
    states = []
    for inputs in (lost, line):
        state = fm.State()
        for n in range(end + 1):
            fm.step(cal, state, *(float(c[n]) for c in inputs))
        states.append(state.s.copy())
    got, want = states
    for o in (X1, X2, X3):
        assert np.allclose(got[o : o + 4], want[o : o + 4], rtol=0, atol=1e-12), o
    assert np.allclose(got[XB : XB + 2], want[XB : XB + 2], rtol=0, atol=1e-12)
    assert abs(want[X3 + DELTA]) > 1e-4  # a live state, not zeros
