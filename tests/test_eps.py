"""Electric power steering: the model with the driver's torque as its second input, and the
EPS truth plant (issue 14)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

import firmware_model as fm
from firmware_model.layout import SC_RHO3
from sbw_can.sim import eps
from sbw_can.sim.design import choice_from_settings, design, kalman_L
from sbw_can.sim.model import A_matrix, B_matrix, C
from sbw_can.sim.params import bundled_vehicle_path, load_settings, load_vehicle
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements, run_scenario

EPS_FILE = bundled_vehicle_path("eps")
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def eps_vehicle():
    return load_vehicle(EPS_FILE)


@pytest.fixture(scope="module")
def cals(eps_vehicle):
    """The EPS file's calibration with two inputs, and the same file with no column (one)."""
    choice = choice_from_settings(load_settings(), "shipped")
    return design(eps_vehicle, choice), design(dataclasses.replace(eps_vehicle, r_c=0.0), choice)


def _traces_equal(a: fm.Trace, b: fm.Trace) -> None:
    for f in dataclasses.fields(fm.Trace):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f.name)


def test_the_driver_torque_is_a_second_column_of_B_parallel_to_the_current(eps_vehicle):
    """Eq. (3) with the column: J_w delta'' = k i + r_c tau_d - ..., so B = [B_i, B_t] with
    B_t = (r_c / k) B_i, and the exact ZOH of both columns keeps that ratio."""
    p = eps_vehicle
    B = B_matrix(p)
    assert B.shape == (4, 2)
    kappa = p.r_c / p.torque_per_amp_N_m_A
    np.testing.assert_allclose(B[:, 1], kappa * B[:, 0], rtol=1e-15)
    A = A_matrix(p, 15.0)
    L = kalman_L(A, B, 1e-4)
    F, T = A + L @ C, 0.005
    M = np.zeros((6, 6))
    M[:4, :4], M[:4, 4:] = F, B
    E = scipy.linalg.expm(M * T)
    np.testing.assert_allclose(E[:4, 5], kappa * E[:4, 4], rtol=1e-12, atol=1e-18)
    # process noise through the current's column alone: the gain is the one-input model's
    np.testing.assert_array_equal(L, kalman_L(A, B[:, :1], 1e-4))


def test_two_input_model_reduces_to_the_one_input_model_bit_for_bit(cals, eps_vehicle):
    """With no driver torque (zero) the two-input calibration gives the one-input outputs,
    bit for bit; its observer tables are the one-input design's; the one-input core ignores
    whatever torque it is handed. (scripts/golden.py: the command line's outputs of the
    steer-by-wire model, byte for byte as before the second input.)"""
    two, one = cals
    assert one.driver_effort_per_N_m == 0.0
    assert two.driver_effort_per_N_m == pytest.approx(eps_vehicle.r_c / eps_vehicle.torque_per_amp_N_m_A)
    assert two.twist_rad_per_N_m == pytest.approx(1.0 / (eps_vehicle.k_tb_N_m_rad * eps_vehicle.r_c))
    assert dataclasses.replace(two, driver_effort_per_N_m=0.0, twist_rad_per_N_m=0.0) == one
    meas = measurements(Scenario(maneuver="lane-change", speed_m_s=15.0, seed=3), 0.005, eps_vehicle)
    i, r, d, v, hw, tq = meas.core_inputs()
    base = fm.run(one, fm.State(), i, r, d, v, hw)
    _traces_equal(fm.run(two, fm.State(), i, r, d, v, hw, np.zeros_like(tq)), base)
    _traces_equal(fm.run(one, fm.State(), i, r, d, v, hw, tq), base)
    # the torque enters as the effort i + kappa tau_d, as one column of B would carry it, and
    # the column sensor's angle loses the torsion bar's twist, tau_d / (k_tb r_c)
    kappa, twist = two.driver_effort_per_N_m, two.twist_rad_per_N_m
    _traces_equal(
        fm.run(two, fm.State(), i, r, d, v, hw, tq),
        fm.run(one, fm.State(), i + kappa * tq, r, d - twist * tq, v, hw),
    )


def test_a_missing_driver_torque_is_an_invalid_input_of_the_two_input_core(cals):
    two, _ = cals
    state = fm.State()
    for _ in range(3):
        *_, status = fm.step(two, state, 1.0, 0.0, 0.0, 15.0, math.nan, math.nan)
    assert status == fm.Status.INPUT_INVALID
    *_, status = fm.step(two, state, 1.0, 0.0, 0.0, 15.0, math.nan, 0.5)
    assert status == fm.Status.INIT


def test_eps_plant_holds_the_road_wheels_against_the_aligning_torque(eps_vehicle):
    """In a steady turn, first principles: the controller's current is its boost of the
    sensed torque; the driver's and the assist's torque at the road wheels,
    r_c (1 + boost) tau_d, carry the aligning torque (t_p + t_m) F_f less the pneumatic
    trail's fall with the tyre's saturation, F_f = m a_y b / L; the column sensor above the
    torsion bar reads the road wheels plus its twist tau_d / (k_tb r_c)."""
    p = eps_vehicle
    V = 15.0
    sc = Scenario(maneuver="constant-radius", speed_m_s=V, duration_s=8.0, mismatch=0.0, seed=2)
    meas = measurements(sc, 0.005, p)
    steady = meas.t_s > 6.0
    tq = meas.driver_torque_N_m[steady].mean()
    i = meas.current_A[steady].mean()
    per_amp = p.r_p * p.r_g * p.eta * p.k_m_N_m_A
    assert i == pytest.approx(eps.boost(p, V) * tq / per_amp, rel=0.02)
    ay = meas.lat_accel_m_s2[steady].mean()
    F_f = p.m_kg * ay * p.b_m / p.wheelbase_m
    held = p.r_c * (1.0 + eps.boost(p, V)) * tq
    assert p.t_m_m * F_f < held < (p.t_p_m + p.t_m_m) * F_f
    assert held == pytest.approx((p.t_p_m + p.t_m_m) * F_f, rel=0.15)
    twist = meas.steer_angle_rad[steady] - meas.true_state[steady, 2]
    assert twist.mean() == pytest.approx(tq / (p.k_tb_N_m_rad * p.r_c), rel=0.1)


@pytest.mark.parametrize("fault", ["steer-angle-bias", "yaw-rate-bias"])
def test_eps_sensor_faults_are_named_over_seeds_speeds_and_manoeuvres(fault, cals, eps_vehicle):
    two, _ = cals
    expected = {"steer-angle-bias": "STEER_ANGLE_SENSOR", "yaw-rate-bias": "YAW_RATE_SENSOR"}[fault]
    named = []
    for seed in range(3):
        for V in (15.0, 30.0):
            for man in ("slalom", "lane-change"):
                sc = Scenario(fault=fault, speed_m_s=V, maneuver=man, seed=100 + seed)
                s = run_scenario(sc, two, eps_vehicle).summary()
                assert not s["false_alarm"]
                named.append(s["diagnosis"])
    assert named == [expected] * len(named)


@pytest.mark.parametrize("fault", ["current-sensor-bias", "motor-constant-drop", "driver-torque-bias"])
def test_eps_actuator_side_faults_never_name_a_sensor(fault, cals, eps_vehicle):
    """The effort's report, the assist motor and the torque sensor are the model's inputs:
    a fault in any is named on the actuator side or not at all, never as a sensor's."""
    two, _ = cals
    seen = set()
    for seed in range(2):
        for V in (15.0, 30.0):
            for man in ("slalom", "lane-change"):
                sc = Scenario(fault=fault, speed_m_s=V, maneuver=man, seed=200 + seed)
                s = run_scenario(sc, two, eps_vehicle).summary()
                assert not s["false_alarm"]
                seen.add(s["diagnosis"])
    assert seen <= {"NONE", "FAULT_UNISOLATED", "MOTOR_OR_CURRENT_SENSOR"}
    assert "MOTOR_OR_CURRENT_SENSOR" in seen


def test_the_steer_by_wire_plant_refuses_a_torque_sensor_fault():
    with pytest.raises(ValueError, match="EPS"):
        measurements(Scenario(fault="driver-torque-bias"), 0.005)


def _ford_profile(tmp_path: Path, vehicle: Path, driver_torque: bool) -> Path:
    text = (REPO / "profiles" / "ford-fusion-2017.toml").read_text()
    dbc = (REPO / "profiles" / "../../shared/reallogs/dbc/ford_fusion_2017_veloz_subset.dbc").resolve()
    text = text.replace(
        'dbc = "../../shared/reallogs/dbc/ford_fusion_2017_veloz_subset.dbc"', f'dbc = "{dbc}"'
    )
    text = text.replace('vehicle = "ford-fusion-2017-vehicle.toml"', f'vehicle = "{vehicle}"')
    if not driver_torque:  # the profile maps the column torque: take it and its message out
        for table in ("[driver_torque]", "[messages.EPAS_INFO]"):
            start = text.index(table)
            end = text.find("\n\n", start)
            text = text[:start] + (text[end + 2 :] if end >= 0 else "")
    path = tmp_path / "ford.toml"
    path.write_text(text)
    return path


@pytest.mark.skipif(not (REPO.parent / "shared" / "reallogs").is_dir(), reason="no ../shared/reallogs")
def test_the_profile_and_the_vehicle_file_agree_on_the_column(tmp_path):
    from sbw_can.bus.profile import load_profile
    from sbw_can.cli.vehicle import not_diagnosed_reason

    corvette = bundled_vehicle_path("sbw")
    why = not_diagnosed_reason(load_profile(_ford_profile(tmp_path, corvette, True)))
    assert why is not None and "r_c = 0" in why
    why = not_diagnosed_reason(load_profile(_ford_profile(tmp_path, EPS_FILE, False)))
    assert why is not None and "[driver_torque]" in why


def test_an_eps_run_in_pieces_is_the_run_whole(eps_vehicle):
    """As the steer-by-wire plant's: the torque sensor's generator and the truth carry over."""
    from sbw_can.sim.stream import PlantStream
    from tests.test_stream import assert_same, joined

    sc = Scenario(fault="driver-torque-bias", onset_s=3.0, duration_s=7.3, seed=5, maneuver="lane-change")
    whole = measurements(sc, 0.005, eps_vehicle)
    assert_same(joined(list(PlantStream(sc, 0.005, eps_vehicle).pieces(200))), whole)
    assert np.isfinite(whole.driver_torque_N_m).all()


def test_an_eps_log_replays_through_the_engine_with_the_drivers_torque(tmp_path, eps_vehicle):
    """The bus path: the EPS plant's frames in profiles/eps.toml (the torque on
    SBW_DriverCmd), replayed by the compiled engine, which reads the torque as the core's
    second input in N m: its residuals are the simulation's on the same measurements (to
    1e-3 deg; the torque's 0.001 N m on the bus against 0.0625 N m of the sensor; leaving
    the torque out moves rho1 by 0.17 deg), the steer-angle bias is named at its onset,
    and the log without the torque's frames never runs (INPUT_INVALID: a mapped input is
    missing)."""
    from sbw_can.bus.profile import load_profile
    from sbw_can.cli.vehicle import spec_of
    from sbw_can.diag.replay import replay
    from sbw_can.sim.calibration import default_calibration
    from sbw_can.sim.emulator import write_log

    profile = load_profile(REPO / "profiles" / "eps.toml")
    sc = Scenario(
        fault="steer-angle-bias", onset_s=3.0, duration_s=5.0, speed_m_s=15.0, maneuver="lane-change"
    )
    log = tmp_path / "eps.log"
    cal = default_calibration(None, profile.vehicle_path, profile.step_s)
    assert cal.driver_effort_per_N_m > 0
    meas = measurements(sc, profile.step_s, eps_vehicle)
    write_log(meas, profile.layout(), profile.step_s, log, profile=profile)
    _, _, trace = replay(log, cal, profile.layout(), keep=True, spec=spec_of(profile))
    sim = fm.run(cal, fm.State(), *meas.core_inputs())
    sim_deg = np.degrees(np.column_stack([sim.rho_f_rad, sim.structured[:, SC_RHO3]]))
    np.testing.assert_allclose(trace.rho_deg[:, :3], sim_deg, rtol=0, atol=1e-3)
    named = np.flatnonzero(trace.diagnosis != 0)
    assert fm.Diagnosis(int(trace.diagnosis[-1])) == fm.Diagnosis.STEER_ANGLE_SENSOR
    assert 3.0 <= trace.t_s[named[0]] <= 3.0 + 0.020
    driver_id = f"{profile.messages['SBW_DriverCmd'].frame_id:03X}#"
    without = tmp_path / "no-torque.log"
    without.write_text("".join(line for line in log.read_text().splitlines(True) if driver_id not in line))
    _, _, trace = replay(without, cal, profile.layout(), keep=True, spec=spec_of(profile))
    assert set(trace.status.tolist()) == {fm.Status.INPUT_INVALID}
