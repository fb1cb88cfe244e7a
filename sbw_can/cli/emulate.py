"""`sbw-can emulate`: the vehicle-ECU emulator, the truth plant's frames on a bus or into a log."""

from __future__ import annotations

import argparse
import itertools
import shutil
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
from sbw_can.cli.keygen import add_auth, input_sealer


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
    p.add_argument(
        "--profile",
        type=Path,
        default=None,
        help="send in this vehicle profile's messages, rates and protections (default: today's contract)",
    )
    p.add_argument("--info", action="store_true", help="print the bus load computed from the DBC and exit")
    add_auth(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sbw_can.bus.contract import load_contract
    from sbw_can.diag.episodes import freeze_heap
    from sbw_can.sim import emulator
    from sbw_can.sim.calibration import settings_path
    from sbw_can.sim.params import load_settings

    if args.info:
        print(emulator.info(load_contract(args.dbc)))
        return 0
    sc = scenario_of(args)
    check_run(sc, live=not args.output, core=False, streamed=True)
    profile = layout = None
    if args.profile is not None:
        from sbw_can.bus.profile import load_profile

        if args.dbc is not None:
            raise ValueError("--dbc and --profile: give one (a profile names its DBC)")
        profile = load_profile(args.profile)
        layout = profile.layout()
    sealer = input_sealer(args, profile, live=not args.output)  # the profile's [auth], if any
    # the profile's vehicle file: one with a steering column runs the EPS truth plant
    nominal = None if profile is None or profile.is_default else _vehicle(profile)
    with Outputs(inputs=(args.dbc,)) as outs:
        output = outs.add(args.output, "--output")
        contract = load_contract(args.dbc)
        layout = layout or contract.layout
        T_s = float(load_settings(settings_path())["core"]["T_s_s"])
        if output:
            need = emulator.log_bytes(layout, sc.duration_s, profile)
            free = shutil.disk_usage(output.parent).free
            if need > free:
                raise ValueError(
                    f"--duration {sc.duration_s:g} s: the log would take about {need / 2**30:.1f} GiB, "
                    f"{output.parent} has {free / 2**30:.1f} GiB free"
                )
            try:
                channel = getattr(args, "channel", None) or (profile and profile.channel) or "vcan0"
                pieces = emulator.run_pieces(sc, T_s, cache=True, nominal=nominal)
                n = emulator.write_log(pieces, layout, T_s, output, channel=channel, profile=profile,
                                       sealer=sealer)  # fmt: skip
            except OSError as exc:
                raise ValueError(f"cannot write {args.output}: {exc.strerror or exc}") from exc
    if args.output:
        print(f"wrote {n} frames ({args.duration:g} s of bus time) to {args.output}", file=sys.stderr)
        return 0
    setup_logging(args)
    stop = stop_on_signals()
    # Encoded ahead by a thread: while sending, each cycle costs a send and nothing else.
    pieces = emulator.run_pieces(sc, T_s, cache=True, nominal=nominal)
    frames = emulator.frames_ahead(pieces, layout, T_s, stop, profile=profile, sealer=sealer)
    first = next(frames, None)  # the first piece before the bus opens: its frames go out on time
    bus = open_bus(args, receive=())
    # As the daemons do: the loaded heap (two parses of the DBC, the run's frames) frozen, so
    # that a full collection, set off by the garbage of failed sends while an interface is
    # down, does not hold the frames back for tens of ms in a slow guest.
    freeze_heap()
    try:
        n = emulator.send_live(bus, itertools.chain((first,) if first else (), frames), stop)
    finally:
        stop.set()  # the producer thread ends too
        bus.shutdown()
    print(f"sent {n} frames", file=sys.stderr)
    return 0


def _vehicle(profile):
    from sbw_can.sim.params import load_vehicle

    return load_vehicle(profile.vehicle_path)
