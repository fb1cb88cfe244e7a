"""`sbw-can demo`: emulator, monitor and supervisor on one virtual bus, a fault injected."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sbw_can.cli import add_scenario, add_variant, check_run, check_variant, scenario_of
from sbw_can.cli.vehicle import add_calibration, add_profile, profile_of, use_calibration

SHOWN = (
    "final_mode",
    "expected_mode",
    "diagnosis",
    "detection_delay_s",
    "switch_delay_s",
    "frames",
    "e2e_errors",
)


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser("demo", help="emulator, monitor and supervisor on one virtual bus, a fault injected")
    add_scenario(p, onset=3.0, duration=4.5)
    p.set_defaults(fault="steer-angle-bias")
    add_variant(p)
    add_calibration(p)
    add_profile(p)
    p.add_argument("--dbc", type=Path, default=None, help="bus contract (default: the bundled dbc/sbw.dbc)")
    p.add_argument("--json", action="store_true", help="print one JSON summary (no live transcript)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sbw_can.bus.contract import load_layout
    from sbw_can.demo import run_demo
    from sbw_can.sim.calibration import default_calibration

    profile = profile_of(args)
    if profile is not None and not profile.is_default:
        raise ValueError(
            f"--profile {args.profile}: the demo plays today's contract in one process; for this vehicle "
            "run `sbw-can emulate --profile P` and `sbw-can monitor --profile P` on one bus"
        )
    sc = scenario_of(args)
    check_run(sc, live=True, core=True)
    use_calibration(args)
    check_variant(args.variant)
    result = run_demo(sc, default_calibration(args.variant), load_layout(args.dbc), echo=not args.json)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        for key in SHOWN:
            print(f"{key:>18s}: {summary[key]}")
    return 0 if result.ok else 1
