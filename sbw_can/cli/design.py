"""`sbw-can design`: the model, observer gains and poles; --sweep: isolation vs noise ratio."""

from __future__ import annotations

import argparse
from pathlib import Path

from sbw_can.cli import Outputs, add_variant, check_variant, positive


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser("design", help="model, observer gains and poles; --sweep: isolation vs noise ratio")
    p.add_argument(
        "--speed", type=positive(float), default=6.5, help="vehicle speed of the model, m/s (default 6.5)"
    )
    add_variant(p)
    p.add_argument("--sweep", action="store_true", help="sweep observer 2's noise ratio (takes minutes)")
    p.add_argument(
        "--ratios",
        type=positive(float),
        nargs="+",
        default=[1e4, 1e5, 1e6, 3e6, 1e7, 3e7, 1e8, 3e8],
        help="--sweep: noise ratios, A^2/(rad/s)^2 (default 1e4 ... 3e8)",
    )
    p.add_argument(
        "--speeds",
        type=positive(float),
        nargs="+",
        default=[6.5, 15.0, 30.0],
        help="--sweep: vehicle speeds, m/s (default 6.5 15 30)",
    )
    p.add_argument("--seeds", type=positive(int), default=10, help="--sweep: seeds per point (default 10)")
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="FILE.png",
        help="--sweep: isolation vs noise ratio, as PNG",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sbw_can.sim import design
    from sbw_can.sim.calibration import settings_path
    from sbw_can.sim.params import load_settings, load_vehicle

    p = load_vehicle()
    check_variant(args.variant)
    choice = design.choice_from_settings(load_settings(settings_path()), args.variant)
    for v in args.speeds if args.sweep else (args.speed,):
        if not p.v_min_m_s <= v <= p.v_max_m_s:
            raise ValueError(
                f"speed {v:g} m/s is outside the calibration grid, {p.v_min_m_s:g}-{p.v_max_m_s:g} m/s "
                "(the vehicle file's limits; the core is SUSPENDED outside)"
            )
    if args.sweep:
        from sbw_can.sim.sweep import format_rows, plot_rows, sweep

        with Outputs() as outs:
            plot = outs.add(args.plot, "--plot", plot=True)
            rows = sweep(choice, args.ratios, args.speeds, n_seeds=args.seeds)
            print(format_rows(rows))
            if plot:
                plot_rows(rows, plot)
                print(f"plot: {outs.final(plot)}")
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
