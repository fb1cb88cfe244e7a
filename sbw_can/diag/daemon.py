"""The monitor daemon: a python-can bus around the frame-driven `MonitorEngine`.

Frames are taken in batches: the first with a timeout of one step, then all that are
already queued, and the batch goes through the compiled engine in one call. On SocketCAN
the frames go straight through the socket python-can opened (`sbw_can.bus.frames`);
other interfaces go through `bus.recv` and `bus.send`.

systemd: with NOTIFY_SOCKET set it sends READY=1 once the bus is open, WATCHDOG=1 at
half of WATCHDOG_USEC while the loop runs, STOPPING=1 on the way out (Type=notify,
scripts/sbw-can-monitor.service). SIGTERM and SIGINT end the loop cleanly.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from sbw_can.bus.frames import FrameIO, Frames, RawSocket, frame_io
from sbw_can.bus.secoc import SYNC_CYCLE_S, Sealer
from sbw_can.diag.engine import MonitorEngine, StatusFrame
from sbw_can.diag.episodes import Episodes

if TYPE_CHECKING:
    from sbw_can.diag.metrics import MonitorMetrics

log = logging.getLogger("sbw_can.diag.daemon")


class SystemdNotifier:
    """sd_notify(3) over the datagram socket systemd passes in NOTIFY_SOCKET (no-op without)."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self._addr = ("\0" + path[1:]) if path.startswith("@") else path
        self._sock = None
        if self._addr:
            # Non-blocking: a manager that stops reading (its queue holds ~10 datagrams) must
            # not stall the loop in sendto(); a notification it would not read is dropped.
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
        self._dropping = False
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
            self._dropping = False
        except BlockingIOError:
            if not self._dropping:  # one line per episode, not one per kick
                log.warning("sd_notify: the service manager is not reading NOTIFY_SOCKET; dropping %r", state)
            self._dropping = True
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


def _send(io: FrameIO, arbitration_id: int, data: bytes, tx: Episodes) -> bool:
    try:
        io.send(arbitration_id, data)
        tx.ok(time.monotonic())
        return True
    except (OSError, can.CanError) as exc:
        tx.failed(exc, time.monotonic())
        return False


def run_monitor(
    bus: can.BusABC,
    engine: MonitorEngine,
    stop: threading.Event,
    notifier: SystemdNotifier | None = None,
    on_status: Callable[[StatusFrame], None] | None = None,
    on_batch: Callable[[], None] | None = None,
    metrics: MonitorMetrics | None = None,
    sealer: Sealer | None = None,
) -> None:
    """Receive, step, send DIAG_FaultStatus (and DIAG_Residuals after each), until `stop`
    is set. Never raises on input. `on_status` gets every status frame, `on_batch` is
    called after each batch, `metrics` gets each batch's figures (sbw_can.diag.metrics),
    `sealer` authenticates the status frames (sbw_can.bus.secoc; None: sent without) and
    sends the link's sync frame at the start, every SYNC_CYCLE_S and after failed sends."""
    T = engine.cal.T_s_s
    _enlarge_receive_buffer(bus)
    reader = frame_io(bus)
    # After a wait of one step with no frame, the kernel has handed over every frame
    # queued before the wait ended, so the steps due by then can run; python-can's other
    # interfaces stamp frames with clocks of their own: two steps of slack there.
    slack = 0.0 if isinstance(reader, RawSocket) else 2 * T
    fr = Frames.empty(BATCH)
    rx, tx = Episodes(log, "receive"), Episodes(log, "DIAG_FaultStatus send")
    tx_aux = Episodes(log, "DIAG_Residuals and sync send")
    if notifier is not None:
        notifier.notify("READY=1")
    next_idle = next_sync = time.monotonic()
    # A sync frame is due before the next sealed frames: at the start, every SYNC_CYCLE_S,
    # and after failed status sends (the interface down), whose freshness values were
    # taken: a gap past the 8-bit window would have the receivers refuse the frames until
    # a sync. Sent before a block is sealed, so that the block's frames are newer than it.
    resync = sealer is not None

    def sync_if_due() -> bool:
        """Still due after this: the sync frame sent, if due and the bus takes it."""
        return resync and not _send(reader, *sealer.sync_frame(), tx_aux)

    while not stop.is_set():
        if sealer is not None and time.monotonic() >= next_sync:
            resync, next_sync = True, max(next_sync + SYNC_CYCLE_S, time.monotonic())
        t_wait = time.time()
        try:
            n = reader.read(fr, T)
            rx.ok(time.monotonic())
        except (OSError, can.CanError) as exc:  # e.g. the interface went down: keep trying
            rx.failed(exc, time.monotonic())
            stop.wait(T)
            n = 0
        # With no frame, the steps still run (inputs go stale, the status says so).
        rows = engine.feed_block(fr, n) if n else engine.feed_block(engine.empty_block, 0, t_wait + T - slack)
        sent = 0
        t_engine = time.perf_counter()
        compute_s = 0.0
        for count in rows:
            compute_s += time.perf_counter() - t_engine
            status = engine.out.d[:count]
            if sealer is not None:
                resync = sync_if_due()
                sealer.seal(status)  # in place: the rows engine.row reads
            res = engine.residual_rows(count) if engine.residuals_id is not None else None
            for k in range(count):
                ok = _send(reader, engine.diag_id, status[k].tobytes(), tx)
                sent, resync = sent + ok, resync or (sealer is not None and not ok)
                if res is not None:
                    _send(reader, engine.residuals_id, res[k].tobytes(), tx_aux)
                if on_status is not None:
                    on_status(engine.row(k))
            if metrics is not None:  # each call's rows before the next call overwrites them
                metrics.batch(count, sent, count - sent, float(fr.ts[n - 1]) if n else math.nan, compute_s)
                sent, compute_s = 0, 0.0
            t_engine = time.perf_counter()
        if engine.next_step_t is None and time.monotonic() >= next_idle:
            # Up, but no input has come yet: say so every cycle (MonitorState INIT), so a
            # supervisor knows the monitor is alive and not yet diagnosing.
            idle = engine.idle_frame()
            if sealer is not None:
                resync = sync_if_due()
                idle = sealer.seal_bytes(idle)
            ok = _send(reader, engine.diag_id, idle, tx)
            resync = resync or (sealer is not None and not ok)
            if metrics is not None:
                metrics.batch(0, int(ok), int(not ok), math.nan, 0.0)
            next_idle = max(next_idle + T, time.monotonic() - T)
        if on_batch is not None:
            on_batch()
        if notifier is not None:
            notifier.kick()
    if notifier is not None:
        notifier.notify("STOPPING=1")
