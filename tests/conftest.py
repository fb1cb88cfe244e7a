import pytest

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
