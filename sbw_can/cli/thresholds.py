"""`sbw-can thresholds`: the thresholds recomputed from fault-free runs."""

from __future__ import annotations

import argparse
from pathlib import Path

from sbw_can.cli import add_variant, check_variant, positive

# The campaign `--write` accepts at least (sbw_can.sim.thresholds.MIN_WRITE_*, not
# imported here: parsing stays light).
MIN_SEEDS, MIN_DURATION_S = 20, 60.0


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "thresholds",
        help="recompute thresholds from fault-free runs (takes a minute or more)",
        description="Recompute the thresholds from fault-free runs (every speed breakpoint x manoeuvre x "
        "seed) and print them. --write stores the fit in a user settings file, a copy of the settings "
        "in use with this variant's thresholds replaced; the programs run with it when "
        "SBW_CAN_SETTINGS names it (SBW_CAN_SETTINGS=FILE sbw-can replay ...; in a systemd unit: "
        "Environment=SBW_CAN_SETTINGS=FILE). The installed package's own calibration.toml is never "
        "written.",
    )
    add_variant(p)
    p.add_argument(
        "--seeds", type=positive(int), default=20, help="fault-free runs per speed and manoeuvre (default 20)"
    )
    p.add_argument(
        "--duration", type=positive(float), default=60.0, help="length of each run, s (default 60)"
    )
    p.add_argument(
        "--write",
        nargs="?",
        const="",
        default=None,
        metavar="FILE",
        help="write the fit into FILE (default: $SBW_CAN_SETTINGS if set, else "
        "$XDG_CONFIG_HOME/sbw-can/calibration.toml, ~/.config when unset); refused for a campaign "
        f"under {MIN_SEEDS} seeds x {MIN_DURATION_S:g} s (the shipped thresholds' campaign: fewer or "
        "shorter runs under-sample the worst fault-free peak the thresholds stand on)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os

    from sbw_can.cli import check_run
    from sbw_can.sim.calibration import SETTINGS_ENV, settings_path, user_settings_path
    from sbw_can.sim.params import load_settings
    from sbw_can.sim.scenario import Scenario
    from sbw_can.sim.thresholds import (
        check_campaign,
        format_table,
        in_package,
        recompute,
        write_section,
    )

    check_variant(args.variant)
    check_run(Scenario(duration_s=args.duration), live=False, core=True, workers=min(os.cpu_count() or 1, 8))
    target = None
    if args.write is not None:
        check_campaign(args.seeds, args.duration)
        target = Path(args.write) if args.write else settings_path() or user_settings_path()
        if target.is_dir():
            raise ValueError(f"cannot write {target}: it is a directory")
        if in_package(target):
            raise ValueError(f"{target} is inside the installed package: give a user file, --write FILE")
    choice, stats, fixed, adaptive = recompute(
        args.variant, seeds=range(args.seeds), duration_s=args.duration
    )
    print(f"variant {choice.variant}, {args.seeds} seeds x {args.duration:g} s per speed and manoeuvre")
    print(format_table(stats, fixed, adaptive))
    settings = load_settings(settings_path())
    var = settings["variant"][choice.variant]
    use_adaptive = bool(var.get("adaptive_thresholds", False))
    thr = adaptive if use_adaptive else fixed
    blocks = []
    if var.get("evaluation", "threshold") == "cusum":  # its change detection, on these thresholds
        from sbw_can.sim.campaign import with_thresholds
        from sbw_can.sim.cusum import fit_cusum, format_fit, render_section

        fit = fit_cusum(with_thresholds(choice, thr), seeds=range(args.seeds), duration_s=args.duration)
        print(format_fit(fit))
        blocks.append(("cusum", render_section(choice.variant, fit)))
    if choice.slow_tau_s > 0:  # its slow channel, from the same runs
        from sbw_can.sim.campaign import fit_slow
        from sbw_can.sim.thresholds import format_slow, render_slow_section

        slow = fit_slow(stats)
        print(format_slow(slow))
        blocks.append(("slow", render_slow_section(choice.variant, slow)))
    if target is not None:
        write_section(target, choice.variant, thr, settings_path(), blocks=tuple(blocks))
        kind = "adaptive" if use_adaptive else "fixed"
        extra = "".join(f" and its {'CUSUM fit' if k == 'cusum' else 'slow schedule'}" for k, _ in blocks)
        print(f"wrote thresholds.{choice.variant} ({kind}){extra} to {target}")
        if settings_path() is None or os.path.realpath(settings_path()) != os.path.realpath(target):
            print(f"the programs run with it when {SETTINGS_ENV}={target} is set")
    return 0
