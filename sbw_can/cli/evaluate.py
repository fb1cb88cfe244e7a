"""`sbw-can evaluate`: the diagnosis measured over a campaign, written as a report."""

from __future__ import annotations

import argparse
from pathlib import Path

from sbw_can.cli import positive


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "evaluate",
        help="measure the diagnosis over a campaign and write a report (--quick: a few minutes)",
        description="Run every fault of the plant at magnitudes from a quarter to three times the "
        "paper's sizes, over speeds, manoeuvres, seeds, parameter mismatch and 1x/2x sensor noise, "
        "and fault-free driving, for the shipped variant, its observers with the paper's rule and "
        "the paper's own calibration side by side; write report.md (confusion "
        "matrix, delays, smallest named faults, slow faults, false alarms per hour), report.json, "
        "runs.csv and two figures into --output. Thresholds are set as the paper sets them, from "
        "fault-free runs: by default each test vehicle's from its own (--calibration vehicle, what "
        "`sbw-can calibrate` does with a vehicle's logs); with --calibration shipped the shipped file on "
        "every vehicle, refit at 2x noise.",
    )
    p.add_argument("--quick", action="store_true", help="the smaller plan (a few minutes)")
    p.add_argument("--output", type=Path, default=Path("report"), metavar="DIR", help="(default: report/)")
    p.add_argument(
        "--variants",
        default="shipped,paper-rule,paper",
        help="calibration variants, side by side (default shipped,paper-rule,paper)",
    )
    p.add_argument(
        "--calibration",
        default="vehicle",
        metavar="{vehicle,shipped}",
        help="thresholds from each vehicle's own fault-free runs (vehicle, default) or the shipped "
        "file's (shipped)",
    )
    p.add_argument("--workers", type=positive(int), default=None, help="processes (default: the cores)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import json
    import time

    from sbw_can.cli import check_variant
    from sbw_can.sim.evaluate import PLANS, evaluate
    from sbw_can.sim.report import write_report

    variants = tuple(v for v in args.variants.split(",") if v)
    for v in variants:
        check_variant(v)
    if not variants:
        raise ValueError("--variants names no variant")
    plan = dataclasses.replace(
        PLANS["quick" if args.quick else "full"], variants=variants, calibration=args.calibration
    )
    t0 = time.perf_counter()
    outcomes = evaluate(plan, args.workers)
    s = write_report(outcomes, plan, args.output, time.perf_counter() - t0)
    if args.json:
        print(json.dumps(s))
    else:
        for v, f in s["variants"].items():
            rate = ", ".join(
                f"{n}x noise {x:.2g}/h" if x is not None else f"{n}x noise -"
                for n, x in f["false_alarms_per_hour"].items()
            )
            print(
                f"{v}: {f['fault_runs']} fault runs, {f['correct']} named correctly, {f['unisolated']} "
                f"unisolated, {f['none']} not detected, {f['wrong_component']} wrong component; "
                f"false alarms {rate}"
            )
        print(f"wrote {args.output / 'report.md'} in {s['took_s']:.0f} s")
    return 0
