"""The `sbw-can` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from sbw_can import plant
from sbw_can.maneuvers import MANEUVERS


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


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="offline simulation: truth plant + driver -> diagnostic core")
    p.add_argument("--fault", choices=plant.FAULTS, default="none")
    p.add_argument(
        "--magnitude",
        type=_finite,
        default=None,
        help="deg, deg/s, A, or fraction of k_m lost; default the paper's 1 deg, 2.8 deg/s, 5 A, 0.5",
    )
    p.add_argument("--onset", type=_finite, default=5.0, help="fault onset, s (default 5, as the paper)")
    p.add_argument("--speed", type=_positive(float), default=6.5, help="vehicle speed, m/s (default 6.5)")
    p.add_argument("--maneuver", choices=MANEUVERS, default="slalom", help="default: the paper's slalom")
    p.add_argument("--duration", type=_positive(float), default=10.0, help="s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mismatch", type=float, default=0.10, help="truth-plant parameter spread (default 0.10)")
    p.add_argument("--variant", default=None, help="calibration variant of calibration.toml (paper, shipped)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png")


def _cmd_simulate(args: argparse.Namespace) -> int:
    from sbw_can.design import default_calibration
    from sbw_can.simulate import Scenario, run_scenario

    sc = Scenario(
        fault=args.fault,
        magnitude=args.magnitude,
        onset_s=args.onset,
        speed_m_s=args.speed,
        maneuver=args.maneuver,
        duration_s=args.duration,
        seed=args.seed,
        mismatch=args.mismatch,
    )
    res = run_scenario(sc, default_calibration(args.variant))
    summary = res.summary()
    if args.plot:
        from sbw_can.plot import plot_result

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

    from sbw_can import design
    from sbw_can.params import load_settings, load_vehicle

    p = load_vehicle()
    choice = design.choice_from_settings(load_settings(), args.variant)
    if args.sweep:
        from sbw_can.sweep import format_rows, plot_rows, sweep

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
    from sbw_can.params import load_settings
    from sbw_can.thresholds import bundled_settings_path, format_table, recompute, write_section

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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sbw-can", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_simulate(sub)
    _add_design(sub)
    _add_thresholds(sub)
    return parser


COMMANDS = {"simulate": _cmd_simulate, "design": _cmd_design, "thresholds": _cmd_thresholds}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except ValueError as exc:
        print(f"sbw-can {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
