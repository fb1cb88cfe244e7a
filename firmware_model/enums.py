"""The core's outputs as plain enums (no numba), for programs that only read them."""

from enum import IntEnum


class Diagnosis(IntEnum):
    """Isolated fault, as the DBC's `Diagnosis` value table."""

    NONE = 0
    STEER_ANGLE_SENSOR = 1
    YAW_RATE_SENSOR = 2
    MOTOR_OR_CURRENT_SENSOR = 3
    # Detected, but no component's signature fits better than every other's by the
    # calibration's margin: the monitor does not guess (firmware_model.isolation).
    FAULT_UNISOLATED = 4

    @property
    def names_component(self) -> bool:
        """A component named (neither NONE nor FAULT_UNISOLATED)."""
        return self not in (Diagnosis.NONE, Diagnosis.FAULT_UNISOLATED)


class Status(IntEnum):
    """Core status, as the DBC's `MonitorState` value table."""

    INIT = 0  # observers and filters settling after start or re-initialisation
    ACTIVE = 1
    SUSPENDED = 2  # speed outside the calibrated range: no diagnosis
    INPUT_INVALID = 3  # a non-finite input: no diagnosis, re-initialise on recovery
