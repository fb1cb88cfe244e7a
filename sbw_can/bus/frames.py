"""Frames straight on the SocketCAN socket a python-can bus opened.

python-can's `recv` costs a select() and a `can.Message` per frame and `send` a
`can.Message`; in the software-emulated CI guest that was most of the monitor's CPU (it
lost a third of the frames) and spread the emulator's four frames of one instant over
more than the half step between the frame grid and the monitor's step grid. The bus is
still opened by python-can (by name, its kernel filters, its SO_TIMESTAMPNS); only the
frame path goes to the socket: one select() a batch, one recvmsg() or send() a frame.
"""

from __future__ import annotations

import math
import select
import socket
import struct

import can

from sbw_can.bus.codec import frame_flags
from sbw_can.bus.wire import Frames

CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CANFD_MTU = 72
_HEADER = struct.Struct("=IBB1xB")  # struct can_frame / canfd_frame: id, len, flags, len8_dlc
_TIMESPEC = struct.Struct("@ll")


class RawSocket:
    """Reads frames into a `Frames` block and sends classic frames on one CAN_RAW socket."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    def read(self, fr: Frames, timeout: float) -> int:
        """Frames into fr from row 0: waits up to `timeout` for the first, then takes
        what is queued; returns the count."""
        if not select.select([self.sock], [], [], timeout)[0]:
            return 0
        n = 0
        while n < len(fr.ts):
            try:
                cf, anc, _, _ = self.sock.recvmsg(CANFD_MTU, 32, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            can_id, length, _, _ = _HEADER.unpack_from(cf)
            if anc:
                # To the microsecond, truncated, as candump -l records it: a recorded
                # session then replays to the same steps bit for bit (a ns timestamp
                # within a microsecond of a step boundary would otherwise fall on the
                # other side of it in the record).
                sec, nsec = _TIMESPEC.unpack_from(anc[0][2])
                ts = (sec * 1_000_000 + nsec // 1000) / 1e6
            else:
                ts = math.nan
            ext = bool(can_id & CAN_EFF_FLAG)
            flags = frame_flags(
                ext, bool(can_id & CAN_RTR_FLAG), bool(can_id & CAN_ERR_FLAG), len(cf) == CANFD_MTU
            )
            fr.put(
                n, ts, can_id & (0x1FFFFFFF if ext else 0x7FF), flags, cf[8 : 8 + min(length, len(cf) - 8)]
            )
            n += 1
        return n

    def send(self, arbitration_id: int, data: bytes) -> None:
        """A classic frame with an 11-bit identifier."""
        self.sock.send(_HEADER.pack(arbitration_id, len(data), 0, 0) + data.ljust(8, b"\0"))


def raw_socket(bus: can.BusABC) -> RawSocket | None:
    """The socket of a python-can SocketCAN bus; None for any other interface."""
    sock = getattr(bus, "socket", None)
    if type(bus).__name__ == "SocketcanBus" and isinstance(sock, socket.socket):
        return RawSocket(sock)
    return None
