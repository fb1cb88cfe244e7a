"""The bus contract: dbc/sbw.dbc as cantools reads it."""

from pathlib import Path

import cantools
import pytest

import firmware_model as fm
from sbw_can.bus.contract import REQUIRED, bus_load, frame_bits, load_contract
from sbw_can.diag.supervisor import Mode
from sbw_can.sim.emulator import INPUTS, emulator_load

DBC = Path(__file__).parent.parent / "dbc" / "sbw.dbc"


def test_cantools_loads_every_name_of_the_contract():
    db = cantools.database.load_file(str(DBC), strict=True)
    for name, signals in REQUIRED.items():
        msg = db.get_message_by_name(name)
        assert msg.length == 8 and not msg.is_extended_frame
        assert {*signals, "CRC", "Counter"} <= {s.name for s in msg.signals}
        assert msg.cycle_time
    cycles = {m.name: m.cycle_time for m in db.messages}
    assert cycles == {
        "SBW_DriverCmd": 10,
        "SBW_Actuator": 5,
        "ESC_Yaw": 10,
        "ESC_Speed": 20,
        "DIAG_FaultStatus": 5,
        "DIAG_Residuals": 5,
        "SUP_State": 10,
        "DIAG_FreshnessSync": 1000,
        "SUP_FreshnessSync": 1000,
    }
    senders = {m.name: m.senders for m in db.messages}
    assert senders["DIAG_FaultStatus"] == ["DIAG_MON"] and senders["SUP_State"] == ["SUPERVISOR"]


def test_bundled_copy_is_the_contract(contract):
    assert contract.path.resolve() == DBC.resolve()


def test_value_tables_equal_the_enums(contract):
    assert contract.choices("DIAG_FaultStatus", "Diagnosis") == {d.value: d.name for d in fm.Diagnosis}
    assert contract.choices("DIAG_FaultStatus", "MonitorState") == {s.value: s.name for s in fm.Status}
    assert contract.choices("SUP_State", "Mode") == {m.value: m.name for m in Mode}


def test_resolutions_do_not_limit_the_diagnosis(contract):
    assert contract.lsb("SBW_Actuator", "SteerAngle") <= 0.005
    assert contract.lsb("ESC_Yaw", "YawRate") <= 0.01  # against a 2.8 deg/s fault
    assert contract.lsb("SBW_Actuator", "MotorCurrent") <= 0.01
    assert contract.lsb("DIAG_Residuals", "Residual1") <= 0.001


def test_frame_bits_from_first_principles():
    # SOF 1, ID 11, RTR/IDE/r0 3, DLC 4, data 64, CRC 15, delimiters/ACK/EOF 1+2+7, IFS 3 = 111
    assert frame_bits(8, worst_case=False) == 111
    assert frame_bits(8, worst_case=True) == 111 + (34 + 64 - 1) // 4 == 135


def test_emulator_bus_load_under_40_percent(contract):
    rows = bus_load(contract, INPUTS)
    assert sum(r[1] for r in rows) == pytest.approx(450.0)  # frames/s: 200 + 100 + 100 + 50
    assert emulator_load(contract) == pytest.approx(450 * 135 / 500_000)
    assert emulator_load(contract) <= 0.40


def test_secoc_fields_where_the_sealer_writes_them(tmp_path):
    """Profile 1's 8 + 24 bits in bytes 4..7 of both secured frames: a DBC that moves them
    is refused, as the sealer writes bytes, not signals."""
    text = DBC.read_text()
    assert text.count("SG_ Authenticator : 47|24@0+") == 4 and text.count("SG_ Freshness : 32|8@1+") == 2
    bad = tmp_path / "bad.dbc"
    bad.write_text(text.replace("SG_ Freshness : 32|8@1+", "SG_ Freshness : 24|8@1+", 1))
    with pytest.raises(ValueError, match="Freshness must be at"):
        load_contract(bad)


def test_broken_dbc_is_refused_with_reasons(tmp_path):
    text = DBC.read_text().replace("BO_ 208 ESC_Speed", "BO_ 208 ESC_Velocity")
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(ValueError, match="ESC_Speed missing"):
        load_contract(bad)
    with pytest.raises(ValueError, match="cannot load DBC"):
        load_contract(tmp_path / "absent.dbc")
