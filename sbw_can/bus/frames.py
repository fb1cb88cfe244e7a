"""Frames as blocks of arrays, and the one face of every frame source and sink.

`Frames` is what the candump parser, the log readers and the bus readers fill and what
the compiled engine reads. A `FrameIO` reads a batch of frames into a block and sends
one frame; `frame_io(bus)` picks the implementation for a python-can bus:

- `RawSocket`: straight on the CAN_RAW socket a python-can SocketCAN bus opened (its
  filters, its SO_TIMESTAMPNS): one select() a batch and one recvmsg() or send() a frame,
  where python-can's `recv` costs a select() and a `can.Message` per frame;
- `BusFrames`: python-can's `recv` and `send`, for every other interface.

Nothing here imports python-can at module level: replay needs `Frames` but no bus.
"""

from __future__ import annotations

import math
import select
import socket
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    import can

MAX_DATA = 64  # bytes of a CAN FD frame, the longest frame a log can hold
# Flag bits of a frame; F_UNAUTH is not the bus's: a secured frame that failed
# verification before the compiled receiver (sbw_can.bus.secured_inputs)
F_EXTENDED, F_REMOTE, F_ERROR, F_FD, F_UNAUTH = 1, 2, 4, 8, 16
_TIMESPEC = struct.Struct("@ll")


@dataclass
class Frames:
    """A block of received frames as arrays."""

    ts: np.ndarray  # float64 (n,), s
    ids: np.ndarray  # int64 (n,)
    flags: np.ndarray  # int64 (n,), F_* bits
    dlen: np.ndarray  # int64 (n,), data length (-1: longer than MAX_DATA)
    data: np.ndarray  # uint8 (n, MAX_DATA)

    @classmethod
    def empty(cls, n: int) -> Frames:
        return cls(
            np.zeros(n),
            np.zeros(n, dtype=np.int64),
            np.zeros(n, dtype=np.int64),
            np.zeros(n, dtype=np.int64),
            np.zeros((n, MAX_DATA), dtype=np.uint8),
        )

    def __post_init__(self) -> None:
        self._flat = memoryview(self.data.reshape(-1))  # bytes in without numpy's per-call overhead

    def __len__(self) -> int:
        return self.ts.shape[0]

    def put(self, k: int, ts: float, arbitration_id: int, flags: int, data: bytes) -> None:
        """Frame row k from Python values (data longer than MAX_DATA: dlen -1)."""
        n = len(data)
        self.ts[k] = ts
        self.ids[k] = arbitration_id
        self.flags[k] = flags
        self.dlen[k] = n if n <= MAX_DATA else -1
        if n <= MAX_DATA:
            self._flat[k * MAX_DATA : k * MAX_DATA + n] = data

    def put_message(self, k: int, msg: can.Message) -> None:
        """Frame row k from a python-can message."""
        self.put(k, msg.timestamp, msg.arbitration_id, message_flags(msg), bytes(msg.data))


def frame_flags(is_extended: bool, is_remote: bool, is_error: bool, is_fd: bool) -> int:
    return (
        (F_EXTENDED if is_extended else 0)
        | (F_REMOTE if is_remote else 0)
        | (F_ERROR if is_error else 0)
        | (F_FD if is_fd else 0)
    )


def message_flags(msg: can.Message) -> int:
    return frame_flags(msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.is_fd)


class FrameIO(Protocol):
    """A bus as the monitor, the supervisor and the emulator use it."""

    def read(self, fr: Frames, timeout: float) -> int:
        """Frames into fr from row 0: waits up to `timeout` s for the first, then takes
        what is already queued (at most len(fr)); returns the count."""
        ...

    def send(self, arbitration_id: int, data: bytes) -> None:
        """One classic data frame with an 11-bit identifier."""
        ...


class RawSocket:
    """A python-can SocketCAN bus's CAN_RAW socket, read and written directly."""

    def __init__(self, sock: socket.socket) -> None:
        from can.interfaces.socketcan import constants
        from can.interfaces.socketcan.socketcan import CAN_FRAME_HEADER_STRUCT

        self.sock = sock
        self._k = constants
        self._header = CAN_FRAME_HEADER_STRUCT  # struct can_frame / canfd_frame: id, len, flags, len8_dlc

    def read(self, fr: Frames, timeout: float) -> int:
        # a zero timeout polls: the non-blocking recvmsg below answers without a select()
        if timeout > 0 and not select.select([self.sock], [], [], timeout)[0]:
            return 0
        k = self._k
        n = 0
        while n < len(fr):
            try:
                cf, anc, _, _ = self.sock.recvmsg(k.CANFD_MTU, 32, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            can_id, length, _, _ = self._header.unpack_from(cf)
            if anc:
                # To the microsecond, truncated, as candump -l records it: a recorded
                # session then replays to the same steps bit for bit.
                sec, nsec = _TIMESPEC.unpack_from(anc[0][2])
                ts = (sec * 1_000_000 + nsec // 1000) / 1e6
            else:
                ts = math.nan
            ext = bool(can_id & k.CAN_EFF_FLAG)
            flags = frame_flags(
                ext, bool(can_id & k.CAN_RTR_FLAG), bool(can_id & k.CAN_ERR_FLAG), len(cf) == k.CANFD_MTU
            )
            payload = cf[8 : 8 + min(length, len(cf) - 8)]
            fr.put(n, ts, can_id & (0x1FFFFFFF if ext else 0x7FF), flags, payload)
            n += 1
        return n

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.sock.send(self._header.pack(arbitration_id, len(data), 0, 0) + data.ljust(8, b"\0"))


class BusFrames:
    """python-can's `recv` and `send`, for any interface."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def read(self, fr: Frames, timeout: float) -> int:
        n = 0
        msg = self.bus.recv(timeout=timeout)
        while msg is not None:
            fr.put_message(n, msg)
            n += 1
            if n == len(fr):
                break
            msg = self.bus.recv(timeout=0.0)
        return n

    def send(self, arbitration_id: int, data: bytes) -> None:
        import can

        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))


def frame_io(bus: can.BusABC) -> RawSocket | BusFrames:
    """The bus's raw socket on SocketCAN, python-can's own calls on any other interface."""
    try:
        from can.interfaces.socketcan import SocketcanBus
    except ImportError:  # a platform without SocketCAN
        return BusFrames(bus)
    sock = getattr(bus, "socket", None)
    if isinstance(bus, SocketcanBus) and isinstance(sock, socket.socket):
        return RawSocket(sock)
    return BusFrames(bus)
