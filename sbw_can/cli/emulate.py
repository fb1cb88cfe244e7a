"""`sbw-can emulate`: the vehicle-ECU emulator, the truth plant's frames on a bus or into a log."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sbw_can.cli import add_bus, add_scenario, open_bus, scenario_of, setup_logging, stop_on_signals


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "emulate", help="vehicle-ECU emulator: the truth plant's frames on a bus or into a log"
    )
    add_scenario(p, onset=5.0, duration=10.0)
    if with_bus:
        add_bus(p)
    p.add_argument(
        "--output",
        type=Path,
        default=None,
        metavar="FILE.log",
        help="write a candump log on the simulated clock instead of using a bus",
    )
    p.add_argument("--info", action="store_true", help="print the bus load computed from the DBC and exit")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sbw_can.bus.contract import load_contract
    from sbw_can.sim import emulator
    from sbw_can.sim.params import load_settings
    from sbw_can.sim.simulate import measurements

    contract = load_contract(args.dbc)
    if args.info:
        print(emulator.info(contract))
        return 0
    T_s = float(load_settings()["core"]["T_s_s"])
    meas = measurements(scenario_of(args), T_s, cache=True)
    if args.output:
        try:
            channel = getattr(args, "channel", None) or "vcan0"
            n = emulator.write_log(meas, contract.layout, T_s, args.output, channel=channel)
        except OSError as exc:
            raise ValueError(f"cannot write {args.output}: {exc}") from exc
        print(f"wrote {n} frames ({args.duration:g} s of bus time) to {args.output}", file=sys.stderr)
        return 0
    setup_logging(args)
    # Encoded up front: while sending, each cycle costs a send and nothing else.
    frames = list(emulator.frames_from(meas, contract.layout, T_s))
    stop = stop_on_signals()
    bus = open_bus(args, receive=())
    try:
        n = emulator.send_live(bus, frames, stop)
    finally:
        bus.shutdown()
    print(f"sent {n} frames", file=sys.stderr)
    return 0
