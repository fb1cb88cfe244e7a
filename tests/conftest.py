from types import SimpleNamespace

import pytest

from sbw_can.bus.contract import load_contract
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.params import load_vehicle


@pytest.fixture(scope="session")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="session")
def cal():
    return default_calibration()


@pytest.fixture(scope="session")
def paper_cal():
    return default_calibration("paper")


@pytest.fixture(scope="session")
def contract():
    """The bundled DBC, as cantools reads it."""
    return load_contract()


@pytest.fixture(scope="session")
def layout(contract):
    """The bundled DBC compiled for the codec and the engine."""
    return contract.layout


@pytest.fixture(scope="session")
def ids(contract):
    """Frame identifiers by message: ids.actuator, ids.yaw, ids.speed, ids.driver, ids.diag, ids.sup."""
    names = {
        "actuator": "SBW_Actuator",
        "yaw": "ESC_Yaw",
        "speed": "ESC_Speed",
        "driver": "SBW_DriverCmd",
        "diag": "DIAG_FaultStatus",
        "sup": "SUP_State",
    }
    return SimpleNamespace(**{k: contract.message(v).frame_id for k, v in names.items()})
