"""What guards a message on the bus: a registry of the protections a vehicle profile names.

Each protection says whether a frame's checksum holds (`check`) and puts a frame's
checksum right after its payload changed (`seal`, as `sbw-can inject` and the emulator
need); the alive counter, where there is one, is the sender's and is never touched here.

- `none`: nothing to check.
- `counter`: an alive counter only (its sequence is the receiver's to judge).
- `toyota`: Toyota's checksum, in the last byte: the sum of the identifier's bytes, the
  frame's length and every data byte before the last, mod 256 (as opendbc computes it;
  the 2013 IOActive report gives 0xE3 for ID 0x2E4, data f8 00 00 00).
- `e2e-p01`: AUTOSAR E2E Profile 1, CRC in byte 0, counter in the low nibble of byte 1;
  the Data ID (default: the frame identifier) in one of the profile's inclusion modes.
- `e2e-p02`: AUTOSAR E2E Profile 2, CRC in byte 0, counter in the low nibble of byte 1,
  one Data ID per counter value (a list of 16).

The E2E CRCs are the `autosar-e2e` package's, so that no second implementation of the
standard has to be kept in step with it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from e2e.p01 import (
    E2E_P01_DATAID_ALT,
    E2E_P01_DATAID_BOTH,
    E2E_P01_DATAID_LOW,
    E2E_P01_DATAID_NIBBLE,
    e2e_p01_check,
    e2e_p01_protect,
)
from e2e.p02 import e2e_p02_check, e2e_p02_protect

NAMES = ("none", "counter", "toyota", "e2e-p01", "e2e-p02")
P01_MODES = {
    "both": E2E_P01_DATAID_BOTH,
    "alt": E2E_P01_DATAID_ALT,
    "low": E2E_P01_DATAID_LOW,
    "nibble": E2E_P01_DATAID_NIBBLE,
}
# Where each protection keeps its fields: (first bit, length) in cantools' numbering, the
# profile checks the DBC's counter and checksum signals against them.
E2E_CRC_BITS = (0, 8)
E2E_COUNTER_BITS = (8, 4)


def _id_bytes(frame_id: int) -> int:
    """The sum of an identifier's bytes (11 or 29 bits)."""
    return sum((frame_id >> (8 * b)) & 0xFF for b in range(4))


def toyota_checksum(frame_id: int, data: bytes) -> int:
    """Toyota's checksum of a frame (its last byte excluded from the sum)."""
    return (len(data) + _id_bytes(frame_id) + sum(data[:-1])) & 0xFF


@dataclass(frozen=True)
class Protection:
    """One message's protection: `name` of NAMES, the counter and checksum signals of the
    DBC (None where there is none) and the E2E Data ID(s)."""

    name: str
    counter: str | None = None
    checksum: str | None = None
    data_id: int | None = None  # e2e-p01; None: the frame identifier
    data_id_mode: str = "both"  # e2e-p01
    data_id_list: tuple[int, ...] = field(default=())  # e2e-p02, 16 values

    @property
    def has_counter(self) -> bool:
        return self.counter is not None

    def check(self, frame_id: int, data: bytes) -> bool:
        """True when the frame's checksum or CRC holds (always, without one)."""
        if self.name == "toyota":
            return len(data) >= 1 and data[-1] == toyota_checksum(frame_id, data)
        if self.name == "e2e-p01":
            return len(data) >= 2 and e2e_p01_check(
                bytearray(data), self._p01_id(frame_id), data_id_mode=P01_MODES[self.data_id_mode]
            )
        if self.name == "e2e-p02":
            return len(data) >= 2 and e2e_p02_check(bytes(data), bytes(self.data_id_list), length=len(data))
        return True

    def seal(self, frame_id: int, data: bytearray) -> None:
        """Recompute the frame's checksum or CRC in place, its counter left as it is."""
        if self.name == "toyota":
            data[-1] = toyota_checksum(frame_id, data)
        elif self.name == "e2e-p01":
            mode = P01_MODES[self.data_id_mode]
            e2e_p01_protect(data, self._p01_id(frame_id), data_id_mode=mode, increment_counter=False)
        elif self.name == "e2e-p02":
            e2e_p02_protect(data, bytes(self.data_id_list), length=len(data), increment_counter=False)

    def seal_rows(self, frame_id: int, data: np.ndarray, counters: np.ndarray | None = None) -> None:
        """`seal` over rows of frames (data: (n, length) uint8, in place); an E2E header's
        alive counter is set from `counters` first (the sender's, as `counter_modulo` wraps)."""
        if self.name.startswith("e2e") and counters is not None:
            data[:, 1] = (data[:, 1] & 0xF0) | (counters & 0x0F)
        if self.name == "toyota":
            rows = data[:, :-1].sum(axis=1, dtype=np.int64)
            data[:, -1] = (data.shape[1] + _id_bytes(frame_id) + rows) & 0xFF
        elif self.name == "e2e-p01" and (self.data_id, self.data_id_mode, data.shape[1]) == (None, "both", 8):
            from sbw_can.bus.wire import seal_p01_rows  # the compiled CRC: our own contract's case

            seal_p01_rows(data, frame_id)
        elif self.name.startswith("e2e"):
            for r in range(data.shape[0]):
                row = bytearray(data[r].tobytes())
                self.seal(frame_id, row)
                data[r] = np.frombuffer(bytes(row), dtype=np.uint8)

    def counter_modulo(self, counter_signal: Any | None) -> int:
        """How the alive counter wraps: E2E P01 0..14, P02 0..15; a plain counter over its
        DBC range (or its bits)."""
        if self.name == "e2e-p01":
            return 15
        if self.name == "e2e-p02":
            return 16
        if counter_signal is None:
            return 1
        hi = counter_signal.maximum
        return int(hi) + 1 if hi else 1 << counter_signal.length

    def _p01_id(self, frame_id: int) -> int:
        return frame_id if self.data_id is None else self.data_id


def protection_of(msg: Any, t: dict[str, Any], where: str) -> tuple[Protection | None, list[str]]:
    """A profile's [messages.NAME] table `t` as the Protection of cantools message `msg`,
    and the problems found: the fields must be in the DBC where the protection keeps them."""
    problems: list[str] = []
    bad = problems.append
    name = t.get("protection")
    if name not in NAMES:
        bad(f"{where}: protection = {name!r}: one of {', '.join(NAMES)} (say 'none' if it has none)")
        return None, problems
    signals = {s.name: s for s in msg.signals}
    defaults = {
        "e2e-p01": ("Counter", "CRC"),
        "e2e-p02": ("Counter", "CRC"),
        "toyota": (None, "CHECKSUM"),
    }
    counter, checksum = (
        t.get(k, d) for k, d in zip(("counter", "checksum"), defaults.get(name, (None, None)), strict=True)
    )
    for role, sig in (("counter", counter), ("checksum", checksum)):
        if sig is not None and sig not in signals:
            bad(f"{where}: {role} signal {sig!r} is not in {msg.name}")
            return None, problems
    if name == "counter" and counter is None:
        bad(f"{where}: protection 'counter' names its counter signal (counter = NAME)")
        return None, problems
    if name in ("none", "counter") and checksum is not None:
        bad(f"{where}: a checksum signal without a checksum protection: name the protection")
    if name == "toyota":
        s = signals[checksum]
        if (s.start, s.length, s.byte_order) not in (
            (msg.length * 8 - 1, 8, "big_endian"),
            ((msg.length - 1) * 8, 8, "little_endian"),
        ):
            bad(f"{where}: the Toyota checksum is the last byte; {checksum} is not")
    if name.startswith("e2e"):
        for role, sig, bits in (("CRC", checksum, E2E_CRC_BITS), ("counter", counter, E2E_COUNTER_BITS)):
            s = signals[sig]
            if (s.start, s.length) != bits or s.byte_order != "little_endian":
                bad(f"{where}: E2E keeps the {role} at bit {bits[0]}, {bits[1]} bits; {sig} is not there")
    mode = t.get("data_id_mode", "both")
    if mode not in P01_MODES:
        bad(f"{where}: data_id_mode = {mode!r}: one of {', '.join(P01_MODES)}")
    ids = tuple(t.get("data_id_list", ()))
    if name == "e2e-p02" and (len(ids) != 16 or not all(isinstance(v, int) and 0 <= v < 256 for v in ids)):
        bad(f"{where}: E2E Profile 2 needs data_id_list, 16 values 0..255 (one per counter value)")
    data_id = t.get("data_id")
    if data_id is not None and not (isinstance(data_id, int) and 0 <= data_id < 1 << 16):
        bad(f"{where}: data_id = {data_id!r}: a 16-bit Data ID")
    return Protection(name, counter, checksum, data_id, mode if mode in P01_MODES else "both", ids), problems
