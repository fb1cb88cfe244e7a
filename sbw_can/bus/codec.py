"""DBC codec with AUTOSAR E2E Profile 1 protection, per message, both directions.

Sender side: `Transmitter.encode` fills the signals, the alive counter (0..14) and the
CRC exactly as `e2e.p01.e2e_p01_protect` computes it (Data ID = arbitration ID, mode
BOTH). Receiver side: `Receiver.check` gives each frame a status (OK, REPEATED,
WRONG_SEQUENCE, WRONG_CRC) and the decoded signals of good frames; `Receiver.fresh`
says NO_NEW_DATA once a message is older than 10 cycle times. Unknown identifiers and
wrong DLCs are counted, never raised: input never stops the receiver.

Both run the compiled codec of `sbw_can.bus.wire`, the one the monitor engine runs.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

from sbw_can.bus import wire
from sbw_can.bus.frames import Frames, frame_flags
from sbw_can.bus.secoc import SECURED_SIGNALS
from sbw_can.bus.wire import Layout

if TYPE_CHECKING:
    import can


class E2EStatus(Enum):
    """Receiver statuses, in the order of the codes of `sbw_can.bus.wire`."""

    OK = "OK"
    REPEATED = "REPEATED"
    WRONG_SEQUENCE = "WRONG_SEQUENCE"
    WRONG_CRC = "WRONG_CRC"
    NO_NEW_DATA = "NO_NEW_DATA"
    WRONG_DLC = "WRONG_DLC"  # not an E2E status: the frame cannot be checked at all
    STALE = "STALE"  # not an E2E status: good, but older than the caller can use
    NOT_VALID = "NOT_VALID"  # not an E2E status: the sender's quality signal disowns the value
    AUTH_FAILED = "AUTH_FAILED"  # not an E2E status: a secured input's MAC or freshness failed


STATUSES = tuple(E2EStatus)
OTHER_KINDS = ("unknown_id", "other_contract_id", "error_frame", "remote_frame", "fd_frame")
E2E_ERRORS = (wire.REPEATED, wire.WRONG_SEQUENCE, wire.WRONG_CRC, wire.WRONG_DLC, wire.AUTH_FAILED)


class Transmitter:
    """Encodes messages of the contract with counter and CRC; one counter per message."""

    def __init__(self, layout: Layout) -> None:
        self.layout = lay = layout
        self._counter: dict[str, int] = {}
        # Compile (or load) the encoder now: a sender's first cycle must not wait on numba.
        scratch = np.zeros(8, dtype=np.uint8)
        first, count = (int(v) for v in lay.msg_i[0, wire.M_FIRST : wire.M_PROT])
        wire.encode_into(lay.sig_i, lay.sig_f, first, count, 0, np.zeros(count), 0, scratch)

    def encode(self, name: str, signals: dict[str, float | int]) -> tuple[int, bytes]:
        """(arbitration id, 8 protected bytes) for physical signal values (DBC units).
        Every signal of the message must be given (KeyError otherwise) but the SecOC
        fields, which are 0 until a `sbw_can.bus.secoc.Sealer` fills them."""
        lay = self.layout
        m = lay.index(name)
        frame_id, _, first, count = (int(v) for v in lay.msg_i[m, : wire.M_PROT])  # the M_* columns
        if lay.msg_i[m, wire.M_PROT] != wire.P_E2E_P01:
            raise ValueError(f"{name} has no E2E header to encode (a sync frame: sbw_can.bus.secoc.Sealer)")
        values = np.array(
            [
                float(signals[s] if s in signals or s not in SECURED_SIGNALS else 0)
                for s in lay.signal_names[m]
            ],
            dtype=np.float64,
        )
        counter = self._counter.get(name, 0)
        data = np.zeros(8, dtype=np.uint8)
        wire.encode_into(lay.sig_i, lay.sig_f, first, count, frame_id, values, counter, data)
        self._counter[name] = (counter + 1) % wire.COUNTER_MODULO
        return frame_id, data.tobytes()


@dataclass
class Received:
    """Outcome of one frame at the receiver."""

    name: str | None  # None: not a message of the contract
    status: E2EStatus | None  # None when the frame is not ours (unknown id, error/remote/FD frame)
    signals: dict[str, float] | None = None  # physical values of an OK frame, DBC units


class Receiver:
    """Checks and decodes frames of the messages it is told to receive. Its state is
    the arrays of `sbw_can.bus.wire` (`rx_i`, `rx_f`, `other`), which the compiled monitor
    engine updates in place."""

    def __init__(self, layout: Layout, names: tuple[str, ...]) -> None:
        self.names = names
        self.layout = lay = layout
        self.rx_i, self.rx_f = lay.rx_arrays()
        for n in names:
            self.rx_i[lay.index(n), wire.RX_WANTED] = 1
        self.other = np.zeros(wire.N_OTHER, dtype=np.int64)
        self._one = Frames.empty(1)
        self._warm()

    def _warm(self) -> None:
        """Compile (or load) the checks now, on copies of the state: a daemon reports READY
        after its constructors, and its start-up window must not be spent in numba."""
        lay, one = self.layout, self._one
        rx_i, rx_f = self.rx_i.copy(), self.rx_f.copy()
        wire.rx_check(
            lay.msg_i, lay.sig_i, lay.sig_f, lay.id_map, rx_i, rx_f, self.other.copy(),
            one.ts[0], one.ids[0], one.flags[0], one.dlen[0], one.data[0],
        )  # fmt: skip
        wire.rx_fresh(lay.msg_f, rx_i, rx_f, 0, 0.0, math.inf)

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
        self._one.put(0, ts, arbitration_id, frame_flags(is_extended, is_remote, is_error, is_fd), data)
        return self.check_row(self._one, 0)

    def check_message(self, msg: can.Message) -> Received:
        """`check` of a python-can message."""
        self._one.put_message(0, msg)
        return self.check_row(self._one, 0)

    def check_row(self, fr: Frames, k: int) -> Received:
        """`check` of row k of a block of frames (a FrameIO's batch)."""
        lay = self.layout
        m, status = wire.rx_check(
            lay.msg_i, lay.sig_i, lay.sig_f, lay.id_map, self.rx_i, self.rx_f, self.other,
            fr.ts[k], fr.ids[k], fr.flags[k], fr.dlen[k], fr.data[k],
        )  # fmt: skip
        if m < 0:
            return Received(None, None)
        name = lay.names[m]
        if status != wire.OK:
            return Received(name, STATUSES[status])
        names = lay.signal_names[m]
        values = self.rx_f[m, wire.RX_VALUES : wire.RX_VALUES + len(names)].tolist()
        return Received(name, E2EStatus.OK, dict(zip(names, values, strict=True)))

    def fresh(self, name: str, t: float, max_age_s: float = math.inf) -> E2EStatus:
        """OK when the last frame of `name` was good and is within its timeout at time t;
        NO_NEW_DATA when it never came or timed out; else the status of the failing frame
        that arrived since the last good one (a repeated frame does not invalidate);
        STALE when good and within the timeout but older than `max_age_s`."""
        m = self.layout.index(name)
        return STATUSES[wire.rx_fresh(self.layout.msg_f, self.rx_i, self.rx_f, m, t, max_age_s)]

    def value(self, name: str, signal: str) -> float:
        """Last good value of a signal (DBC units)."""
        m = self.layout.index(name)
        return float(self.rx_f[m, wire.RX_VALUES + self.layout.signal(name, signal)])

    @property
    def counts(self) -> Counter[str]:
        """ "OK", "WRONG_CRC", ... over the wanted messages, "<message>.<status>" for the
        failing ones, and "unknown_id", "other_contract_id", "error_frame", ..."""
        out: Counter[str] = Counter()
        for m, name in enumerate(self.layout.names):
            if not self.rx_i[m, wire.RX_WANTED]:
                continue
            for code, st in enumerate(STATUSES):
                k = int(self.rx_i[m, wire.RX_COUNTS + code])
                if k:
                    out[st.value] += k
                    if code != wire.OK:
                        out[f"{name}.{st.value}"] += k
        for kind, k in zip(OTHER_KINDS, self.other.tolist(), strict=True):
            if k:
                out[kind] += k
        return out

    @property
    def e2e_errors(self) -> int:
        return int(self.rx_i[:, wire.RX_COUNTS + np.array(E2E_ERRORS)].sum())
