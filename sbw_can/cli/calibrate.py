"""`sbw-can calibrate`: thresholds set from the user's own fault-free logs, as the paper did."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from sbw_can.cli import add_variant, check_variant, positive
from sbw_can.cli.fleet import add_workers, on_terminal, path_options
from sbw_can.cli.vehicle import add_profile

HOLDOUT_EVERY = 5  # every 5th log is held out to test the fit (at least one)
NOISE_SIGMAS = 5.0  # rho_b's threshold at least this many sigmas of its filtered noise


def _margin(text: str) -> float:
    """An argparse type: a margin of at least 1; below, thresholds sit under the samples."""
    value = positive(float)(text)
    if value < 1.0:
        raise argparse.ArgumentTypeError(f"margin {text} below 1: the thresholds would sit under the samples")
    return value


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "calibrate",
        help="set the thresholds from your own fault-free logs; test them on logs held out",
        description="Measure the yaw-rate sensor's noise on fault-free logs of the vehicle (it "
        "scales the observers' noise ratios Q/R from the design's reference noise), replay the "
        "logs, collect the filtered residuals and the driver's excitation per speed bin, and set "
        "each bin's thresholds a margin above its worst sample (the paper's procedure; adaptive or "
        f"fixed as the variant says). Every {HOLDOUT_EVERY}th log (at least one) is held out: fit "
        "without it, it is replayed with that fit and its false diagnoses are reported; the file "
        "written holds the fit on all logs. A bin with less than a minute of data stays "
        "uncalibrated (the core is SUSPENDED there). Logs too short (under 10 s diagnosed), or a "
        "set with no manoeuvre (too quiet), are refused. replay and monitor take the file with "
        "--calibration.",
    )
    p.add_argument(
        "inputs", nargs="+", metavar="LOG",
        help="fault-free candump logs of the vehicle: files (.gz too), directories, globs",
    )  # fmt: skip
    add_profile(p)
    p.add_argument(
        "--output", type=Path, required=True, metavar="FILE.toml", help="the calibration file to write"
    )
    p.add_argument(
        "--margin",
        type=_margin,
        default=None,
        help="thresholds over the worst sample (default 1.25; a slow channel's schedule keeps its 2)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    add_variant(p)
    add_workers(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from sbw_can.cli import Outputs
    from sbw_can.cli.fleet import where
    from sbw_can.fleet.inputs import expand
    from sbw_can.fleet.run import session

    check_variant(args.variant)
    args.logs = expand(args.inputs)
    if len(args.logs) < 2:
        raise ValueError("give at least two logs: one or more are held out to test the fit")
    with Outputs(inputs=tuple(args.logs)) as outs:
        out = outs.add(args.output, "--output")
        with session(*where(args, len(args.logs))) as client:
            report = calibrate(args, out, client)
    if args.json:
        print(json.dumps(report))
    else:
        print(format_report(report, args.output))
    return 0


def calibrate(args: argparse.Namespace, out: Path, client: Any = None) -> dict:
    """Fit, test on the held-out logs, write the file; the report as a dict. Each pass over
    the logs runs on `client`'s Dask cluster, or (None) in this process."""
    import dataclasses
    import functools
    import json
    import math
    import operator

    import numpy as np

    from sbw_can.bus.logs import LogError
    from sbw_can.bus.profile import load_profile
    from sbw_can.cli.vehicle import spec_of
    from sbw_can.diag.inputs import NotDiagnosableError
    from sbw_can.fleet.calibrate import cusum_peak, cusum_sums, held_out
    from sbw_can.fleet.calibrate import noise as log_noise
    from sbw_can.fleet.calibrate import probe as probe_log
    from sbw_can.fleet.run import map_logs
    from sbw_can.sim.calibration import settings_path
    from sbw_can.sim.campaign import (
        MARGIN,
        RESIDUALS,
        THRESHOLD_SPEEDS_M_S,
        fit_slow,
        fit_thresholds,
        with_slow,
        with_thresholds,
    )  # fmt: skip
    from sbw_can.sim.cusum import CUSUM_K, HORIZON_H, CusumFit, finish, fit_ar2, render_section
    from sbw_can.sim.design import DesignChoice, choice_from_settings, design, filtered_noise_gain
    from sbw_can.sim.params import load_settings, load_vehicle
    from sbw_can.sim.thresholds import (
        MIN_BIN_S,
        MIN_LOG_ACTIVE_S,
        QUIET_EXCITATION_DEG,
        bin_edges,
        log_stats,
        render_slow_section,
        slow_staircase,
        staircase,
        write_section,
    )

    profile = load_profile(args.profile)
    try:
        spec_of(profile)  # here first: a profile the monitor cannot diagnose with is one error
    except NotDiagnosableError as exc:
        raise ValueError(
            f"{exc}; without residuals there are "
            "no thresholds to set (sbw-can replay LOG --profile P shows what the logs hold)"
        ) from exc
    settings = load_settings(settings_path())
    variant = args.variant or settings["default_variant"]
    # designed at the profile's step, for its vehicle file
    choice = dataclasses.replace(
        choice_from_settings(settings, variant, cusum_fit=False), T_s_s=profile.step_s
    )
    # a slow channel's schedule is fitted on these logs too (its estimates run undecided)
    with_slow_channel = choice.slow_tau_s > 0
    choice = dataclasses.replace(choice, slow_speeds_m_s=())
    # a variant's change detection is whitened on these logs too, after their thresholds
    with_cusum = settings["variant"][variant].get("evaluation", "threshold") == "cusum"
    choice = dataclasses.replace(choice, cusum_ar=(), cusum_h=())
    logs = [str(p) for p in args.logs]
    bar = on_terminal(args)  # a bar per pass over the logs
    profile_path = path_options(args, "profile")["profile"]

    def each(fn, *settings, only: list[int] | None = None) -> list:
        """fn's result for every log (or those at `only`), here or on the cluster; a log
        that cannot be read is a line of one error naming every such log."""
        chosen = [logs[k] for k in (range(len(logs)) if only is None else only)]
        results = map_logs(client, fn, chosen, profile_path, *settings, progress=fn.__name__ if bar else None)
        bad = [f"{log}: {r}" for log, r in zip(chosen, results, strict=True) if isinstance(r, BaseException)]
        for r in results:
            if isinstance(r, BaseException) and not isinstance(r, (LogError, OSError, ValueError, EOFError)):
                raise r  # not the log's fault: a defect, shown whole
        if bad:
            raise ValueError("cannot calibrate:\n  " + "\n  ".join(bad))
        return results

    noises = each(log_noise)

    def noise_rms(quantity: str) -> tuple[float, float]:
        """(white noise rms, quantisation rms q / sqrt(12)) of a quantity on these logs, SI."""
        mapped = profile.quantities[quantity]
        noise = [r[quantity] for r in noises]
        n = sum(k for _, k in noise)
        if n < 3:
            raise ValueError(f"cannot calibrate: no {mapped.message} frames in the logs to measure noise on")
        quantisation = abs(mapped.lsb_si) / math.sqrt(12.0)
        return max(math.sqrt(sum(s * s * k for s, k in noise if k >= 3) / n), quantisation), quantisation

    # The yaw-rate sensor's noise on these logs sets the observers' noise ratios Q/R; its
    # quantisation (q^2 / 12, q the DBC's resolution) is the floor of what is measured.
    yaw_noise, quantisation = noise_rms("yaw_rate")
    steer_noise, _ = noise_rms("steer_angle")
    ref = math.radians(float(settings["core"].get("yaw_noise_deg_s", math.degrees(yaw_noise))))
    scale = (ref / yaw_noise) ** 2 if yaw_noise > 0 else 1.0
    choice = dataclasses.replace(
        choice, ratio1=choice.ratio1 * scale, ratio2=choice.ratio2 * scale, ratio3=choice.ratio3 * scale
    )
    adaptive = bool(settings["variant"][variant].get("adaptive_thresholds", False))
    margin = args.margin or MARGIN
    vehicle = load_vehicle(profile.vehicle_path)
    speeds = THRESHOLD_SPEEDS_M_S
    edges = bin_edges(speeds, vehicle.v_min_m_s, vehicle.v_max_m_s)
    # The probe: the variant's observers with thresholds no residual reaches, so that
    # nothing latches and every step's residuals, excitation and speed come out.
    never = (1e3,) * len(choice.threshold_speeds_m_s)
    zero = (0.0,) * len(never)
    probe = design(vehicle, dataclasses.replace(
        choice, threshold1_rad=never, threshold2_rad=never, threshold3_rad=never, threshold_b_rad_s=never,
        threshold_gain1=zero, threshold_gain2=zero, threshold_gain3=zero, threshold_gain_b=zero,
    ))  # fmt: skip
    # the residuals the variant's rule decides on (columns of the replay's rho_deg)
    rule = ("rho1", "rho3", "rhob") if choice.isolation == "signature" else ("rho1", "rho2")
    used = [RESIDUALS.index(name) for name in rule]
    T_s = probe.T_s_s
    probed = each(probe_log, probe, margin, with_slow_channel, edges)
    problems = [
        f"{log}: diagnosed (ACTIVE) for {r.active_s:.1f} s of {r.steps * T_s:.1f} s, fewer than "
        f"{MIN_LOG_ACTIVE_S:g} s: too short to calibrate on ({r.frames} frames read)"
        for log, r in zip(logs, probed, strict=True)
        if r.active_s < MIN_LOG_ACTIVE_S
    ]
    e_max = max(r.excitation_max_deg for r in probed)
    if not problems and e_max < QUIET_EXCITATION_DEG:
        problems.append(
            f"the driver's filtered steering activity never exceeds {e_max:.3f} deg in these logs "
            f"(< {QUIET_EXCITATION_DEG:g}): no manoeuvre, too quiet to calibrate on (thresholds set on "
            "noise alone false-alarm at the first lane change); add logs with steering"
        )
    if problems:
        raise ValueError("cannot calibrate:\n  " + "\n  ".join(problems))

    # Each residual's least thr0: NOISE_SIGMAS of its sensor's noise through H(s), the steer
    # angle's in rho1 and rho2 (rho3 has no measurement in it), the yaw rate's in rho_b. The
    # fit's line can leave less: on an EPS car the handwheel is the steer sensor, so E holds
    # that sensor's noise and a line thr0 ~ 0 + g E set noise against noise (false alarms
    # in a quarter of the runs); and where rho_b's allowance covers every sample the fit
    # leaves thr0 = 0, a threshold of 0 whenever the driver holds still.
    floor = np.zeros(len(RESIDUALS))
    for name, sigma in (("rho1", steer_noise), ("rho2", steer_noise), ("rhob", yaw_noise)):
        floor[RESIDUALS.index(name)] = NOISE_SIGMAS * sigma * filtered_noise_gain(T_s)

    def fit(chosen: list[int]):
        sums = functools.reduce(operator.add, (probed[k].bins for k in chosen))  # in path order
        stats, seconds = log_stats(sums, speeds, T_s)
        covered = seconds >= MIN_BIN_S
        thr = staircase(fit_thresholds(stats, adaptive, margin, floor), edges, covered)
        slow = slow_staircase(fit_slow(stats), edges, covered) if with_slow_channel else None
        return (thr, slow), covered, seconds, stats

    held = [k for k in range(len(logs)) if k % HOLDOUT_EVERY == HOLDOUT_EVERY - 1] or [len(logs) - 1]
    kept = [k for k in range(len(logs)) if k not in held]

    def with_fit(chosen: list[int], fitted) -> tuple[DesignChoice, CusumFit | None]:
        """The variant on these thresholds (and slow schedule); its change detection fitted
        on these logs."""
        thr, slow = fitted
        on = with_thresholds(choice, thr)
        on = on if slow is None else with_slow(on, slow)
        if not with_cusum:
            return on, None
        cal = design(vehicle, on)
        sums = functools.reduce(operator.add, each(cusum_sums, cal, only=chosen))
        ar = fit_ar2(sums)
        peaks = np.max(each(cusum_peak, cal, CUSUM_K, ar, only=chosen), axis=0)
        got = finish(sums, ar, peaks, CUSUM_K, HORIZON_H, profile.step_s, margin)
        return dataclasses.replace(on, cusum_k=got.k, cusum_ar=got.ar, cusum_h=got.h), got

    thr_kept, _, _, _ = fit(kept)
    cal_kept = design(vehicle, with_fit(kept, thr_kept)[0])
    holdout = each(held_out, cal_kept, tuple(used), only=held)
    (thr, slow), covered, seconds, stats = fit(list(range(len(logs))))
    _, cusum = with_fit(list(range(len(logs))), (thr, slow))
    deg = math.degrees
    bins = [
        {
            "speed_m_s": v, "from_m_s": float(edges[b]), "to_m_s": float(edges[b + 1]),
            "active_s": float(seconds[b]), "calibrated": bool(covered[b]),
            "rho1_deg": deg(thr.thr0[2 * b, 0]) if covered[b] else None,
            "rho2_deg": deg(thr.thr0[2 * b, 1]) if covered[b] else None,
            "gain1": float(thr.gain[2 * b, 0]) if covered[b] else None,
            "gain2": float(thr.gain[2 * b, 1]) if covered[b] else None,
            "rho3_deg": deg(thr.thr0[2 * b, 2]) if covered[b] else None,
            "rhob_deg_s": deg(thr.thr0[2 * b, 3]) if covered[b] else None,
            "gain3": float(thr.gain[2 * b, 2]) if covered[b] else None,
            "gainb": float(thr.gain[2 * b, 3]) if covered[b] else None,
            "worst_rho1_deg": deg(stats.peak[b, 0]) if seconds[b] else None,
            "worst_rho2_deg": deg(stats.peak[b, 1]) if seconds[b] else None,
        }
        for b, v in enumerate(speeds)
    ]  # fmt: skip
    false = sum(h["diagnosis"] != "NONE" for h in holdout)
    quote = json.dumps  # a JSON string or list of strings is a TOML one
    provenance = "\n".join([
        "[calibrated]",
        f"profile = {quote(profile.name)}",
        f'profile_fingerprint = "{profile.fingerprint}"',
        f'variant = "{variant}"',
        f"margin = {margin:g}",
        f"yaw_noise_deg_s = {math.degrees(yaw_noise):.4g}",
        f"yaw_quantisation_deg_s = {math.degrees(quantisation):.4g}",
        f"step_s = {profile.step_s:g}",
        f"noise_ratio_scale = {scale:.4g}",
        f"logs = {quote(logs)}",
        f"held_out = {quote([h['log'] for h in holdout])}",
        f"held_out_false_diagnoses = {false}",
        f"bins_m_s = [{', '.join(f'{v:g}' for v in speeds)}]",
        f"bin_active_s = [{', '.join(f'{s:.1f}' for s in seconds)}]",
    ])  # fmt: skip
    ratios = (choice.ratio1, choice.ratio2, choice.ratio3)
    blocks = [] if cusum is None else [("cusum", render_section(variant, cusum))]
    blocks += [] if slow is None else [("slow", render_slow_section(variant, slow))]
    write_section(
        out, variant, thr, settings_path(), provenance, fresh=True, ratios=ratios, make_default=True,
        blocks=tuple(blocks),
    )  # fmt: skip
    return {
        "profile": profile.name, "variant": variant, "margin": margin, "adaptive": adaptive,
        "logs": len(logs), "bins": bins, "yaw_noise_deg_s": math.degrees(yaw_noise),
        "yaw_quantisation_deg_s": math.degrees(quantisation), "step_s": profile.step_s,
        "yaw_noise_reference_deg_s": math.degrees(ref), "ratio1": choice.ratio1, "ratio2": choice.ratio2,
        "ratio3": choice.ratio3, "isolation": choice.isolation,
        "held_out": holdout, "held_out_false_diagnoses": false,
        "min_bin_s": MIN_BIN_S, "output": str(args.output),
        "cusum": None if cusum is None else {"h": cusum.h, "h_theory": cusum.h_theory, "peak": cusum.peak},
        "slow": slow is not None,
    }  # fmt: skip


def format_report(r: dict, output: Path) -> str:
    lines = [
        f"{r['logs']} logs, variant {r['variant']} ({'adaptive' if r['adaptive'] else 'fixed'} thresholds), "
        f"margin {r['margin']:g} over the worst sample",
        f"yaw-rate noise on the logs {r['yaw_noise_deg_s']:.3f} deg/s rms (the design's "
        f"{r['yaw_noise_reference_deg_s']:g}): noise ratios {r['ratio1']:.3g}, {r['ratio2']:.3g}",
        f"{'bin m/s':>14s} {'data s':>8s}  thresholds (deg: thr0 + g E)",
    ]
    for b in r["bins"]:
        span = f"{b['from_m_s']:.1f}-{b['to_m_s']:.1f}"
        if b["calibrated"]:
            what = f"rho1 {b['rho1_deg']:.3f} + {b['gain1']:.3f} E"
            what += f"   rho2 {b['rho2_deg']:.3f} + {b['gain2']:.3f} E"
            if r["isolation"] == "signature":
                what += f"   rho3 {b['rho3_deg']:.3f} + {b['gain3']:.3f} E"
                what += f"   rho_b {b['rhob_deg_s']:.3f} deg/s + {b['gainb']:.3f} E"
        else:
            what = (
                f"no data enough (< {r['min_bin_s']:g} s): SUSPENDED"
                if b["active_s"]
                else "no data: SUSPENDED"
            )
        lines.append(f"{span:>14s} {b['active_s']:8.1f}  {what}")
    for h in r["held_out"]:
        lines.append(
            f"held out {h['log']}: {h['diagnosis']} over {h['active_s']:.1f} s diagnosed, "
            f"{h['steps_over_threshold']} steps over a threshold"
        )
    lines.append(f"wrote {output}; use it with --calibration {output}")
    return "\n".join(lines)
