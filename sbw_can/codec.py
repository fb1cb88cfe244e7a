"""DBC codec with AUTOSAR E2E Profile 1 protection, per message, both directions.

Sender side: `Transmitter.encode` fills the signals, the alive counter (0..14) and the
CRC exactly as `e2e.p01.e2e_p01_protect` computes it (Data ID = arbitration ID, mode
BOTH). Receiver side: `Receiver.check` gives each frame a status (OK, REPEATED,
WRONG_SEQUENCE, WRONG_CRC) and the decoded signals of good frames; `Receiver.fresh`
says NO_NEW_DATA once a message is older than 10 cycle times. Unknown identifiers and
wrong DLCs are counted, never raised: input never stops the receiver.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING

from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

from sbw_can.contract import Contract

if TYPE_CHECKING:
    import can

COUNTER_MODULO = 15  # Profile 1 counter runs 0..14
# No lost frame is tolerated: the thresholds were calibrated on complete data, and a
# lost sensor frame holds a value one cycle too long (seen on a loaded vcan0, where it
# led to a false diagnosis). A gap is WRONG_SEQUENCE: the step is INPUT_INVALID.
MAX_DELTA_COUNTER = 1


class E2EStatus(Enum):
    OK = "OK"
    REPEATED = "REPEATED"
    WRONG_SEQUENCE = "WRONG_SEQUENCE"
    WRONG_CRC = "WRONG_CRC"
    NO_NEW_DATA = "NO_NEW_DATA"
    WRONG_DLC = "WRONG_DLC"  # not an E2E status: the frame cannot be checked at all
    STALE = "STALE"  # not an E2E status: good, but older than the caller can use


def frame_of(msg: can.Message) -> tuple:
    """A python-can message as the receivers take it: (ts, id, data, extended, remote, error, fd)."""
    return (
        msg.timestamp,
        msg.arbitration_id,
        bytes(msg.data),
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_error_frame,
        msg.is_fd,
    )


class Transmitter:
    """Encodes messages of the contract with counter and CRC; one counter per message."""

    def __init__(self, contract: Contract) -> None:
        self.contract = contract
        self._counter: dict[str, int] = {}
        self._msg: dict[str, object] = {}

    def encode(self, name: str, signals: dict[str, float | int | str]) -> tuple[int, bytes]:
        """(arbitration id, 8 protected bytes) for physical signal values (DBC units)."""
        msg = self._msg.get(name) or self._msg.setdefault(name, self.contract.message(name))
        counter = self._counter.get(name, 0)
        data = bytearray(msg.encode({**signals, "CRC": 0, "Counter": counter}, scaling=True, strict=False))
        e2e_p01_protect(data, msg.frame_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
        self._counter[name] = (counter + 1) % COUNTER_MODULO
        return msg.frame_id, bytes(data)


@dataclass
class Received:
    """Outcome of one frame at the receiver."""

    name: str | None  # None: not a message of the contract
    status: E2EStatus | None  # None when the frame is not ours (unknown id, error/remote/FD frame)
    signals: dict[str, float] | None = None  # physical values of an OK frame, DBC units


@dataclass
class _RxState:
    last_counter: int | None = None
    last_ok_ts: float | None = None
    bad: E2EStatus | None = None  # WRONG_CRC / WRONG_SEQUENCE / WRONG_DLC until the next OK frame
    signals: dict[str, float] = field(default_factory=dict)


class Receiver:
    """Checks and decodes frames of the messages it is told to receive."""

    def __init__(self, contract: Contract, names: tuple[str, ...]) -> None:
        self.contract = contract
        self.names = names
        self._ids = {contract.message(n).frame_id: n for n in names}
        self._state = {n: _RxState() for n in names}
        # Looked up once: the frame path runs hundreds of times a second.
        self._msg = {n: contract.message(n) for n in names}
        self._timeout = {n: contract.timeout_s(n) for n in names}
        self.counts: Counter[str] = Counter()  # "OK", "WRONG_CRC", ..., "unknown_id", "wrong_dlc", ...

    def check(
        self,
        ts: float,
        arbitration_id: int,
        data: bytes,
        is_extended: bool = False,
        is_remote: bool = False,
        is_error: bool = False,
        is_fd: bool = False,
    ) -> Received:
        if is_error or is_remote or is_fd:
            self.counts["error_frame" if is_error else "remote_frame" if is_remote else "fd_frame"] += 1
            return Received(None, None)
        name = None if is_extended else self._ids.get(arbitration_id)
        if name is None:
            # Other messages of the contract are traffic for other nodes, not an error.
            known = not is_extended and arbitration_id in self.contract.by_id
            self.counts["other_contract_id" if known else "unknown_id"] += 1
            return Received(None, None)
        msg = self._msg[name]
        st = self._state[name]
        if len(data) != msg.length:
            self.counts[E2EStatus.WRONG_DLC.value] += 1
            self.counts[f"{name}.{E2EStatus.WRONG_DLC.value}"] += 1
            st.bad = E2EStatus.WRONG_DLC
            return Received(name, E2EStatus.WRONG_DLC)
        buf = bytearray(data)
        if not e2e_p01_check(buf, msg.frame_id, data_id_mode=E2E_P01_DATAID_BOTH):
            status = E2EStatus.WRONG_CRC
        else:
            counter = data[1] & 0x0F
            if counter >= COUNTER_MODULO:
                status = E2EStatus.WRONG_SEQUENCE
            elif st.last_counter is None:
                status = E2EStatus.OK
            else:
                delta = (counter - st.last_counter) % COUNTER_MODULO
                if delta == 0:
                    status = E2EStatus.REPEATED
                elif delta <= MAX_DELTA_COUNTER:
                    status = E2EStatus.OK
                else:
                    status = E2EStatus.WRONG_SEQUENCE
            if status is not E2EStatus.REPEATED and counter < COUNTER_MODULO:
                st.last_counter = counter  # re-synchronise on a wrong sequence, as Profile 1 does
        self.counts[status.value] += 1
        if status is not E2EStatus.OK:
            self.counts[f"{name}.{status.value}"] += 1
            if status is not E2EStatus.REPEATED:
                st.bad = status
            return Received(name, status)
        signals = msg.decode(bytes(data), decode_choices=False, scaling=True)
        st.signals = signals
        st.last_ok_ts = ts
        st.bad = None
        return Received(name, status, signals)

    def fresh(self, name: str, t: float, max_age_s: float = math.inf) -> E2EStatus:
        """OK when the last frame of `name` was good and is within its timeout at time t;
        NO_NEW_DATA when it never came or timed out; else the status of the failing frame
        that arrived since the last good one (a repeated frame does not invalidate);
        STALE when good and within the timeout but older than `max_age_s`."""
        st = self._state[name]
        if st.last_ok_ts is None or t - st.last_ok_ts > self._timeout[name]:
            return E2EStatus.NO_NEW_DATA
        if st.bad is not None:
            return st.bad
        return E2EStatus.STALE if t - st.last_ok_ts > max_age_s else E2EStatus.OK

    def value(self, name: str, signal: str) -> float:
        """Last good value of a signal (DBC units)."""
        return float(self._state[name].signals[signal])

    @property
    def e2e_errors(self) -> int:
        bad = (E2EStatus.WRONG_CRC, E2EStatus.WRONG_SEQUENCE, E2EStatus.REPEATED, E2EStatus.WRONG_DLC)
        return sum(self.counts[s.value] for s in bad)
