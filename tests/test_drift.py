"""The plant's slow faults (issue 13): each sudden fault's ramp from its onset, checked
against first principles on the truth plant's own outputs."""

from __future__ import annotations

import numpy as np
import pytest

from sbw_can.sim.scenario import DEFAULT_MAGNITUDE, DRIFTS, FAULT_UNITS, Scenario
from sbw_can.sim.simulate import measurements

T_S = 0.005


def run(fault: str, rate: float, onset: float = 2.0, duration: float = 8.0):
    sc = Scenario(fault=fault, magnitude=rate, onset_s=onset, duration_s=duration, speed_m_s=15.0, seed=3)
    return measurements(sc, T_S)


def test_every_drift_has_a_rate_unit_and_default():
    for drift, sudden in DRIFTS.items():
        assert FAULT_UNITS[drift].endswith(("/s", "per s", "per minute"))
        assert DEFAULT_MAGNITUDE[drift] > 0 and sudden in DEFAULT_MAGNITUDE


def test_a_steer_angle_drift_grows_in_the_reported_angle_only():
    """The sensor reports the true angle plus rate x (t - onset): the mean of reported
    minus true over each second follows the ramp (noise 0.01 deg rms, LSB 0.01 deg)."""
    rate = 0.2  # deg/s
    m = run("steer-angle-drift", rate)
    err = np.degrees(m.steer_angle_rad - m.true_state[:, 2])
    for second in range(1, 8):
        w = (m.t_s >= second) & (m.t_s < second + 1)
        expected = rate * max(0.0, second + 0.5 - 2.0) if second >= 2 else 0.0
        assert err[w].mean() == pytest.approx(expected, abs=0.006)


def test_a_current_sensor_drift_adds_its_ramp_to_the_reported_current():
    clean, drift = run("none", 0.0), run("current-sensor-drift", 1.0)
    assert np.array_equal(clean.true_current_A, drift.true_current_A)  # the motor is not touched
    added = drift.current_A - clean.current_A
    after = clean.t_s >= 2.5
    expected = np.clip(clean.t_s - 2.0, 0.0, None)
    # the actuator frame's sample-and-hold (5 ms) and the current's LSB
    assert np.abs(added[after] - expected[after]).max() <= 1.0 * 0.005 + 0.02


def test_a_motor_fading_to_nothing_stops_following_the_command():
    """At 60 % a minute the motor keeps 70 % of its strength 30 s after the onset, and the
    controller asks more current for the same steering; at 600 %/min it has none 10 s on
    and the wheels no longer follow the handwheel."""
    clean = run("none", 0.0, duration=40.0)
    fade = run("motor-constant-fade", 0.6, onset=2.0, duration=40.0)
    before = clean.t_s < 2.0
    assert np.array_equal(clean.true_current_A[before], fade.true_current_A[before])
    late = clean.t_s >= 30.0
    assert np.abs(fade.true_current_A[late]).mean() > 1.2 * np.abs(clean.true_current_A[late]).mean()
    dead = run("motor-constant-fade", 6.0, onset=2.0, duration=20.0)
    w = clean.t_s[: dead.t_s.size] >= 12.0
    swing = np.abs(dead.true_state[w, 2]).max()
    assert swing < 0.02 * np.abs(clean.true_state[: dead.t_s.size][w, 2]).max()
