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
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import NoReturn, TypeVar

from sbw_can import __version__
from sbw_can.sim.scenario import FAULTS, MANEUVERS, Scenario

# The commands in the order `sbw-can --help` lists them; each is the module of its name.
COMMANDS = (
    "demo",
    "simulate",
    "emulate",
    "replay",
    "calibrate",
    "identify",
    "inject",
    "profile",
    "monitor",
    "supervise",
    "design",
    "thresholds",
    "evaluate",
    "systemd-unit",
    "keygen",
)

Number = TypeVar("Number", int, float)


def tcp_port(text: str) -> int:
    """An argparse type: a TCP port, 1-65535."""
    try:
        port = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a port: {text!r}") from exc
    if not 0 < port < 65536:
        raise argparse.ArgumentTypeError(f"{port}: a TCP port is 1-65535")
    return port


def prom_file(text: str) -> Path:
    """An argparse type: a metrics textfile, which node-exporter reads only as *.prom."""
    if not text.endswith(".prom"):
        raise argparse.ArgumentTypeError(f"{text}: node-exporter reads only *.prom files")
    return Path(text)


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
        "--rate",
        type=finite,
        default=None,
        help="deg, deg/s, A, or fraction of k_m lost; default the paper's 1 deg, 2.8 deg/s, 5 A, 0.5. "
        "A drift's rate (--rate): deg/s, deg/s per s, A/s, fraction of k_m per minute; default 0.1",
    )
    p.add_argument("--onset", type=finite, default=onset, help=f"fault onset, s (default {onset:g})")
    p.add_argument("--speed", type=positive(float), default=6.5, help="vehicle speed, m/s (default 6.5)")
    p.add_argument("--maneuver", choices=MANEUVERS, default="slalom", help="default: the paper's slalom")
    p.add_argument("--duration", type=positive(float), default=duration, help=f"s (default {duration:g})")
    p.add_argument("--seed", type=int, default=0, help="random seed of noise and plant spread (default 0)")
    p.add_argument("--mismatch", type=float, default=0.10, help="truth-plant parameter spread (default 0.10)")
    p.add_argument(
        "--yaw-noise", type=positive(float), default=None, metavar="DEG_S",
        help="yaw-rate sensor noise, deg/s rms (default the plant's 0.05)",
    )  # fmt: skip
    p.add_argument(
        "--steer-noise", type=positive(float), default=None, metavar="DEG",
        help="steer-angle sensor noise, deg rms (default the plant's 0.01)",
    )  # fmt: skip


def scenario_of(args: argparse.Namespace) -> Scenario:
    """The Scenario of the options `add_scenario` added."""
    return Scenario(
        fault=args.fault,
        magnitude=args.magnitude,
        onset_s=args.onset,
        speed_m_s=args.speed,
        maneuver=args.maneuver,
        duration_s=args.duration,
        seed=args.seed,
        mismatch=args.mismatch,
        yaw_noise_deg_s=args.yaw_noise,
        steer_noise_deg=args.steer_noise,
    )


def add_variant(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--variant",
        default=None,
        help="calibration variant of calibration.toml (shipped, paper, ...; $SBW_CAN_SETTINGS: another file)",
    )


def check_variant(variant: str | None) -> None:
    """ValueError unless `variant` (None: the default) is one the calibration file defines."""
    from sbw_can.sim.calibration import settings_path
    from sbw_can.sim.params import load_settings

    settings = load_settings(settings_path())
    known = sorted(set(settings.get("variant", {})) & set(settings.get("thresholds", {})))
    if variant is not None and variant not in known:
        where = settings_path() or "the bundled calibration.toml"
        raise ValueError(f"unknown --variant {variant!r}; {where} defines {', '.join(known)}")


# Bytes held per 5 ms sample of a run that is simulated whole before it is used (peak
# resident size over the run length, measured, rounded up): the truth plant's
# measurements and the core's trace (simulate, thresholds), and the frames encoded up
# front for sending (demo). The emulator streams (sbw_can.sim.stream).
BYTES_PER_SAMPLE = {"offline": 320, "live": 640}
MEMORY_BUDGET_BYTES = 4 << 30


def check_run(sc: Scenario, live: bool, core: bool, workers: int = 1, streamed: bool = False) -> None:
    """ValueError (exit 2) for a run that could only end in a silent NONE or a crash: a
    speed outside the calibrated range (the core is SUSPENDED throughout), a fault outside
    the run or within the core's warm-up, and (`core`: the core runs over it) a run no
    longer than the warm-up; or a run too long to hold in memory (unless `streamed`: the
    emulator's runs go out in pieces)."""
    from sbw_can.sim.calibration import settings_path
    from sbw_can.sim.params import load_settings, load_vehicle

    veh, core_settings = load_vehicle(), load_settings(settings_path())["core"]
    T_s, warmup = float(core_settings["T_s_s"]), float(core_settings["warmup_s"])
    lo, hi = veh.v_min_m_s, veh.v_max_m_s
    if not lo <= sc.speed_m_s <= hi:
        raise ValueError(
            f"--speed {sc.speed_m_s:g} m/s is outside the calibrated {lo:g}-{hi:g} m/s: the core is "
            "SUSPENDED there throughout and diagnoses nothing"
        )
    if core and sc.duration_s <= warmup:
        raise ValueError(
            f"--duration {sc.duration_s:g} s: the core diagnoses nothing in its first {warmup:g} s "
            f"(warm-up); give more than {warmup:g} s"
        )
    if sc.fault != "none":
        if sc.magnitude == 0:
            raise ValueError("--magnitude 0 is no fault: use --fault none")
        if not warmup <= sc.onset_s < sc.duration_s:
            raise ValueError(
                f"--onset {sc.onset_s:g} s: a fault is diagnosed only when it starts after the core's "
                f"{warmup:g} s warm-up (before, the observers start on the faulty sensor) and within "
                f"the run; give {warmup:g} <= onset < duration ({sc.duration_s:g} s)"
            )
    if streamed:
        return
    per = BYTES_PER_SAMPLE["live" if live else "offline"] * workers
    need = (sc.duration_s / T_s + 1) * per
    if need > MEMORY_BUDGET_BYTES:
        limit_s = (MEMORY_BUDGET_BYTES / per - 1) * T_s
        raise ValueError(
            f"--duration {sc.duration_s:g} s: the run is held in memory whole, {per} bytes per "
            f"{T_s * 1e3:g} ms sample, {need / 2**30:.1f} GiB; the limit is {MEMORY_BUDGET_BYTES >> 30} GiB, "
            f"{limit_s:.0f} s ({limit_s / 3600:.1f} h): split a longer run (e.g. one per --seed)"
        )


class Outputs:
    """The files a command writes: each checked before anything is opened (not a
    directory, in a directory that exists, not one of the inputs, not another output),
    written under a temporary name beside it and renamed into place when the command
    succeeds, so that a failure leaves no output, whole or half written. A device or
    FIFO (/dev/null, /dev/stdout) is written directly.

        with Outputs(inputs=(log,)) as outs:
            tmp = outs.add(args.output, "--output")   # None when the option is not given
            ...write tmp...
    """

    def __init__(self, inputs: Sequence[Path | None] = ()) -> None:
        self._inputs = [Path(p) for p in inputs if p is not None and os.path.isfile(p)]
        self._finals: list[Path] = []
        self._staged: list[tuple[Path, Path]] = []  # (temporary, final)
        self._named: dict[Path, Path] = {}  # name written to -> the output as the user named it

    def add(self, path: Path | None, option: str, plot: bool = False) -> Path | None:
        """The name to write the output `path` to (None: no such output); ValueError if it
        cannot be written. `plot`: a name without a suffix gets .png, as matplotlib does."""
        if path is None:
            return None
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"cannot write {option} {path}: it is a directory")
        if plot and not path.suffix:
            path = path.with_name(path.name + ".png")
        for other in (*self._inputs, *self._finals):
            if _same_file(other, path):
                what = "an output already" if other in self._finals else "the input"
                raise ValueError(
                    f"{option} {path} is {what} ({other}): it would be overwritten; write elsewhere"
                )
        self._finals.append(path)
        real = Path(os.path.realpath(path))
        if path.exists() and not path.is_file():
            self._named[path] = path
            return path
        if not real.parent.is_dir():
            raise ValueError(f"cannot write {option} {path}: no such directory {real.parent}")
        tmp = real.with_name(f".{real.stem}.{os.getpid()}.part{real.suffix}")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except OSError as exc:
            raise ValueError(f"cannot write {option} {path}: {exc.strerror or exc}") from exc
        self._staged.append((tmp, real))
        self._named[tmp] = path
        return tmp

    def final(self, written: Path) -> Path:
        """The output, as the user named it, that a name `add` returned becomes."""
        return self._named[written]

    def __enter__(self) -> Outputs:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            for tmp, final in self._staged if kind is None else ():
                os.replace(tmp, final)
        except OSError as exc:
            raise ValueError(f"cannot write {final}: {exc.strerror or exc}") from exc
        finally:
            for tmp, _ in self._staged:
                tmp.unlink(missing_ok=True)


def _same_file(a: Path, b: Path) -> bool:
    """Whether a and b name one file (through symbolic and hard links)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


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
        # python-can's message carries the whole parsed namespace: name the bus and the cause
        bus = f"-i {getattr(args, 'interface', None)} -c {getattr(args, 'channel', None)}"
        cause = exc.__cause__ or exc
        raise ValueError(f"cannot open the CAN bus {bus}: {cause}") from exc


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
    """Log lines to stderr: stamped and levelled on a terminal or in a file; under systemd
    (stderr is the journal's stream) each line led by its syslog priority, `<3>` an
    error ... `<7>` debug, which journald reads as the entry's priority (sd-daemon(3)),
    and without a stamp, which journald adds."""
    import logging

    from sbw_can.cli.journal import JournalFormatter, to_journal

    handler = logging.StreamHandler(sys.stderr)
    if to_journal(sys.stderr):
        handler.setFormatter(JournalFormatter("%(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    logging.basicConfig(
        level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO, handlers=[handler]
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
        module = importlib.import_module(f"{__name__}.{name.replace('-', '_')}")
        module.add_subparser(sub, with_bus=command is None or command == name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command if command in COMMANDS else None).parse_args(argv)
    try:
        rc = args.func(args)
        sys.stdout.flush()  # here, so that a closed pipe is met inside the try
        return rc
    except ValueError as exc:
        print(f"sbw-can {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C: one line and 130 (128 + SIGINT), not a traceback
        print(f"sbw-can {args.command}: {exc or 'interrupted'}; nothing more written", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of standard output went away (`sbw-can replay x.log | head`): end
        # quietly, as a tool killed by SIGPIPE would (Python's documented idiom: the
        # flush at exit must not meet the closed pipe again).
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13
