"""The monitor daemon: a python-can bus around the frame-driven `MonitorEngine`.

Frames are taken in batches: the first with a timeout of one step, then all that are
already queued, and the batch goes through the compiled engine in one call. On SocketCAN
the frames are read straight from the socket python-can opened (its kernel filters, its
SO_TIMESTAMPNS timestamps, kept to the microsecond as candump records them): python-can's `recv` costs a
select() and a `can.Message` per frame, which in the software-emulated CI guest was most
of the monitor's CPU and made it lose frames. Other interfaces go through `bus.recv`.

systemd: with NOTIFY_SOCKET set it sends READY=1 once the bus is open, WATCHDOG=1 at
half of WATCHDOG_USEC while the loop runs, STOPPING=1 on the way out (Type=notify,
scripts/sbw-can-monitor.service). SIGTERM and SIGINT end the loop cleanly.
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import struct
import threading
import time
from collections.abc import Callable

import can
import numpy as np

from sbw_can import wire
from sbw_can.codec import frame_flags
from sbw_can.engine import Frames, MonitorEngine, StatusFrame

log = logging.getLogger("sbw_can.monitor")


class SystemdNotifier:
    """sd_notify(3) over the datagram socket systemd passes in NOTIFY_SOCKET (no-op without)."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self._addr = ("\0" + path[1:]) if path.startswith("@") else path
        self._sock = None
        if self._addr:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        ours = not pid or pid == str(os.getpid())
        self.watchdog_interval_s = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 and ours else None
        self._last_kick = -float("inf")

    def notify(self, state: str) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(state.encode(), self._addr)
        except OSError as exc:
            log.warning("sd_notify %r failed: %s", state, exc)

    def kick(self) -> None:
        """WATCHDOG=1, at most every half watchdog period."""
        if self.watchdog_interval_s is None:
            return
        now = time.monotonic()
        if now - self._last_kick >= self.watchdog_interval_s:
            self.notify("WATCHDOG=1")
            self._last_kick = now

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()


RCVBUF_BYTES = 4 << 20


def _enlarge_receive_buffer(bus: can.BusABC) -> None:
    """A SocketCAN socket keeps ~200 frames by default: a monitor starved of CPU for a
    fraction of a second would lose frames. Ask the kernel for more (capped by
    net.core.rmem_max unless privileged)."""
    sock = getattr(bus, "socket", None)
    if sock is None:
        return
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        if hasattr(socket, "SO_RCVBUFFORCE"):
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUFFORCE, RCVBUF_BYTES)
            except OSError:
                pass  # needs CAP_NET_ADMIN; SO_RCVBUF's value stands
    except OSError as exc:
        log.warning("receive buffer not enlarged: %s", exc)


BATCH = 256  # frames taken per engine call at most
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CANFD_MTU = 72
_HEADER = struct.Struct("=IBB1xB")  # struct can_frame / canfd_frame: id, len, flags, len8_dlc
_TIMESPEC = struct.Struct("@ll")


class _BusReader:
    """Batches through python-can's `recv` (any interface)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def read(self, fr: Frames, timeout: float) -> int:
        n = 0
        msg = self.bus.recv(timeout=timeout)
        while msg is not None:
            data = bytes(msg.data)
            k = min(len(data), wire.MAX_DATA)
            fr.ts[n] = msg.timestamp
            fr.ids[n] = msg.arbitration_id
            fr.flags[n] = frame_flags(msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.is_fd)
            fr.dlen[n] = len(data) if len(data) <= wire.MAX_DATA else -1
            fr.data[n, :k] = np.frombuffer(data, dtype=np.uint8, count=k)
            n += 1
            if n == len(fr.ts):
                break
            msg = self.bus.recv(timeout=0.0)
        return n

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))


class _SocketReader:
    """Batches straight from a python-can SocketCAN bus's socket: one select() a batch,
    one recvmsg() a frame, no can.Message."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    def read(self, fr: Frames, timeout: float) -> int:
        if not select.select([self.sock], [], [], timeout)[0]:
            return 0
        n = 0
        flat = memoryview(fr.data.reshape(-1))
        while n < len(fr.ts):
            try:
                cf, anc, _, _ = self.sock.recvmsg(CANFD_MTU, 32, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            can_id, length, _, _ = _HEADER.unpack_from(cf)
            length = min(length, len(cf) - 8)
            if anc:
                # To the microsecond, truncated, as candump -l records it: a recorded
                # session then replays to the same steps bit for bit (a ns timestamp
                # within a microsecond of a step boundary would otherwise fall on the
                # other side of it in the record).
                sec, nsec = _TIMESPEC.unpack_from(anc[0][2])
                fr.ts[n] = (sec * 1_000_000 + nsec // 1000) / 1e6
            else:
                fr.ts[n] = math.nan
            ext = bool(can_id & CAN_EFF_FLAG)
            fr.ids[n] = can_id & (0x1FFFFFFF if ext else 0x7FF)
            fr.flags[n] = frame_flags(
                ext, bool(can_id & CAN_RTR_FLAG), bool(can_id & CAN_ERR_FLAG), len(cf) == CANFD_MTU
            )
            fr.dlen[n] = length
            flat[n * wire.MAX_DATA : n * wire.MAX_DATA + length] = cf[8 : 8 + length]
            n += 1
        return n

    def send(self, arbitration_id: int, data: bytes) -> None:
        self.sock.send(_HEADER.pack(arbitration_id, len(data), 0, 0) + data.ljust(8, b"\0"))


def _reader(bus: can.BusABC) -> _BusReader | _SocketReader:
    sock = getattr(bus, "socket", None)
    if type(bus).__name__ == "SocketcanBus" and isinstance(sock, socket.socket):
        return _SocketReader(sock)
    return _BusReader(bus)


def run_monitor(
    bus: can.BusABC,
    engine: MonitorEngine,
    stop: threading.Event,
    notifier: SystemdNotifier | None = None,
    on_status: Callable[[StatusFrame], None] | None = None,
    on_batch: Callable[[], None] | None = None,
) -> None:
    """Receive, step, send DIAG_FaultStatus, until `stop` is set. Never raises on input.
    `on_status` gets every status frame, `on_batch` is called after each batch."""
    T = engine.cal.T_s_s
    _enlarge_receive_buffer(bus)
    reader = _reader(bus)
    fr = Frames.empty(BATCH)
    if notifier is not None:
        notifier.notify("READY=1")
    while not stop.is_set():
        try:
            n = reader.read(fr, T)
        except (OSError, can.CanError) as exc:
            log.warning("receive failed: %s", exc)  # e.g. the interface went down: keep trying
            stop.wait(T)
            n = 0
        # With no frame, the steps still run (inputs go stale, the status says so), two
        # steps behind the wall clock so a frame in flight is not overtaken.
        rows = (
            engine.feed_block(fr, n) if n else engine.feed_block(engine.empty_block, 0, time.time() - 2 * T)
        )
        for count in rows:
            out = engine.out
            for k in range(count):
                try:
                    reader.send(engine.diag_id, out.d[k].tobytes())
                except (OSError, can.CanError) as exc:
                    log.warning("DIAG_FaultStatus of step %d not sent: %s", int(out.i[k, 0]), exc)
                if on_status is not None:
                    on_status(engine.row(k))
        if on_batch is not None:
            on_batch()
        if notifier is not None:
            notifier.kick()
    if notifier is not None:
        notifier.notify("STOPPING=1")
