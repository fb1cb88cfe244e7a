"""`sbw-can replay`: diagnose a recorded bus log."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sbw_can.cli import add_variant

SHOWN = (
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
)


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "replay", help="diagnose a recorded bus log (candump -l, .gz; .asc/.blf/.trc via python-can)"
    )
    p.add_argument(
        "input", type=Path, metavar="INPUT", help="the log: candump -l (.log, .gz), or .asc/.blf/.trc"
    )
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
    p.add_argument("--dbc", type=Path, default=None, help="bus contract (default: the bundled dbc/sbw.dbc)")
    add_variant(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sbw_can.bus.contract import load_layout
    from sbw_can.bus.logs import LogError
    from sbw_can.diag.replay import replay, summary
    from sbw_can.sim.calibration import default_calibration

    try:
        engine, report, trace = replay(
            args.input,
            default_calibration(args.variant),
            load_layout(args.dbc),
            args.output,
            args.channel,
            progress=not args.json,
            keep=bool(args.plot),
        )
    except LogError as exc:
        raise ValueError(str(exc)) from exc
    s = summary(engine, report)
    if args.plot:
        from sbw_can.sim.plot import plot_status_frames

        plot_status_frames(trace, args.plot, f"replay of {args.input.name}")
        s["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(s))
    else:
        for key in SHOWN:
            print(f"{key:>18s}: {s[key]}")
        for tr in s["transitions"]:
            print(
                f"{'':>18s}  t={tr['time']:.4f} step {tr['step']} {tr['what']} "
                f"{tr['from']} -> {tr['to']} {tr['cause']}"
            )
        for ex in s["malformed_examples"]:
            print(f"{'malformed':>18s}  line {ex['line']}: {ex['text']}")
    return 0
