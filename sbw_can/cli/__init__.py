"""The `sbw-can` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from sbw_can.sim.scenario import FAULTS, MANEUVERS


def _positive(kind: type) -> callable:
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"must be positive and finite: {text!r}")
        return value

    return parse


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite: {text!r}")
    return value


def _add_scenario(p: argparse.ArgumentParser, onset: float, duration: float) -> None:
    p.add_argument("--fault", choices=FAULTS, default="none")
    p.add_argument(
        "--magnitude",
        type=_finite,
        default=None,
        help="deg, deg/s, A, or fraction of k_m lost; default the paper's 1 deg, 2.8 deg/s, 5 A, 0.5",
    )
    p.add_argument("--onset", type=_finite, default=onset, help=f"fault onset, s (default {onset:g})")
    p.add_argument("--speed", type=_positive(float), default=6.5, help="vehicle speed, m/s (default 6.5)")
    p.add_argument("--maneuver", choices=MANEUVERS, default="slalom", help="default: the paper's slalom")
    p.add_argument("--duration", type=_positive(float), default=duration, help=f"s (default {duration:g})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mismatch", type=float, default=0.10, help="truth-plant parameter spread (default 0.10)")


def _scenario(args: argparse.Namespace):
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


def _add_variant(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--variant", default=None, help="calibration variant of calibration.toml (shipped, paper, ...)"
    )


# The commands whose parsers get python-can's bus options; None: all. main() names only
# the one being run, so that the others (replay, simulate) start without importing can.
_BUS_PARSERS: set[str] | None = None


def _add_bus(p: argparse.ArgumentParser) -> None:
    if _BUS_PARSERS is not None and p.prog.split()[-1] not in _BUS_PARSERS:
        return
    import can.cli

    can.cli.add_bus_arguments(p)
    p.add_argument("--dbc", type=Path, default=None, help="bus contract (default: the bundled dbc/sbw.dbc)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at debug level")


def _open_bus(args: argparse.Namespace, receive: tuple[int, ...] | None = None):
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


def _stop_on_signals():
    import signal
    import threading

    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _logging(args: argparse.Namespace) -> None:
    import logging

    logging.basicConfig(
        level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="offline simulation: truth plant + driver -> diagnostic core")
    _add_scenario(p, onset=5.0, duration=10.0)
    _add_variant(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png")


def _cmd_simulate(args: argparse.Namespace) -> int:
    from sbw_can.sim.calibration import default_calibration
    from sbw_can.sim.simulate import run_scenario

    res = run_scenario(_scenario(args), default_calibration(args.variant))
    summary = res.summary()
    if args.plot:
        from sbw_can.sim.plot import plot_result

        plot_result(res, args.plot)
        summary["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key:>22s}: {value}")
    return 0


def _add_design(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("design", help="model, observer gains and poles; --sweep: isolation vs noise ratio")
    p.add_argument("--speed", type=_positive(float), default=6.5)
    p.add_argument("--variant", default=None)
    p.add_argument("--sweep", action="store_true", help="sweep observer 2's noise ratio (takes minutes)")
    p.add_argument(
        "--ratios", type=_positive(float), nargs="+", default=[1e4, 1e5, 1e6, 3e6, 1e7, 3e7, 1e8, 3e8]
    )
    p.add_argument("--speeds", type=_positive(float), nargs="+", default=[6.5, 15.0, 30.0])
    p.add_argument("--seeds", type=_positive(int), default=10)
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png")


def _cmd_design(args: argparse.Namespace) -> int:
    import numpy as np

    from sbw_can.sim import design
    from sbw_can.sim.params import load_settings, load_vehicle

    p = load_vehicle()
    choice = design.choice_from_settings(load_settings(), args.variant)
    if args.sweep:
        from sbw_can.sim.sweep import format_rows, plot_rows, sweep

        rows = sweep(choice, args.ratios, args.speeds, n_seeds=args.seeds)
        print(format_rows(rows))
        if args.plot:
            plot_rows(rows, args.plot)
            print(f"plot: {args.plot}")
        return 0
    A, B = design.A_matrix(p, args.speed), design.B_matrix(p)
    np.set_printoptions(precision=4, suppress=False, linewidth=120)
    print(
        f"variant {choice.variant}: ratios {choice.ratio1:g} / {choice.ratio2:g} A^2/(rad/s)^2,"
        f" T_s {choice.T_s_s} s"
    )
    print(f"A({args.speed} m/s), eq. (4):\n{A}\nB: {B.ravel()}")
    print(f"open-loop eigenvalues (1/s): {np.sort_complex(np.linalg.eigvals(A))}")
    for j, ratio in enumerate((choice.ratio1, choice.ratio2), start=1):
        L = design.kalman_L(A, B, ratio)
        print(f"observer {j}: L = {L.ravel()}")
        print(f"  poles of A + L C (1/s): {np.sort_complex(design.observer_poles(A, L))}")
    print(f"H(z) of eq. (6), (b0, b1, b2, a1, a2): {design.residual_filter(choice.T_s_s)}")
    return 0


def _add_thresholds(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "thresholds", help="recompute thresholds from fault-free runs (takes a minute or more)"
    )
    p.add_argument("--variant", default=None)
    p.add_argument("--seeds", type=_positive(int), default=20)
    p.add_argument("--duration", type=_positive(float), default=60.0)
    p.add_argument("--write", action="store_true", help="write the fit into the bundled calibration.toml")


def _cmd_thresholds(args: argparse.Namespace) -> int:
    from sbw_can.sim.params import load_settings
    from sbw_can.sim.thresholds import bundled_settings_path, format_table, recompute, write_section

    choice, stats, fixed, adaptive = recompute(
        args.variant, seeds=range(args.seeds), duration_s=args.duration
    )
    print(f"variant {choice.variant}, {args.seeds} seeds x {args.duration:g} s per speed and manoeuvre")
    print(format_table(stats, fixed, adaptive))
    if args.write:
        use_adaptive = bool(load_settings()["variant"][choice.variant].get("adaptive_thresholds", False))
        path = bundled_settings_path()
        write_section(path, choice.variant, adaptive if use_adaptive else fixed)
        print(f"wrote thresholds.{choice.variant} ({'adaptive' if use_adaptive else 'fixed'}) to {path}")
    return 0


def _add_emulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "emulate", help="vehicle-ECU emulator: the truth plant's frames on a bus or into a log"
    )
    _add_scenario(p, onset=5.0, duration=10.0)
    _add_bus(p)
    p.add_argument(
        "--output",
        type=Path,
        default=None,
        metavar="FILE.log",
        help="write a candump log on the simulated clock instead of using a bus",
    )
    p.add_argument("--info", action="store_true", help="print the bus load computed from the DBC and exit")


def _cmd_emulate(args: argparse.Namespace) -> int:
    from sbw_can.bus.contract import load_contract
    from sbw_can.sim import emulator
    from sbw_can.sim.params import load_settings
    from sbw_can.sim.simulate import measurements

    contract = load_contract(args.dbc)
    if args.info:
        print(emulator.info(contract))
        return 0
    T_s = float(load_settings()["core"]["T_s_s"])
    meas = measurements(_scenario(args), T_s, cache=True)
    if args.output:
        try:
            channel = getattr(args, "channel", None) or "vcan0"
            n = emulator.write_log(meas, contract, T_s, args.output, channel=channel)
        except OSError as exc:
            raise ValueError(f"cannot write {args.output}: {exc}") from exc
        print(f"wrote {n} frames ({args.duration:g} s of bus time) to {args.output}", file=sys.stderr)
        return 0
    _logging(args)
    # Encoded up front: while sending, each cycle costs a send and nothing else.
    frames = list(emulator.frames_from(meas, contract, T_s))
    stop = _stop_on_signals()
    bus = _open_bus(args, receive=())
    try:
        n = emulator.send_live(bus, frames, stop)
    finally:
        bus.shutdown()
    print(f"sent {n} frames", file=sys.stderr)
    return 0


def _add_monitor(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "monitor", help="the diagnostic monitor daemon: sensor frames in, DIAG_FaultStatus out"
    )
    _add_bus(p)
    _add_variant(p)


def _cmd_monitor(args: argparse.Namespace) -> int:
    import logging

    from sbw_can.bus.contract import INPUTS, load_contract
    from sbw_can.diag.daemon import SystemdNotifier, run_monitor
    from sbw_can.diag.engine import MonitorEngine
    from sbw_can.sim.calibration import default_calibration

    _logging(args)
    log = logging.getLogger("sbw_can.diag.daemon")
    contract = load_contract(args.dbc)
    engine = MonitorEngine(default_calibration(args.variant), contract)
    stop = _stop_on_signals()
    bus = _open_bus(args, receive=tuple(contract.message(n).frame_id for n in INPUTS))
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
    return 0


def _add_supervise(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("supervise", help="supervisor: DIAG_FaultStatus in, redundancy mode SUP_State out")
    _add_bus(p)
    p.add_argument(
        "--startup-grace",
        type=_positive(float),
        default=1.0,
        metavar="S",
        help="time the monitor has to send its first valid status before SAFE_STOP (default 1 s)",
    )


def _cmd_supervise(args: argparse.Namespace) -> int:
    import logging

    from sbw_can.bus.contract import load_contract
    from sbw_can.diag.supervisor import Supervisor

    _logging(args)
    contract = load_contract(args.dbc)
    supervisor = Supervisor(contract, grace_s=args.startup_grace)
    stop = _stop_on_signals()
    bus = _open_bus(args, receive=(contract.message("DIAG_FaultStatus").frame_id,))
    try:
        supervisor.run(bus, stop)
    finally:
        bus.shutdown()
    logging.getLogger("sbw_can.diag.supervisor").info("stopped in mode %s", supervisor.logic.mode.name)
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="emulator, monitor and supervisor on one virtual bus, a fault injected")
    _add_scenario(p, onset=3.0, duration=4.5)
    p.set_defaults(fault="steer-angle-bias")
    _add_variant(p)
    p.add_argument("--dbc", type=Path, default=None)
    p.add_argument("--json", action="store_true", help="print one JSON summary (no live transcript)")


def _cmd_demo(args: argparse.Namespace) -> int:
    from sbw_can.bus.contract import load_contract
    from sbw_can.demo import run_demo
    from sbw_can.sim.calibration import default_calibration

    result = run_demo(
        _scenario(args), default_calibration(args.variant), load_contract(args.dbc), echo=not args.json
    )
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        for key in (
            "final_mode",
            "expected_mode",
            "diagnosis",
            "detection_delay_s",
            "switch_delay_s",
            "frames",
            "e2e_errors",
        ):
            print(f"{key:>18s}: {summary[key]}")
    return 0 if result.ok else 1


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="diagnose a recorded bus log (candump -l, .gz; .asc/.blf/.trc via python-can)"
    )
    p.add_argument("input", type=Path, metavar="INPUT")
    p.add_argument(
        "--output", type=Path, default=None, metavar="OUT.log", help="write the DIAG_FaultStatus frames"
    )
    p.add_argument("--json", action="store_true", help="print one JSON summary")
    p.add_argument(
        "--plot", type=Path, default=None, metavar="FILE.png", help="residuals and thresholds over time"
    )
    p.add_argument(
        "--channel", default=None, help="bus of a multi-bus log to replay (default: the first seen)"
    )
    p.add_argument("--dbc", type=Path, default=None)
    _add_variant(p)


def _cmd_replay(args: argparse.Namespace) -> int:
    from sbw_can.bus.contract import load_contract
    from sbw_can.diag.replay import ReplayError, replay, summary
    from sbw_can.sim.calibration import default_calibration

    try:
        engine, report, trace = replay(
            args.input,
            default_calibration(args.variant),
            load_contract(args.dbc),
            args.output,
            args.channel,
            progress=not args.json,
            keep=bool(args.plot),
        )
    except ReplayError as exc:
        raise ValueError(str(exc)) from exc
    s = summary(engine, report)
    if args.plot:
        from sbw_can.sim.plot import plot_status_frames

        plot_status_frames(trace, args.plot, f"replay of {args.input.name}")
        s["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(s))
    else:
        for key in (
            "frames",
            "steps",
            "diagnosis",
            "detection_time_s",
            "e2e_errors",
            "timeouts",
            "malformed_lines",
            "other_bus_frames",
            "truncated",
            "seconds",
            "frames_per_s",
        ):
            print(f"{key:>18s}: {s[key]}")
        for tr in s["transitions"]:
            print(
                f"{'':>18s}  t={tr['time']:.4f} step {tr['step']} {tr['what']} "
                f"{tr['from']} -> {tr['to']} {tr['cause']}"
            )
        for ex in s["malformed_examples"]:
            print(f"{'malformed':>18s}  line {ex['line']}: {ex['text']}")
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI; with `command`, only that command's parser gets the bus options."""
    global _BUS_PARSERS
    _BUS_PARSERS = None if command is None else {command}
    parser = argparse.ArgumentParser(prog="sbw-can", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (
        _add_demo,
        _add_simulate,
        _add_emulate,
        _add_replay,
        _add_monitor,
        _add_supervise,
        _add_design,
        _add_thresholds,
    ):
        add(sub)
    return parser


COMMANDS = {
    "demo": _cmd_demo,
    "simulate": _cmd_simulate,
    "emulate": _cmd_emulate,
    "monitor": _cmd_monitor,
    "supervise": _cmd_supervise,
    "replay": _cmd_replay,
    "design": _cmd_design,
    "thresholds": _cmd_thresholds,
}


DAEMONS = ("monitor", "supervise")


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command if command in COMMANDS else None).parse_args(argv)
    try:
        rc = COMMANDS[args.command](args)
    except ValueError as exc:
        print(f"sbw-can {args.command}: {exc}", file=sys.stderr)
        return 2
    if args.command in DAEMONS:
        # A daemon's stop must be quick (systemd's stop timeout; the issue asks for 1 s):
        # the bus is shut down and the logs are written, and Python's own teardown of the
        # loaded numba/LLVM code would add 0.25 s here, over 1 s in the emulated CI guest.
        import logging
        import os

        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc


if __name__ == "__main__":
    sys.exit(main())
