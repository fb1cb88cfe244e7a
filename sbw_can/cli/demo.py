"""`sbw-can demo`: emulator, monitor and supervisor on one virtual bus, a fault injected."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sbw_can.cli import add_scenario, add_variant, check_run, scenario_of
from sbw_can.cli.vehicle import add_calibration, add_profile, engine_setup, profile_of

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
    from sbw_can.demo import run_demo
    from sbw_can.sim.calibration import settings_path
    from sbw_can.sim.params import load_settings

    profile = profile_of(args)
    sc = scenario_of(args)
    check_run(sc, live=True, core=True)
    cal, layout, spec = engine_setup(args, profile)
    plant_T_s = float(load_settings(settings_path())["core"]["T_s_s"])  # the plant's step, not the monitor's
    vehicle = profile if spec is not None else None
    result = run_demo(sc, cal, layout, not args.json, spec, vehicle, plant_T_s)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        for key in SHOWN:
            print(f"{key:>18s}: {summary[key]}")
    return 0 if result.ok else 1
