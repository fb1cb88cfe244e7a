"""Vehicle and design files: bad input is a clear error, never a silent default."""

import math

import pytest

from sbw_can.sim.design import DesignChoice, choice_from_settings, design
from sbw_can.sim.params import load_settings, load_vehicle


def test_bundled_vehicle_is_plausible(vehicle):
    assert vehicle.wheelbase_m == pytest.approx(2.655, abs=0.01)  # C5 wheelbase
    assert 0 < vehicle.understeer_rad_m_s2 < math.radians(0.25)  # mildly understeering, < 2.5 deg/g
    assert 5.0 < vehicle.torque_per_amp_N_m_A < 20.0


def test_malformed_toml_names_the_file(tmp_path):
    bad = tmp_path / "v.toml"
    bad.write_text("[vehicle\nm_kg = 1")
    with pytest.raises(ValueError, match=r"v\.toml"):
        load_vehicle(bad)


def test_missing_and_unknown_parameters_are_listed(tmp_path):
    f = tmp_path / "v.toml"
    f.write_text("[vehicle]\nm_kg = 1600.0\nwheels = 4\n")
    with pytest.raises(ValueError, match=r"missing .*C_af_N_rad.*unknown \['wheels'\]"):
        load_vehicle(f)


def test_non_positive_parameter_rejected(tmp_path, vehicle):
    from dataclasses import asdict

    lines = ["[vehicle]"] + [f"{k} = {v!r}" for k, v in asdict(vehicle).items()]
    f = tmp_path / "v.toml"
    f.write_text("\n".join(lines).replace("m_kg = 1650.0", "m_kg = -1.0"))
    with pytest.raises(ValueError, match="m_kg"):
        load_vehicle(f)


def test_settings_missing_section_is_clear():
    settings = load_settings()
    del settings["thresholds"]["paper"]
    with pytest.raises(ValueError, match="paper"):
        choice_from_settings(settings, "paper")


def test_threshold_schedule_lengths_must_agree(vehicle):
    with pytest.raises(ValueError, match="equal length"):
        design(vehicle, DesignChoice(threshold_speeds_m_s=(5.0, 10.0, 20.0)))


def test_every_variant_designs(vehicle):
    for variant in load_settings()["variant"]:
        cal = design(vehicle, choice_from_settings(load_settings(), variant))
        assert cal.variant == variant and len(cal.obs1) == cal.n_grid
