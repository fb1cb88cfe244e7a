"""`sbw-can supervise`: the supervisor daemon, DIAG_FaultStatus in, redundancy mode SUP_State out."""

from __future__ import annotations

import argparse

from sbw_can.cli import add_bus, exit_now, open_bus, positive, setup_logging, stop_on_signals


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser("supervise", help="supervisor: DIAG_FaultStatus in, redundancy mode SUP_State out")
    if with_bus:
        add_bus(p)
    p.add_argument(
        "--startup-grace",
        type=positive(float),
        default=1.0,
        metavar="S",
        help="time the monitor has to send its first valid status before SAFE_STOP (default 1 s)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import logging

    from sbw_can.bus.contract import load_layout
    from sbw_can.diag.supervisor import Supervisor

    setup_logging(args)
    layout = load_layout(args.dbc)
    supervisor = Supervisor(layout, grace_s=args.startup_grace)
    stop = stop_on_signals()
    bus = open_bus(args, receive=(layout.frame_id("DIAG_FaultStatus"),))
    try:
        supervisor.run(bus, stop)
    finally:
        bus.shutdown()
    logging.getLogger("sbw_can.diag.supervisor").info("stopped in mode %s", supervisor.logic.mode.name)
    exit_now(0)
