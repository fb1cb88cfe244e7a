"""The bus contract: dbc/sbw.dbc, read with cantools. Names, cycle times, resolutions.

Nothing here restates the contract: the code asks the DBC. What is fixed in code is
the list of names the tools rely on, checked when the DBC is loaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import cantools
import cantools.database

# Names other tools rely on (issue: the contract); a DBC without them is refused.
REQUIRED = {
    "SBW_DriverCmd": ("HandwheelAngle",),
    "SBW_Actuator": ("SteerAngle", "MotorCurrent"),
    "ESC_Yaw": ("YawRate", "LatAccel"),
    "ESC_Speed": ("VehicleSpeed",),
    "DIAG_FaultStatus": ("Residual1", "Residual2", "Diagnosis", "MonitorState"),
    "SUP_State": ("Mode",),
}
INPUTS = ("SBW_Actuator", "SBW_DriverCmd", "ESC_Yaw", "ESC_Speed")  # what the monitor reads
TIMEOUT_CYCLES = 10  # a message is stale after 10 of its cycle times


def bundled_dbc() -> Path:
    return Path(str(resources.files("sbw_can").joinpath("data", "sbw.dbc")))


@dataclass(frozen=True)
class Contract:
    """The loaded DBC and what the programs need from it."""

    db: cantools.database.can.Database
    path: Path

    def message(self, name: str) -> cantools.database.can.Message:
        return self.db.get_message_by_name(name)

    def cycle_s(self, name: str) -> float:
        return self.message(name).cycle_time / 1000.0

    def timeout_s(self, name: str) -> float:
        return TIMEOUT_CYCLES * self.cycle_s(name)

    def lsb(self, message: str, signal: str) -> float:
        return float(self.message(message).get_signal_by_name(signal).scale)

    def choices(self, message: str, signal: str) -> dict[int, str]:
        sig = self.message(message).get_signal_by_name(signal)
        return {int(k): str(v) for k, v in (sig.choices or {}).items()}

    @cached_property
    def by_id(self) -> dict[int, cantools.database.can.Message]:
        return {m.frame_id: m for m in self.db.messages}

    @cached_property
    def layout(self):  # -> sbw_can.bus.wire.Layout (imported late: wire needs this module)
        """The messages as arrays for the compiled codec."""
        from sbw_can.bus.wire import compile_layout

        return compile_layout(self)

    @property
    def bitrate(self) -> int:
        attrs = self.db.dbc.attributes if self.db.dbc else {}
        return int(attrs["Baudrate"].value) if "Baudrate" in attrs else 500_000


def load_contract(path: Path | str | None = None) -> Contract:
    """Load and check the DBC (`None`: the bundled dbc/sbw.dbc). Raises ValueError."""
    p = Path(path) if path is not None else bundled_dbc()
    try:
        db = cantools.database.load_file(str(p), database_format="dbc", strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as exc:
        raise ValueError(f"cannot load DBC {p}: {exc}") from exc
    problems = []
    for name, signals in REQUIRED.items():
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            problems.append(f"message {name} missing")
            continue
        have = {s.name for s in msg.signals}
        for sig in (*signals, "CRC", "Counter"):
            if sig not in have:
                problems.append(f"{name}.{sig} missing")
        if not msg.cycle_time:
            problems.append(f"{name} has no GenMsgCycleTime")
        if msg.length != 8 or msg.is_extended_frame:
            problems.append(f"{name} must be an 8-byte frame with an 11-bit identifier")
        else:
            crc, counter = msg.get_signal_by_name("CRC"), msg.get_signal_by_name("Counter")
            if (crc.start, crc.length, counter.start, counter.length) != (0, 8, 8, 4):
                problems.append(f"{name}: E2E Profile 1 needs CRC in byte 0 and Counter in bits 8-11")
    if problems:
        raise ValueError(f"DBC {p} breaks the contract: " + "; ".join(problems))
    return Contract(db, p)


def frame_bits(dlc: int, worst_case: bool) -> int:
    """Bits on the wire of a classic CAN data frame with an 11-bit ID (incl. 3-bit IFS).

    44 + 8 dlc bits of fields, 3 of interframe space; the 34 + 8 dlc bits from SOF to
    the CRC are subject to stuffing, at worst one stuff bit per 4 after the first.
    """
    bits = 47 + 8 * dlc
    if worst_case:
        bits += (34 + 8 * dlc - 1) // 4
    return bits


def bus_load(contract: Contract, names: tuple[str, ...]) -> list[tuple[str, float, int, float, float]]:
    """Per message: (name, frames/s, dlc, load nominal, load worst case) as fractions of the bitrate."""
    rows = []
    for name in names:
        msg = contract.message(name)
        rate = 1.0 / contract.cycle_s(name)
        rows.append(
            (
                name,
                rate,
                msg.length,
                rate * frame_bits(msg.length, False) / contract.bitrate,
                rate * frame_bits(msg.length, True) / contract.bitrate,
            )
        )
    return rows
