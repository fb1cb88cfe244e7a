"""Isolation that does not guess: the signature rule, the structure of its residuals, and
campaigns in which it never names the wrong component."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import firmware_model as fm
from firmware_model.isolation import fits, signature_rule
from firmware_model.layout import C_MARGIN, C_OBS, C_SIGWIN, N_S, S_DIAG, SC_RHO3, SC_RHOB
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements, run_scenario

D = fm.Diagnosis
MARGIN, WINDOW = 2.0, 3


def rule_buffers():
    c = np.zeros(C_OBS)
    c[C_MARGIN], c[C_SIGWIN] = MARGIN, WINDOW
    return c, np.zeros(N_S)


def decide(steps):
    """steps: (zb, z3, z1, jump) per step -> the diagnosis after each."""
    c, s = rule_buffers()
    out = []
    for zb, z3, z1, jump in steps:
        if s[S_DIAG] == 0.0:
            signature_rule(c, s, zb, z3, z1, jump)
        out.append(D(int(s[S_DIAG])))
    return out


@pytest.mark.parametrize(
    ("z", "named"),
    [  # (zb, z3, z1): the residual the fault cannot enter stays below the others / margin
        ((1.5, 0.2, 3.0), D.STEER_ANGLE_SENSOR),
        ((4.0, 4.5, 0.1), D.YAW_RATE_SENSOR),
        ((0.3, 1.2, 1.4), D.MOTOR_OR_CURRENT_SENSOR),
    ],
)
def test_each_signature_names_its_component_at_once(z, named):
    assert decide([(*z, False)]) == [named]


def test_a_fit_within_the_margin_is_unisolated_when_the_window_closes():
    # all three cross: rho3 (steer's blind residual) at 1.2 is not below min(1.5, 2.0) / 2
    steps = [(1.5, 1.2, 2.0, False)] + [(0.5, 0.5, 0.5, False)] * WINDOW
    assert decide(steps) == [D.NONE] * WINDOW + [D.FAULT_UNISOLATED]


def test_one_residual_alone_names_nothing():
    # rho1 alone: a small steer-angle fault and a small actuator fault look alike
    steps = [(0.4, 0.3, 1.5, False)] * (WINDOW + 1)
    assert decide(steps)[-1] is D.FAULT_UNISOLATED


def test_evidence_may_complete_within_the_window():
    steps = [(0.2, 0.3, 1.5, False), (0.3, 0.4, 1.6, False), (1.2, 0.4, 1.7, False)]
    assert decide(steps) == [D.NONE, D.NONE, D.STEER_ANGLE_SENSOR]


def test_the_jump_shortcut_names_a_steer_step_only_with_rho3_quiet():
    assert decide([(0.3, 0.2, 2.0, True)]) == [D.STEER_ANGLE_SENSOR]
    assert decide([(1.2, 1.5, 2.0, True)]) == [D.NONE]  # rho3 too large: no shortcut (and no fit)
    assert decide([(0.3, 0.2, 2.0, False)]) == [D.NONE]  # no jump: waits for the yaw residual


@given(st.lists(st.floats(0.0, 50.0), min_size=3, max_size=3), st.floats(1.0001, 10.0))
def test_no_two_components_fit_at_once(p, margin):
    pb, p3, p1 = p
    fit = [fits(p3, pb, p1, margin), fits(p1, pb, p3, margin), fits(pb, p3, p1, margin)]
    assert sum(fit) <= 1


def _structured(cal, meas, **offset):
    """The core's structured residuals on measurements with an offset added to one input."""
    arrs = {
        "current_A": meas.current_A, "yaw_rate_rad_s": meas.yaw_rate_rad_s,
        "steer_angle_rad": meas.steer_angle_rad, "speed_m_s": meas.speed_m_s,
    }  # fmt: skip
    for name, x in offset.items():  # from the second step on: the core starts on the same values
        arrs[name] = arrs[name] + np.where(np.arange(arrs[name].size) > 0, x, 0.0)
    tr = fm.run(cal, fm.State(), **arrs, handwheel_angle_rad=meas.handwheel_rad)
    return tr


def test_rho3_takes_no_measured_steer_angle_and_rho_b_no_current():
    """The decoupling is structural: an offset on the measured steer angle leaves rho3,
    one on the current leaves the bicycle's rho_b, unchanged bit for bit."""
    cal = default_calibration("shipped")
    meas = measurements(Scenario(speed_m_s=15.0, duration_s=4.0, seed=3), cal.T_s_s)
    base = _structured(cal, meas)
    steer = _structured(cal, meas, steer_angle_rad=math.radians(1.0))
    current = _structured(cal, meas, current_A=5.0)
    assert np.array_equal(steer.structured[:, SC_RHO3], base.structured[:, SC_RHO3])
    assert np.abs(steer.structured[:, SC_RHOB] - base.structured[:, SC_RHOB]).max() > 1e-3
    assert np.array_equal(current.structured[:, SC_RHOB], base.structured[:, SC_RHOB])
    assert np.abs(current.structured[:, SC_RHO3] - base.structured[:, SC_RHO3]).max() > 1e-3


@pytest.mark.parametrize("speed", [3.5, 6.5, 15.0])
def test_a_steer_bias_below_the_detectable_is_never_the_motor(speed):
    """The issue's case: 0.5-0.95 deg steer-angle biases at low speed crossed rho1 only and
    the paper's rule named the motor. Named now the steer-angle sensor, or nothing."""
    cal = default_calibration("shipped")
    seen = set()
    for seed, magnitude in itertools.product(range(6), (0.5, 0.75, 0.95)):
        sc = Scenario(fault="steer-angle-bias", magnitude=magnitude, speed_m_s=speed, seed=seed,
                      onset_s=5.0 + 0.37 * seed, duration_s=9.0)  # fmt: skip
        seen.add(run_scenario(sc, cal).summary()["diagnosis"])
    assert seen <= {"STEER_ANGLE_SENSOR", "FAULT_UNISOLATED", "NONE"}, seen


def test_a_small_campaign_never_names_the_wrong_component(tmp_path):
    """Every sudden fault from half to three times the paper's size, three speeds, four
    seeds, on the shipped calibration: the right component, FAULT_UNISOLATED or nothing;
    and the paper's sizes are named (the targets' figures are scripts/targets.py's)."""
    from sbw_can.sim.evaluate import Plan, evaluate

    sudden = ("steer-angle-bias", "yaw-rate-bias", "current-sensor-bias", "motor-constant-drop")
    plan = Plan("test", sudden, (0.5, 1.0, 3.0), (6.5, 15.0, 30.0), ("slalom",), 4, (0.1,), (1.0,), 10.0, 1,
                variants=("shipped",), calibration="shipped")  # fmt: skip
    out = evaluate(plan)
    faulty = [o for o in out if o.fault != "none"]
    assert [o for o in faulty if o.wrong] == []
    assert not any(o.false_alarm for o in out)
    paper_size = [o for o in faulty if o.scale == 1.0 and o.fault in ("steer-angle-bias", "yaw-rate-bias")]
    assert all(o.correct for o in paper_size)
    # the report counts every run once: each confusion row sums to its fault's runs
    from sbw_can.sim.report import write_report

    s = write_report(out, plan, tmp_path, 1.0)
    confusion = s["variants"]["shipped"]["confusion"]
    for fault in sudden:
        assert sum(confusion[fault].values()) == sum(o.fault == fault for o in out)
    assert s["variants"]["shipped"]["wrong_component"] == 0
    text = (tmp_path / "report.md").read_text()
    assert "FAULT_UNISOLATED" in text and (tmp_path / "delays.png").stat().st_size > 10_000
    assert len((tmp_path / "runs.csv").read_text().splitlines()) == len(out) + 1
