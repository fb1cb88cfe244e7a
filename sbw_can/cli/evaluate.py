"""`sbw-can evaluate`: the diagnosis measured over a campaign, written as a report."""

from __future__ import annotations

import argparse
from pathlib import Path

from sbw_can.cli import finite
from sbw_can.cli.fleet import add_workers
from sbw_can.cli.vehicle import add_profile

CAMPAIGN_VARIANTS = "shipped,paper-rule,paper"  # the simulated campaign's; with LOGs, one or the file's


def _faults(text: str) -> tuple[tuple[str, float], ...]:
    """An argparse type: FAULT:MAGNITUDE,... of the bus's faults (sbw_can.bus.inject)."""
    from sbw_can.bus.inject import FAULTS

    out = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        name, _, size = item.partition(":")
        if name not in FAULTS:
            raise argparse.ArgumentTypeError(f"{name!r}: not a fault of the bus; one of {', '.join(FAULTS)}")
        try:
            out.append((name, finite(size)))
        except (argparse.ArgumentTypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{item!r}: FAULT:MAGNITUDE, a finite magnitude") from None
    if not out:
        raise argparse.ArgumentTypeError("no fault given")
    return tuple(out)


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
        "every vehicle, refit at 2x noise. Given LOGs (a vehicle's fault-free logs: files, directories, "
        "globs), each is replayed as recorded (a diagnosis is a false alarm) and with each of --faults "
        "injected at the bus level (sbw-can inject) at --onset, one log a task (--workers, --scheduler); "
        "--output gets runs.csv, runs.parquet and report.json.",
    )
    p.add_argument(
        "inputs",
        nargs="*",
        metavar="LOG",
        help="a vehicle's fault-free logs (default: the simulated campaign)",
    )
    p.add_argument("--quick", action="store_true", help="the smaller plan (a few minutes)")
    p.add_argument("--output", type=Path, default=Path("report"), metavar="DIR", help="(default: report/)")
    p.add_argument(
        "--variants",
        default=CAMPAIGN_VARIANTS,
        help="calibration variants, side by side (default shipped,paper-rule,paper)",
    )
    p.add_argument(
        "--calibration",
        default=None,
        metavar="{vehicle,shipped,FILE}",
        help="thresholds from each vehicle's own fault-free runs (vehicle, default) or the shipped "
        "file's (shipped); with LOGs the file `sbw-can calibrate` wrote (default: the shipped one)",
    )
    add_workers(p)
    add_profile(p, "with LOGs")
    p.add_argument(
        "--faults", type=_faults, default=None, metavar="FAULT:MAGNITUDE,...",
        help="with LOGs, the faults injected into each (default: the paper's sizes, "
        "steer-angle-bias:1,yaw-rate-bias:2.8,current-sensor-bias:5)",
    )  # fmt: skip
    p.add_argument(
        "--onset", type=finite, default=None, metavar="S",
        help="with LOGs, the faults' onset in s after each log's first frame (default: its middle)",
    )  # fmt: skip
    p.add_argument(
        "--key-dir", type=Path, default=None, metavar="DIR", help="with LOGs: a secured profile's keys"
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.inputs:
        return run_logs(args)
    for option in ("scheduler", "faults", "onset", "key_dir", "profile", "processes"):
        if getattr(args, option) not in (None, False):
            raise ValueError(f"--{option.replace('_', '-')} is for LOGs: give the logs to evaluate on")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers {args.workers}: the campaign's processes, at least 1")
    args.calibration = args.calibration or "vehicle"
    return run_campaign(args)


def run_campaign(args: argparse.Namespace) -> int:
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


def run_logs(args: argparse.Namespace) -> int:
    """The plan's faults injected into each log and replayed: runs.csv, runs.parquet and
    report.json in --output; the summary on stdout."""
    import json

    from sbw_can.cli.fleet import on_terminal, path_options, where
    from sbw_can.fleet.evaluate import PAPER_FAULTS, EvaluateSettings, evaluate_log, summary
    from sbw_can.fleet.inputs import expand
    from sbw_can.fleet.run import map_logs, session
    from sbw_can.fleet.task import ReplaySettings, setup

    if args.calibration == "vehicle" or args.quick:
        raise ValueError("with LOGs, --calibration is the file `sbw-can calibrate` wrote from the vehicle's "
                         "fault-free logs (or shipped), and --quick is the simulated campaign's")  # fmt: skip
    variants = [v for v in args.variants.split(",") if v]
    if args.variants != CAMPAIGN_VARIANTS and len(variants) != 1:
        raise ValueError("with LOGs, --variants names one variant (default: the calibration's)")
    cal = None if args.calibration in (None, "shipped") else str(Path(args.calibration).resolve())
    opt = path_options(args, "profile", "key_dir")
    variant = variants[0] if args.variants != CAMPAIGN_VARIANTS else None
    s = EvaluateSettings(ReplaySettings(calibration=cal, variant=variant, **opt), args.faults or PAPER_FAULTS,
                         args.onset)  # fmt: skip
    setup(s.replay)  # here first: bad settings are one error, not a row per log
    paths = [str(p) for p in expand(args.inputs)]
    with session(*where(args, len(paths))) as client:
        bar = "evaluate" if on_terminal(args) else None
        results = map_logs(client, evaluate_log, paths, s, progress=bar)
    rows = []
    for p, r in zip(paths, results, strict=True):
        rows += [{"path": p, "fault": "none", "verdict": "error", "error": f"{type(r).__name__}: {r}"}] \
            if isinstance(r, BaseException) else r  # fmt: skip
    out = summary(rows)
    args.output.mkdir(parents=True, exist_ok=True)
    _write(rows, args.output)
    (args.output / "report.json").write_text(json.dumps({"summary": out, "rows": rows}, indent=1))
    if args.json:
        print(json.dumps(out))
        return 0
    f = out["fault_free"]
    print(f"{f['logs']} logs as recorded, {f['bus_hours']:.3f} h: {f['false_alarms']} false alarms"
          + ("" if out["unreadable"] == 0 else f"; {out['unreadable']} logs unreadable")
          + ("" if f["not_diagnosed"] == 0 else f"; {f['not_diagnosed']} logs not diagnosed, no fault "
             "injected (the monitor was never ACTIVE on them: runs.csv says why)"))  # fmt: skip
    for name, g in out["faults"].items():
        delay = "" if g["delay_median_s"] is None else f", delay median {g['delay_median_s']:.3f} s"
        errors = f", {g['error']} not run (see runs.csv)" if g["error"] else ""
        print(f"{name}: {g['runs']} runs, {g['named']} named, {g['unisolated']} unisolated, {g['missed']} "
              f"missed, {g['wrong_component']} wrong component, {g['early']} early"
              f"{errors}{delay}")  # fmt: skip
    print(f"wrote {args.output / 'runs.csv'}, runs.parquet and report.json")
    return 0


def _write(rows: list[dict], out: Path) -> None:
    import csv

    import pyarrow as pa
    import pyarrow.parquet as pq

    names = list(dict.fromkeys(k for r in rows for k in r))
    full = [{k: r.get(k) for k in names} for r in rows]
    pq.write_table(pa.Table.from_pylist(full), out / "runs.parquet")
    with open(out / "runs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        w.writerows({k: "" if v is None else v for k, v in r.items()} for r in full)
