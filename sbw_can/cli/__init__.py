"""The `sbw-can` command line.

One module per command (`sbw_can.cli.<command>`), each with `add_subparser(sub, with_bus)`
and `run(args) -> int`, loaded by name; this package holds `main`, `build_parser` and
the option helpers they share. A command module imports at its top only the standard
library and the plain names of `sbw_can.sim.scenario`: the heavy modules (numpy, numba,
can, cantools, scipy, matplotlib, the engine) load inside `run`, so that parsing the
arguments of one command costs none of them.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn, TypeVar

from sbw_can import __version__
from sbw_can.sim.scenario import FAULTS, MANEUVERS

# The commands in the order `sbw-can --help` lists them; each is the module of its name.
COMMANDS = ("demo", "simulate", "emulate", "replay", "monitor", "supervise", "design", "thresholds")

Number = TypeVar("Number", int, float)


def positive(kind: Callable[[str], Number]) -> Callable[[str], Number]:
    """An argparse type: `kind(text)`, which must be positive and finite."""

    def parse(text: str) -> Number:
        try:
            value = kind(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"must be positive and finite: {text!r}")
        return value

    return parse


def finite(text: str) -> float:
    """An argparse type: a finite float."""
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite: {text!r}")
    return value


def add_scenario(p: argparse.ArgumentParser, onset: float, duration: float) -> None:
    """The options of a simulated run; `scenario_of` makes the Scenario of them."""
    p.add_argument("--fault", choices=FAULTS, default="none", help="fault to inject (default none)")
    p.add_argument(
        "--magnitude",
        type=finite,
        default=None,
        help="deg, deg/s, A, or fraction of k_m lost; default the paper's 1 deg, 2.8 deg/s, 5 A, 0.5",
    )
    p.add_argument("--onset", type=finite, default=onset, help=f"fault onset, s (default {onset:g})")
    p.add_argument("--speed", type=positive(float), default=6.5, help="vehicle speed, m/s (default 6.5)")
    p.add_argument("--maneuver", choices=MANEUVERS, default="slalom", help="default: the paper's slalom")
    p.add_argument("--duration", type=positive(float), default=duration, help=f"s (default {duration:g})")
    p.add_argument("--seed", type=int, default=0, help="random seed of noise and plant spread (default 0)")
    p.add_argument("--mismatch", type=float, default=0.10, help="truth-plant parameter spread (default 0.10)")


def scenario_of(args: argparse.Namespace):
    """The Scenario of the options `add_scenario` added."""
    from sbw_can.sim.scenario import Scenario

    return Scenario(
        fault=args.fault,
        magnitude=args.magnitude,
        onset_s=args.onset,
        speed_m_s=args.speed,
        maneuver=args.maneuver,
        duration_s=args.duration,
        seed=args.seed,
        mismatch=args.mismatch,
    )


def add_variant(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--variant", default=None, help="calibration variant of calibration.toml (shipped, paper, ...)"
    )


def add_bus(p: argparse.ArgumentParser) -> None:
    """python-can's bus options (-i/-c/-b ...), --dbc and -v. Imports can: only the
    parser of the command being run gets them (build_parser's `command`)."""
    import can.cli

    can.cli.add_bus_arguments(p)
    p.add_argument("--dbc", type=Path, default=None, help="bus contract (default: the bundled dbc/sbw.dbc)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at debug level")


def open_bus(args: argparse.Namespace, receive: tuple[int, ...] | None = None):
    """The bus the python-can way: -i/-c/-b, else python-can's config files and CAN_* environment.

    `receive`: the identifiers the program reads, set as the bus's filters, so that on
    SocketCAN the kernel drops the rest before they cost a system call."""
    import can
    import can.cli

    if getattr(args, "interface", None) is None:
        try:
            configured = "interface" in can.util.load_config()
        except can.CanError:
            configured = False
        if not configured:
            raise ValueError(
                "no CAN interface: give -i/--interface (e.g. -i socketcan -c vcan0) "
                "or set one in a python-can config file or CAN_INTERFACE"
            )
    extra = (
        {}
        if receive is None
        else {"can_filters": [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in receive]}
    )
    try:
        return can.cli.create_bus_from_namespace(args, **extra)
    except argparse.ArgumentError as exc:
        raise ValueError(f"{exc} ({exc.__cause__})") from exc


def stop_on_signals():
    """A threading.Event that SIGTERM and SIGINT set."""
    import signal
    import threading

    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def setup_logging(args: argparse.Namespace) -> None:
    import logging

    logging.basicConfig(
        level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def exit_now(rc: int) -> NoReturn:
    """A daemon's end: the logs and standard streams flushed, then the process ends at once."""
    # A daemon's stop must be quick (systemd's stop timeout): the bus is shut down and the
    # logs are written, and Python's own teardown of the loaded numba/LLVM code would add
    # 0.25 s here, over 1 s in the emulated CI guest.
    import logging
    import os

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI; with `command`, only that command's parser gets the bus options (so that
    the others, e.g. replay and simulate, start without importing can); None: all do."""
    parser = argparse.ArgumentParser(prog="sbw-can", description="The `sbw-can` command line.")
    parser.add_argument("--version", action="version", version=f"sbw-can {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        module = importlib.import_module(f"{__name__}.{name}")
        module.add_subparser(sub, with_bus=command is None or command == name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command if command in COMMANDS else None).parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"sbw-can {args.command}: {exc}", file=sys.stderr)
        return 2
