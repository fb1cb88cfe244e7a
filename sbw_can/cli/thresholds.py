"""`sbw-can thresholds`: the thresholds recomputed from fault-free runs."""

from __future__ import annotations

import argparse

from sbw_can.cli import add_variant, positive


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "thresholds", help="recompute thresholds from fault-free runs (takes a minute or more)"
    )
    add_variant(p)
    p.add_argument(
        "--seeds", type=positive(int), default=20, help="fault-free runs per speed and manoeuvre (default 20)"
    )
    p.add_argument(
        "--duration", type=positive(float), default=60.0, help="length of each run, s (default 60)"
    )
    p.add_argument("--write", action="store_true", help="write the fit into the bundled calibration.toml")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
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
