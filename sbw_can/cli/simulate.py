"""`sbw-can simulate`: offline simulation, truth plant + driver -> diagnostic core."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sbw_can.cli import Outputs, add_scenario, add_variant, check_run, check_variant, scenario_of


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser("simulate", help="offline simulation: truth plant + driver -> diagnostic core")
    add_scenario(p, onset=5.0, duration=10.0)
    add_variant(p)
    p.add_argument(
        "--vehicle", choices=("sbw", "eps"), default="sbw",
        help="the truth plant and its parameter file: the paper's steer-by-wire Corvette (default) or a "
        "sedan with electric power steering, the driver's torque the model's second input",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--plot", type=Path, default=None, metavar="FILE.png", help="residuals and thresholds over time"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sbw_can.sim.calibration import default_calibration
    from sbw_can.sim.params import bundled_vehicle_path, load_vehicle
    from sbw_can.sim.simulate import run_scenario

    sc = scenario_of(args)
    check_run(sc, live=False, core=True)
    check_variant(args.variant)
    with Outputs() as outs:
        plot = outs.add(args.plot, "--plot", plot=True)
        if args.vehicle == "sbw":  # the bundled file: the calibration's and the plant's defaults
            res = run_scenario(sc, default_calibration(args.variant))
        else:
            path = bundled_vehicle_path(args.vehicle)
            res = run_scenario(sc, default_calibration(args.variant, path), load_vehicle(path))
        summary = res.summary()
        if plot:
            from sbw_can.sim.plot import plot_result

            plot_result(res, plot)
            summary["plot"] = str(outs.final(plot))
    if args.json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key:>22s}: {value}")
    return 0
