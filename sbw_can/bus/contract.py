"""The bus contract: dbc/sbw.dbc, read with cantools. Names, cycle times, resolutions.

Nothing here restates the contract: the code asks the DBC. What is fixed in code is
the list of names the tools rely on, checked when the DBC is loaded.

The monitor side needs only the DBC's compiled `Layout`; `load_layout` keeps it in the
disk cache under a hash of the DBC's bytes, so that a program that has read a DBC once
starts without cantools (its import and the parse are a fifth of a replay's start-up).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sbw_can._cache import cache_dir, source_hash, store
from sbw_can.bus.wire import TIMEOUT_CYCLES, Layout, compile_layout

if TYPE_CHECKING:
    import cantools.database

# Names other tools rely on (issue: the contract); a DBC without them is refused.
REQUIRED = {
    "SBW_DriverCmd": ("HandwheelAngle",),
    "SBW_Actuator": ("SteerAngle", "MotorCurrent"),
    "ESC_Yaw": ("YawRate", "LatAccel"),
    "ESC_Speed": ("VehicleSpeed",),
    "DIAG_FaultStatus": ("Diagnosis", "MonitorState", "Freshness", "Authenticator"),
    "DIAG_Residuals": ("Residual1", "Residual2"),
    "SUP_State": ("Mode", "Freshness", "Authenticator"),
}
# Where the sealer writes (sbw_can.bus.secoc): (start, length, byte order) in cantools' numbering
SECOC_BITS = {
    "Freshness": (32, 8, "little_endian"),
    "Authenticator": (47, 24, "big_endian"),
    "FreshnessValue": (0, 40, "little_endian"),
}
# The links' sync frames (sbw_can.bus.secoc): no E2E header, their MAC guards them
SYNC = {
    "DIAG_FreshnessSync": ("FreshnessValue", "Authenticator"),
    "SUP_FreshnessSync": ("FreshnessValue", "Authenticator"),
}
# What the monitor reads (and the emulator sends), in the order of the engine's inputs:
# the steps follow the first's frames, the core's values come from the first three.
INPUTS = ("SBW_Actuator", "ESC_Yaw", "ESC_Speed", "SBW_DriverCmd")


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

        return compile_layout(self)

    @property
    def bitrate(self) -> int:
        attrs = self.db.dbc.attributes if self.db.dbc else {}
        return int(attrs["Baudrate"].value) if "Baudrate" in attrs else 500_000


def load_contract(path: Path | str | None = None) -> Contract:
    """Load and check the DBC (`None`: the bundled dbc/sbw.dbc). Raises ValueError."""
    import cantools.database

    p = Path(path) if path is not None else bundled_dbc()
    try:
        db = cantools.database.load_file(str(p), database_format="dbc", strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as exc:
        raise ValueError(f"cannot load DBC {p}: {exc}") from exc
    problems = []
    by_frame: dict[tuple[int, bool], list[str]] = {}
    for m in db.messages:
        by_frame.setdefault((m.frame_id, bool(m.is_extended_frame)), []).append(m.name)
    for (frame_id, extended), names in sorted(by_frame.items()):
        if len(names) > 1:
            ident = f"0x{frame_id:08X}" if extended else f"0x{frame_id:03X}"
            problems.append(f"frame ID {ident} is defined {len(names)} times ({', '.join(names)})")
    seen_names = [m.name for m in db.messages]
    for name in sorted({n for n in seen_names if seen_names.count(n) > 1}):
        problems.append(f"message {name} is defined {seen_names.count(name)} times")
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
    for name, signals in SYNC.items():
        try:
            have = {s.name for s in db.get_message_by_name(name).signals}
        except KeyError:
            problems.append(f"message {name} missing")
            continue
        problems += [f"{name}.{sig} missing" for sig in signals if sig not in have]
    for m in db.messages:
        for sig in (s for s in m.signals if s.name in SECOC_BITS):
            if (sig.start, sig.length, sig.byte_order) != SECOC_BITS[sig.name]:
                problems.append(f"{m.name}.{sig.name} must be at {SECOC_BITS[sig.name]} for the sealer")
    if problems:
        raise ValueError(f"DBC {p} breaks the contract: " + "; ".join(problems))
    return Contract(db, p)


def load_layout(path: Path | str | None = None) -> Layout:
    """The compiled layout of a DBC that `load_contract` accepts (`None`: the bundled one),
    from the disk cache when these bytes were compiled before. Raises ValueError."""
    p = Path(path) if path is not None else bundled_dbc()
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot load DBC {p}: {exc.strerror or exc}") from exc
    code = source_hash("sbw_can.bus.contract", "sbw_can.bus.wire", extra=text)
    entry = cache_dir() / f"layout-{code}.npz"
    try:
        with np.load(entry) as z:
            names = json.loads(str(z["names"]))
            return Layout(
                tuple(names["messages"]),
                tuple(tuple(s) for s in names["signals"]),
                *(z[k] for k in ("msg_i", "msg_f", "sig_i", "sig_f", "id_map")),
            )
    except (OSError, KeyError, ValueError):
        pass
    lay = load_contract(p).layout
    arrays = {k: getattr(lay, k) for k in ("msg_i", "msg_f", "sig_i", "sig_f", "id_map")}
    names = json.dumps({"messages": lay.names, "signals": lay.signal_names})
    store(entry, lambda tmp: np.savez(tmp, names=np.array(names), **arrays))
    return lay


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
