"""`sbw-can monitor`: the diagnostic monitor daemon, sensor frames in, DIAG_FaultStatus out."""

from __future__ import annotations

import argparse

from sbw_can.cli import add_bus, add_variant, exit_now, open_bus, setup_logging, stop_on_signals


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "monitor", help="the diagnostic monitor daemon: sensor frames in, DIAG_FaultStatus out"
    )
    if with_bus:
        add_bus(p)
    add_variant(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import logging

    from sbw_can.bus.contract import INPUTS, load_layout
    from sbw_can.diag.daemon import SystemdNotifier, run_monitor
    from sbw_can.diag.engine import MonitorEngine
    from sbw_can.sim.calibration import default_calibration

    setup_logging(args)
    log = logging.getLogger("sbw_can.diag.daemon")
    layout = load_layout(args.dbc)
    engine = MonitorEngine(default_calibration(args.variant), layout)
    stop = stop_on_signals()
    bus = open_bus(args, receive=tuple(layout.frame_id(n) for n in INPUTS))
    notifier = SystemdNotifier()
    seen = 0

    def report() -> None:
        nonlocal seen
        for tr in engine.transitions[seen:]:
            log.info("t=%.4f step %d %s %s -> %s %s", tr.t_s, tr.step, tr.what, tr.old, tr.new, tr.cause)
        seen = len(engine.transitions)

    log.info("monitoring %s, variant %s", bus.channel_info, engine.cal.variant)
    try:
        run_monitor(bus, engine, stop, notifier, on_batch=report)
    finally:
        bus.shutdown()
        notifier.close()
    log.info("stopped after %d steps; receiver %s", engine.stats.steps, dict(engine.rx.counts))
    exit_now(0)
