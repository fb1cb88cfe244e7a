"""`sbw-can monitor`: the diagnostic monitor daemon, sensor frames in, DIAG_FaultStatus out.

Also the start-up both daemons share (`supervise` uses it): the signal handlers go in
first, and the heap is frozen once everything is loaded.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, NoReturn

from sbw_can.cli import add_bus, add_variant, exit_now, open_bus, prom_file, setup_logging, tcp_port
from sbw_can.cli.keygen import add_auth, auth_links, input_guard
from sbw_can.cli.vehicle import add_calibration, add_profile, engine_setup, profile_of
from sbw_can.diag.episodes import freeze_heap

if TYPE_CHECKING:
    import can

    from sbw_can.diag.metrics import Exporter


class StartupStopped(BaseException):
    """SIGTERM or SIGINT while a daemon starts. A BaseException, as KeyboardInterrupt is,
    so that no `except Exception` in a library on the way swallows it."""


class DaemonSignals:
    """SIGTERM and SIGINT from a daemon's first line on. During start-up (loading the
    compiled engine takes ~0.3 s, compiling it on a cold cache ~10 s) they raise
    StartupStopped where the start-up is, so that it ends at once and cleanly, not
    killed by the default action with no word in the log; once `started()` they only
    set `stop`, which the daemon's loop checks.

    Two ways a library can meet the raise, both seen in numba's compiler: inside a
    ctypes callback, where Python prints "Exception ignored" and goes on (so the signal
    is sent again every RESEND_S until the start-up has ended), or with an error of its
    own (a RuntimeError): `received` tells the caller that a signal came first."""

    RESEND_S = 0.5

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.received: str | None = None  # the name of the first signal
        self._starting = True
        signal.signal(signal.SIGTERM, self._handler)
        signal.signal(signal.SIGINT, self._handler)

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        if not self._starting:
            self.stop.set()
            return
        if self.received is None:
            self.received = signal.Signals(signum).name
            self._resend(signum)
        self.stop.set()
        raise StartupStopped(self.received)

    def _resend(self, signum: int) -> None:
        def again() -> None:
            if self._starting:
                signal.pthread_kill(threading.main_thread().ident, signum)
                self._resend(signum)

        timer = threading.Timer(self.RESEND_S, again)
        timer.daemon = True
        timer.start()

    def started(self) -> threading.Event:
        """From now on a signal sets the returned event and nothing else: called when the
        start-up has ended, well or by a signal (before anything else is done then)."""
        self._starting = False
        return self.stop


def stopped_in_startup(
    args: argparse.Namespace,
    log: logging.Logger,
    signals: DaemonSignals | None,
    exc: BaseException,
    bus: can.BusABC | None,
) -> NoReturn:
    """The end of a daemon whose start-up raised `exc`: if a signal came first (the
    raise was its StartupStopped, or what a library made of it), the bus (if it was
    opened) shut down, a log line, exit 0; otherwise `exc` goes on."""
    if signals is not None:
        signals.started()
    name = signals.received if signals is not None else None
    if name is None and isinstance(exc, StartupStopped):
        name = str(exc)  # the signal came inside DaemonSignals(), before it returned
    if name is None:
        raise exc
    setup_logging(args)  # a no-op unless the signal came before the daemon had set it up
    if bus is not None:
        bus.shutdown()
    detail = "" if isinstance(exc, StartupStopped) else f" (interrupted: {type(exc).__name__}: {exc})"
    log.info("%s: stopped during start-up%s", name, detail)
    exit_now(0)


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "monitor", help="the diagnostic monitor daemon: sensor frames in, DIAG_FaultStatus out"
    )
    if with_bus:
        add_bus(p)
    add_variant(p)
    add_calibration(p)
    add_profile(p)
    add_auth(p)
    add_metrics(p)
    p.set_defaults(func=run)


def add_metrics(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--metrics-port", type=tcp_port, default=None, metavar="PORT",
        help="serve Prometheus metrics on http://127.0.0.1:PORT/metrics (needs sbw-can[metrics])",
    )  # fmt: skip
    p.add_argument(
        "--metrics-textfile", type=prom_file, default=None, metavar="FILE",
        help="write the metrics to FILE every 15 s and at exit, for node-exporter's textfile collector "
        "(FILE ends in .prom; needs sbw-can[metrics])",
    )  # fmt: skip


def start_metrics(args: argparse.Namespace, make: Callable[[], Exporter]) -> Exporter | None:
    """The daemon's metrics (`make` builds its collector) if asked for, their endpoint up.
    ValueError: no prometheus-client, a port or file that cannot be used."""
    if args.metrics_port is None and args.metrics_textfile is None:
        return None
    metrics = make()
    if args.metrics_port is not None:
        try:
            metrics.serve(args.metrics_port)
        except OSError as exc:
            raise ValueError(f"--metrics-port {args.metrics_port}: {exc.strerror or exc}") from exc
    if args.metrics_textfile is not None:
        try:
            metrics.write_textfile(args.metrics_textfile, force=True, strict=True)
        except OSError as exc:
            raise ValueError(f"--metrics-textfile {args.metrics_textfile}: {exc.strerror or exc}") from exc
    return metrics


def run(args: argparse.Namespace) -> int:
    log = logging.getLogger("sbw_can.diag.daemon")
    t0 = time.monotonic()
    signals = bus = notifier = None
    try:
        signals = DaemonSignals()  # first: a signal from here on is answered, and logged
        setup_logging(args)
        log.info("starting: loading the compiled core (a first start compiles it, ~10 s)")
        from sbw_can.diag.daemon import SystemdNotifier, run_monitor
        from sbw_can.diag.engine import MonitorEngine
        from sbw_can.diag.metrics import MonitorMetrics

        profile = profile_of(args)
        cal, layout, spec = engine_setup(args, profile)
        engine = MonitorEngine(cal, layout, spec=spec, guard=input_guard(args, profile, log, live=True))
        sealer, _ = auth_links(args, layout, send="diag", receive=None, log=log)
        metrics = start_metrics(args, lambda: MonitorMetrics(engine, sealer))
        syncs = engine.guard.sync_ids if engine.guard is not None else ()  # secured inputs' sync frames
        bus = open_bus(args, receive=(*(layout.frame_id(n) for n in engine.inputs.streams), *syncs))
        notifier = SystemdNotifier()
        frozen = freeze_heap()
        stop = signals.started()
    except BaseException as exc:
        stopped_in_startup(args, log, signals, exc, bus)
    finally:
        if signals is not None:
            signals.started()  # also when the start-up failed (a ValueError: exit 2 in main)
    seen = 0

    def report() -> None:
        nonlocal seen
        for tr in engine.transitions[seen:]:
            # a component named is a fault on the vehicle: warning priority, for journalctl -p
            level = logging.WARNING if tr.what == "diagnosis" and tr.new != "NONE" else logging.INFO
            log.log(level, "t=%.4f step %d %s %s -> %s %s", tr.t_s, tr.step, tr.what, tr.old, tr.new,
                    tr.cause)  # fmt: skip
        seen = len(engine.transitions)

    log.info(
        "monitoring %s, variant %s (start-up %.2f s; %d objects frozen)",
        bus.channel_info,
        engine.cal.variant,
        time.monotonic() - t0,
        frozen,
    )
    textfile = args.metrics_textfile

    def on_batch() -> None:
        report()
        if textfile is not None:
            metrics.write_textfile(textfile)

    try:
        run_monitor(bus, engine, stop, notifier, on_batch=on_batch, metrics=metrics, sealer=sealer)
    finally:
        bus.shutdown()
        notifier.close()
        if textfile is not None:
            metrics.write_textfile(textfile, force=True)
    log.info("stopped after %d steps; receiver %s", engine.stats.steps, dict(engine.rx.counts))
    if engine.guard is not None:
        log.info("secured inputs: %s", engine.guard.counts())
    exit_now(0)
