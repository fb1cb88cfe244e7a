"""`sbw-can identify`: the model's unknown parameters from the vehicle's own fault-free logs."""

from __future__ import annotations

import argparse
from pathlib import Path

from sbw_can.cli.vehicle import add_profile

HOLDOUT_EVERY = 5  # every 5th log is held out to test the fit (as calibrate holds out)
MIN_SEGMENT_S = 2.0  # a stretch of valid samples shorter than this is not fit


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "identify",
        help="fit the model's unknown parameters to your own fault-free logs; write a vehicle file",
        description="Fit eq. (1)-(4)'s cornering stiffnesses (the bicycle's yaw rate on the measured "
        "steer angle), the steering's inertia, damping and trail and, with the driver's torque on the "
        "bus, the actuator effort's torque per unit (the filtered torque balance), and the steering "
        "ratio where the steer angle is the handwheel's; what the logs do not excite is warned of and "
        "held at the profile's vehicle file. Every 5th log (at least one of two or more; "
        "--holdout-every) is held out and the fit's prediction quality on it printed. The file "
        "written is a vehicle file: point the profile's `vehicle` at it, then `sbw-can calibrate`.",
    )
    p.add_argument("logs", type=Path, nargs="+", metavar="LOG", help="fault-free candump logs of the vehicle")
    add_profile(p, "its vehicle file holds what is known (mass, axles, yaw inertia) and the start")
    p.add_argument(
        "--output", type=Path, required=True, metavar="FILE.toml", help="the vehicle file to write"
    )
    p.add_argument(
        "--holdout-every", type=int, default=HOLDOUT_EVERY, metavar="N",
        help=f"hold out every Nth log to test the fit (default {HOLDOUT_EVERY}; 0: none, all are fit)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def _segments(series, profile, p, name: str):
    """The log's stretches where every input of the fit is valid and the speed in the
    model's range, each of at least MIN_SEGMENT_S, as identify.Log records."""
    import numpy as np

    from sbw_can.sim.identify import Log

    need = [
        "steer_angle",
        "yaw_rate",
        "speed",
        *(q for q in ("actuator", "driver_torque") if series.get(q) is not None),
    ]
    ok = np.all([np.isfinite(series.values[q]) for q in need], axis=0)
    v = series.values["speed"]
    ok &= (v >= p.v_min_m_s) & (v <= p.v_max_m_s)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if (b - a) * profile.step_s < MIN_SEGMENT_S:
            continue
        cut = {q: series.values[q][a:b] for q in need}
        out.append(Log(f"{name}[{a}:{b}]", profile.step_s, cut["steer_angle"], cut.get("actuator"),
                       cut["yaw_rate"], cut["speed"], cut.get("driver_torque")))  # fmt: skip
    return out


def run(args: argparse.Namespace) -> int:
    import json
    import math
    import time

    from sbw_can.bus.profile import load_profile
    from sbw_can.cli import Outputs
    from sbw_can.diag.series import read_series
    from sbw_can.sim.identify import identify
    from sbw_can.sim.params import load_vehicle, vehicle_toml

    start = time.monotonic()
    for log in args.logs:
        if not log.is_file():
            raise ValueError(f"cannot read {log}: no such file")
    profile = load_profile(args.profile)
    p = load_vehicle(profile.vehicle_path)
    steer = profile.quantities["steer_angle"]
    # the angle is the handwheel's over the profile's ratio: that ratio is fit too
    ratio = profile.quantities["handwheel"].to_si / steer.to_si if steer.from_handwheel else None
    every = args.holdout_every
    if every < 0:
        raise ValueError(f"--holdout-every {every}: give 0 (none held out) or a positive N")
    held = set(range(every - 1, len(args.logs), every)) if every and len(args.logs) > 1 else set()
    if every and len(args.logs) > 1 and not held:
        held = {len(args.logs) - 1}
    fit, test = [], []
    for j, log in enumerate(args.logs):
        segs = _segments(read_series(log, profile), profile, p, log.name)
        (test if j in held else fit).extend(segs)
    if not fit:
        raise ValueError(
            f"no stretch of {MIN_SEGMENT_S:g} s or more with every input valid in the fit's logs"
        )
    res = identify(p, fit, test, ratio)
    with Outputs(inputs=args.logs) as outs:
        out = outs.add(args.output, "--output")
        notes = {e.name: f"identified ± {e.half_width:.3g} (95 %)" for e in res.estimates if e.used}
        header = (
            f"Identified by sbw-can identify from {len(fit)} stretch(es) of "
            f"{len(args.logs) - len(held)} log(s)\n"
            f"of {profile.name!r}; what is not marked is the file's {profile.vehicle_path}.\n"
            + "".join(f"warning: {w}\n" for w in res.warnings)
        )
        assert out is not None and res.params is not None
        if "C3_N_m_rad" in notes:
            notes["t_p_m"] = notes["t_m_m"] = "the identified trail, split as the file splits it"
        if "torque_per_amp_N_m_A" in notes:
            notes["k_m_N_m_A"] = "the identified torque per ampere over r_s r_p r_g eta"
        out.write_text(vehicle_toml(res.params, notes, header))
    report = {
        "profile": profile.name,
        "logs_fit": len(args.logs) - len(held),
        "logs_held_out": len(held),
        "stretches_fit": len(fit),
        "estimates": [
            {
                "name": e.name,
                "value": e.value,
                "ci95_half_width": e.half_width,
                "file_value": e.file_value,
                "used": e.used,
                "why_held": e.why,
            }
            for e in res.estimates
        ],
        "coulomb_friction_N_m": res.friction_N_m if math.isfinite(res.friction_N_m) else None,
        "held_out_quality": res.quality,
        "warnings": res.warnings,
        "output": str(args.output),
        "seconds": time.monotonic() - start,
    }
    if args.json:
        print(json.dumps(report))
        return 0
    fits = f"{report['logs_fit']} log(s) fit ({len(fit)} stretches)"
    print(f"profile {profile.name!r}: {fits}, {len(held)} held out")
    for e in res.estimates:
        print(e.line())
    if res.quality:
        q = res.quality
        print(f"held out: yaw rate simulated rms {q['yaw_sim_rms']:.2e} rad/s (R^2 {q['yaw_sim_r2']:.4f}); "
              f"one step: yaw rate rms {q['yaw_step_rms']:.2e} rad/s (R^2 {q['yaw_step_r2']:.3f}), "
              f"steer angle rms {q['steer_step_rms']:.2e} rad (R^2 {q['steer_step_r2']:.3f})")  # fmt: skip
    for w in res.warnings:
        print(f"warning: {w}")
    print(f"wrote {args.output} in {report['seconds']:.1f} s")
    return 0
