"""`sbw-can supervise`: the supervisor daemon, DIAG_FaultStatus in, redundancy mode SUP_State out."""

from __future__ import annotations

import argparse
import logging
import signal
import time

from sbw_can.cli import add_bus, exit_now, open_bus, positive, setup_logging
from sbw_can.cli.keygen import add_auth, auth_links, input_guard
from sbw_can.cli.monitor import DaemonSignals, add_metrics, start_metrics, stopped_in_startup
from sbw_can.cli.vehicle import add_profile, bus_layout, profile_of
from sbw_can.diag.episodes import freeze_heap


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser("supervise", help="supervisor: DIAG_FaultStatus in, redundancy mode SUP_State out")
    if with_bus:
        add_bus(p)
    p.add_argument(
        "--startup-grace",
        type=positive(float),
        default=10.0,
        metavar="S",
        help="start-up window: time the monitor has to become ACTIVE (its inputs and 1 s warm-up "
        "included) before SAFE_STOP (default 10 s). SIGUSR1 resets a latched SAFE_STOP or "
        "MONITOR_DEGRADED to NORMAL with a new window",
    )
    p.add_argument(
        "--coverage-budget",
        type=positive(float),
        default=0.100,
        metavar="S",
        help="time the monitor may be not diagnosing within any 1 s before the supervisor "
        "degrades (default 0.1 s, the fault-tolerant time interval of steering)",
    )
    add_profile(p, "the status and supervisor frames on the IDs it names, one status frame per its step")
    add_auth(p)
    add_metrics(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    log = logging.getLogger("sbw_can.diag.supervisor")
    t0 = time.monotonic()
    signals = bus = None
    try:
        signals = DaemonSignals()  # first: a signal from here on is answered, and logged
        setup_logging(args)
        log.info("starting")
        from sbw_can.diag.supervisor import SPEED_SIGNAL, Supervisor, reads

        profile = profile_of(args, diagnosing=False)
        layout = bus_layout(args, profile)
        speed = SPEED_SIGNAL if profile is None else profile.speed_signal
        sealer, verifier = auth_links(args, layout, send="sup", receive="diag", log=log)
        secured = profile is not None and profile.auth is not None and speed[0] in profile.auth.messages
        guard = input_guard(args, profile, log, live=True) if secured else None  # the speed's, if secured
        speed_verifier = guard.verifiers[speed[0]] if guard is not None else None
        ids = [layout.frame_id(n) for n in reads(speed, verifier is not None)]
        ids += [speed_verifier.sync_id] if speed_verifier is not None else []
        bus = open_bus(args, receive=tuple(ids))
        frozen = freeze_heap()  # before the grace starts: a full collection takes ~20 ms
        # The grace runs from here: the bus is open, the monitor's frames can be seen.
        supervisor = Supervisor(
            layout, grace_s=args.startup_grace, budget_s=args.coverage_budget, speed=speed,
            verifier=verifier, sealer=sealer, speed_verifier=speed_verifier,
        )  # fmt: skip
        from sbw_can.diag.metrics import SupervisorMetrics

        metrics = start_metrics(args, lambda: SupervisorMetrics(supervisor))
        # SIGUSR1: an operator's reset of the latched mode, taken by the loop at its next cycle
        signal.signal(signal.SIGUSR1, lambda signum, frame: supervisor.reset_requested.set())
        stop = signals.started()
    except BaseException as exc:
        stopped_in_startup(args, log, signals, exc, bus)
    finally:
        if signals is not None:
            signals.started()  # also when the start-up failed (a ValueError: exit 2 in main)
    log.info(
        "supervising %s (start-up %.2f s; %d objects frozen)", bus.channel_info, time.monotonic() - t0, frozen
    )
    textfile = args.metrics_textfile
    try:
        supervisor.run(
            bus, stop, on_cycle=None if textfile is None else lambda: metrics.write_textfile(textfile)
        )
    finally:
        bus.shutdown()
        if textfile is not None:
            metrics.write_textfile(textfile, force=True)
    counts = {} if verifier is None else {k.value: n for k, n in verifier.counts.items()}
    auth = f"; authentication {counts}" if counts else ""
    log.info("stopped in mode %s%s", supervisor.logic.mode.name, auth)
    exit_now(0)
