"""`sbw-can emulate`: the vehicle-ECU emulator, the truth plant's frames on a bus or into a log."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sbw_can.cli import (
    Outputs,
    add_bus,
    add_scenario,
    check_run,
    open_bus,
    scenario_of,
    setup_logging,
    stop_on_signals,
)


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
    from sbw_can.sim.calibration import settings_path
    from sbw_can.sim.params import load_settings
    from sbw_can.sim.simulate import measurements

    if args.info:
        print(emulator.info(load_contract(args.dbc)))
        return 0
    sc = scenario_of(args)
    check_run(sc, live=not args.output, core=False)
    with Outputs(inputs=(args.dbc,)) as outs:
        output = outs.add(args.output, "--output")
        contract = load_contract(args.dbc)
        T_s = float(load_settings(settings_path())["core"]["T_s_s"])
        meas = measurements(sc, T_s, cache=True)
        if output:
            try:
                channel = getattr(args, "channel", None) or "vcan0"
                n = emulator.write_log(meas, contract.layout, T_s, output, channel=channel)
            except OSError as exc:
                raise ValueError(f"cannot write {args.output}: {exc.strerror or exc}") from exc
    if args.output:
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
