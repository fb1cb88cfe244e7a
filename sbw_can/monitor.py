"""The monitor daemon: a python-can bus around the frame-driven `MonitorEngine`.

systemd: with NOTIFY_SOCKET set it sends READY=1 once the bus is open, WATCHDOG=1 at
half of WATCHDOG_USEC while the loop runs, STOPPING=1 on the way out (Type=notify,
scripts/sbw-can-monitor.service). SIGTERM and SIGINT end the loop cleanly.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable

import can

from sbw_can.codec import frame_of
from sbw_can.engine import MonitorEngine, StatusFrame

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


def run_monitor(
    bus: can.BusABC,
    engine: MonitorEngine,
    stop: threading.Event,
    notifier: SystemdNotifier | None = None,
    on_status: Callable[[StatusFrame], None] | None = None,
) -> None:
    """Receive, step, send DIAG_FaultStatus, until `stop` is set. Never raises on input."""
    T = engine.cal.T_s_s
    _enlarge_receive_buffer(bus)
    if notifier is not None:
        notifier.notify("READY=1")
    while not stop.is_set():
        msg = bus.recv(timeout=T)
        if msg is not None:
            out = engine.feed(*frame_of(msg))
        else:
            # Silent bus: the steps still run (inputs go stale, the status says so), two
            # steps behind the wall clock so a frame in flight is not overtaken.
            out = engine.advance_to(time.time() - 2 * T)
        for frame in out:
            try:
                bus.send(
                    can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False)
                )
            except can.CanError as exc:
                log.warning("DIAG_FaultStatus of step %d not sent: %s", frame.step, exc)
            if on_status is not None:
                on_status(frame)
        if notifier is not None:
            notifier.kick()
    if notifier is not None:
        notifier.notify("STOPPING=1")
