"""Statistical campaigns over seeds, speeds and manoeuvres.

- fault-free peaks of the residuals, from which thresholds are set as the paper
  did (no false positive over the runs, plus a stated margin);
- fault runs with the onset phase varied over a slalom period;
- the smallest detectable fault magnitude per fault and speed.

Runs are independent, so they are spread over the machine's cores.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from multiprocessing import get_context

import numpy as np

import firmware_model as fm
import firmware_model.layout as fm_layout
from sbw_can.sim.bounds import line_bound
from sbw_can.sim.design import SLOW_KEYS, DesignChoice, choice_from_settings, design
from sbw_can.sim.params import load_settings, load_vehicle
from sbw_can.sim.plant import default_sensors as plant_sensors
from sbw_can.sim.scenario import DESIGN_MISMATCH, NO_FAULT_SET, Scenario
from sbw_can.sim.simulate import run_scenario

# Breakpoints sit inside the calibrated 3-40 m/s so that speed noise does not suspend the
# core during the runs; the schedule is held constant beyond the end points.
THRESHOLD_SPEEDS_M_S = (3.5, 4.5, 6.5, 10.0, 15.0, 20.0, 30.0, 39.0)
MARGIN = 1.25  # thresholds = MARGIN x worst fault-free peak of the calibration runs
CAL_SEEDS = range(0, 20)  # seeds that set thresholds
VAL_SEEDS = range(1000, 1020)  # seeds that validate them (never used to set them)
SLALOM_PERIOD_S = 2.5  # the default (paper) slalom, 0.4 Hz


def pool_map(fn: Callable, items: Sequence, workers: int | None = None) -> list:
    """Map over a pool of forked workers; the parent first designs the calibrations and
    loads the compiled kernels, so the children inherit them instead of redoing it."""
    for choice in {item[0] for item in items}:
        run_scenario(Scenario(duration_s=0.1), calibration_for(choice))
    workers = workers or min(os.cpu_count() or 1, 8)
    if workers <= 1 or len(items) < 4:
        return [fn(x) for x in items]
    with ProcessPoolExecutor(workers, mp_context=get_context("fork")) as ex:
        return list(ex.map(fn, items, chunksize=max(1, len(items) // (4 * workers))))


_CAL: dict[DesignChoice, fm.Calibration] = {}


def calibration_for(choice: DesignChoice) -> fm.Calibration:
    if choice not in _CAL:
        _CAL[choice] = design(load_vehicle(), choice)
    return _CAL[choice]


# The residuals thresholds are set on, in the order of Trace.structured_abs and of the
# calibration's tables: rho1', rho2' (the paper's), rho3' and the bicycle's rho_b' (rad/s;
# its gains in rad/s per rad).
RESIDUALS = ("rho1", "rho2", "rho3", "rhob")
N_RES = len(RESIDUALS)
# Candidate threshold gains g per residual: 0-1 rad/rad for the angles; for the yaw-rate
# residual 0-10 (rad/s)/rad, the span of the bicycle's yaw gain V / (L (1 + K V^2)).
GAIN_GRID = np.linspace(0.0, 1.0, 201)[None, :] * np.array([1.0, 1.0, 1.0, 10.0])[:, None]
# The slow channel's offsets (firmware_model.drift), in its order rho_b, rho3, rho1, with
# the candidate gains of the same residuals (their g per rad of the command's slow level).
SLOW_RESIDUALS = ("rhob", "rho3", "rho1")
# The slow schedule's margin over the tightest fault-free line: 2, not the thresholds'
# 1.25. A sensor's drift moves the vehicle itself (the true steer angle leaves the
# command), and the model error that follows reached rho3's offset: at 1.25 the full
# plan named 15 wrong components at +-10 % mismatch; at 2, steer and yaw drifts at 6.5
# and 15 m/s (1,600 runs) named 0 wrong instead of 12, and 7 % fewer right.
SLOW_MARGIN = 2.0
SLOW_GAIN_GRID = GAIN_GRID[[RESIDUALS.index(name) for name in SLOW_RESIDUALS]]


@dataclass(frozen=True)
class NoFaultStats:
    """What a set of fault-free runs says about thresholds, per speed (arrays lead with speed).

    peak: (speeds, N_RES + 2) worst filtered |rho_j'| of RESIDUALS, then the unfiltered
    |rho1|, |rho2| (rad; rho_b's rad/s);
    bound: (speeds, N_RES, candidates) max_k(|rho_j'(k)| - g E(k)) for each candidate g of GAIN_GRID[j];
    mean_excitation: (speeds,) mean E over the active samples (rad);
    by_maneuver: (speeds, manoeuvres, N_RES + 2) worst peaks per manoeuvre;
    slow_bound, slow_mean_command: the same bound and mean level for the slow channel's
    offsets (SLOW_RESIDUALS) over the command's slow level; None where the variant has
    no slow channel.
    """

    speeds: tuple[float, ...]
    maneuvers: tuple[str, ...]
    peak: np.ndarray
    bound: np.ndarray
    mean_excitation: np.ndarray
    by_maneuver: np.ndarray
    slow_bound: np.ndarray | None = None
    slow_mean_command: np.ndarray | None = None


def stats_job(args: tuple[DesignChoice, Scenario]) -> tuple:
    choice, sc = args
    tr = run_scenario(sc, calibration_for(choice)).trace
    act = tr.status == fm.Status.ACTIVE
    if not act.any():
        raise ValueError(f"no active step in {sc}: speed outside the calibrated range?")
    f = tr.uncovered_abs(MARGIN)[act]  # fit_thresholds' margin
    e = tr.excitation_rad[act]
    peak = np.concatenate([f.max(axis=0), np.abs(tr.rho_raw_rad[act]).max(axis=0)])
    slow = np.abs(tr.slow[act])
    cmd = slow[:, fm_layout.SLC_CMD]
    offsets = slow[:, [fm_layout.SLC_B, fm_layout.SLC_3, fm_layout.SLC_1]]  # SLOW_RESIDUALS' order
    slow_bound = line_bound(offsets, cmd, SLOW_GAIN_GRID)
    return peak, line_bound(f, e, GAIN_GRID), float(e.mean()), slow_bound, float(cmd.mean())


def noise_fields(noise: float) -> dict[str, float]:
    """Scenario fields for `noise` times the plant's steer-angle and yaw-rate sensor noise."""
    sensors = plant_sensors()
    return {
        "yaw_noise_deg_s": noise * sensors.yaw_noise_deg_s,
        "steer_noise_deg": noise * sensors.steer_noise_deg,
    }


def fault_free_runs(
    speeds: Iterable[float],
    maneuvers: Iterable[str],
    seeds: Iterable[int],
    duration_s: float,
    noise: float,
    mismatch: float = DESIGN_MISMATCH,
    vehicle_seed: int | None = None,
) -> list[Scenario]:
    """Fault-free scenarios for every speed x manoeuvre x seed, in that order; `noise`
    scales the plant's steer-angle and yaw-rate sensor noise, `mismatch` is the spread of
    the vehicles about the parameter file: one per seed, or the one of `vehicle_seed`."""
    noisy = noise_fields(noise) if noise != 1.0 else {}
    return [
        Scenario(
            fault="none",
            speed_m_s=v,
            maneuver=m,
            duration_s=duration_s,
            seed=s,
            mismatch=mismatch,
            vehicle_seed=vehicle_seed,
            **noisy,
        )
        for v in speeds
        for m in maneuvers
        for s in seeds
    ]


def no_fault_stats(
    choice: DesignChoice,
    speeds: Iterable[float] = THRESHOLD_SPEEDS_M_S,
    maneuvers: Iterable[str] = NO_FAULT_SET,
    seeds: Iterable[int] = CAL_SEEDS,
    duration_s: float = 60.0,
    noise: float = 1.0,
    mismatch: float = DESIGN_MISMATCH,
    vehicle_seed: int | None = None,
) -> NoFaultStats:
    """Run fault-free scenarios for every speed x manoeuvre x seed and reduce them; `noise`,
    `mismatch` and `vehicle_seed` as in `fault_free_runs`."""
    speeds, maneuvers, seeds = tuple(speeds), tuple(maneuvers), tuple(seeds)
    jobs = [
        (choice, sc)
        for sc in fault_free_runs(speeds, maneuvers, seeds, duration_s, noise, mismatch, vehicle_seed)
    ]
    return reduce_stats(choice, speeds, maneuvers, len(seeds), pool_map(stats_job, jobs))


def reduce_stats(
    choice: DesignChoice, speeds: tuple[float, ...], maneuvers: tuple[str, ...], n_seeds: int, out: list
) -> NoFaultStats:
    """NoFaultStats from the `stats_job` results of fault_free_runs(speeds, maneuvers,
    n_seeds seeds ...), in that order: worst over manoeuvres and seeds, per speed."""
    shape = (len(speeds), len(maneuvers), n_seeds)
    peak = np.array([o[0] for o in out]).reshape(*shape, N_RES + 2)
    bound = np.array([o[1] for o in out]).reshape(*shape, N_RES, GAIN_GRID.shape[1])
    mean_e = np.array([o[2] for o in out]).reshape(shape)
    slow = choice.slow_tau_s > 0
    slow_bound = np.array([o[3] for o in out]).reshape(*shape, len(SLOW_RESIDUALS), -1) if slow else None
    slow_cmd = np.array([o[4] for o in out]).reshape(shape) if slow else None
    return NoFaultStats(
        speeds,
        maneuvers,
        peak.max(axis=(1, 2)),
        bound.max(axis=(1, 2)),
        mean_e.mean(axis=(1, 2)),
        peak.max(axis=2),
        None if slow_bound is None else slow_bound.max(axis=(1, 2)),
        None if slow_cmd is None else slow_cmd.mean(axis=(1, 2)),
    )


@dataclass(frozen=True)
class Thresholds:
    """Fitted schedule: thr_j = margin (thr0_j + g_j E); raw_j for the unfiltered residuals."""

    speeds: tuple[float, ...]
    thr0: np.ndarray  # (speeds, N_RES) rad (rho_b: rad/s), margin included
    gain: np.ndarray  # (speeds, N_RES) rad/rad (rho_b: rad/s per rad), margin included
    raw: np.ndarray  # (speeds, 2) rad, fixed thresholds of the unfiltered residuals
    margin: float


def fit_thresholds(
    stats: NoFaultStats, adaptive: bool, margin: float = MARGIN, floor: np.ndarray | None = None
) -> Thresholds:
    """The tightest line thr0 + g E above every fault-free sample, times the margin.

    g minimises the mean threshold over the runs, thr0(g) + g mean(E); `adaptive=False`
    forces g = 0, the paper's fixed threshold (then thr0 = worst peak). `floor` (per
    residual): the least thr0, where the samples leave none (sbw_can.cli.calibrate).
    """
    thr0, gain = _tightest(stats.bound, GAIN_GRID, stats.mean_excitation, adaptive)
    thr0 = thr0 if floor is None else np.fmax(thr0, floor[None, :])
    return Thresholds(stats.speeds, margin * thr0, margin * gain, margin * stats.peak[:, N_RES:], margin)


def _tightest(bound: np.ndarray, gains: np.ndarray, mean_e: np.ndarray, adaptive: bool) -> tuple:
    """Per speed and residual, the line of `bound` (speeds, residuals, candidates) with the
    least mean threshold thr0 + g mean(e) among those with thr0 > 0 (a line below zero at
    E = 0 is no threshold where the driver holds still); not adaptive: g = 0. Returns (thr0, g)."""
    thr0 = np.zeros(bound.shape[:2])
    gain = np.zeros_like(thr0)
    for s in range(bound.shape[0]):
        for j in range(bound.shape[1]):
            b = bound[s, j]
            q = int(np.argmin(np.where(b > 0, b + gains[j] * mean_e[s], np.inf))) if adaptive else 0
            thr0[s, j], gain[s, j] = b[q], gains[j, q]
    return thr0, gain


@dataclass(frozen=True)
class SlowThresholds:
    """The slow channel's schedule: thr_j = margin (thr0_j + g_j |command|) per speed, for
    the offsets of SLOW_RESIDUALS (rho_b's rad/s, the others' rad)."""

    speeds: tuple[float, ...]
    thr0: np.ndarray  # (speeds, 3), margin included
    gain: np.ndarray  # (speeds, 3), margin included


def fit_slow(stats: NoFaultStats, margin: float = SLOW_MARGIN) -> SlowThresholds:
    """The tightest line above every fault-free offset estimate, times the margin, as
    `fit_thresholds` sets the fast ones (always on the command: model error grows with it)."""
    if stats.slow_bound is None or stats.slow_mean_command is None:
        raise ValueError("these statistics hold no slow channel: the variant has slow_tau_s = 0")
    thr0, gain = _tightest(stats.slow_bound, SLOW_GAIN_GRID, stats.slow_mean_command, adaptive=True)
    return SlowThresholds(stats.speeds, margin * thr0, margin * gain)


def with_slow(choice: DesignChoice, slow: SlowThresholds) -> DesignChoice:
    n = len(SLOW_RESIDUALS)  # SLOW_KEYS: the thresholds in SLOW_RESIDUALS' order, then the gains
    tables = {name: tuple(float(t) for t in (slow.thr0 if q < n else slow.gain)[:, q % n])
              for q, (name, _) in enumerate(SLOW_KEYS)}  # fmt: skip
    return replace(choice, slow_speeds_m_s=tuple(float(v) for v in slow.speeds), **tables)


def with_thresholds(choice: DesignChoice, thr: Thresholds) -> DesignChoice:
    return replace(
        choice,
        threshold_speeds_m_s=tuple(float(v) for v in thr.speeds),
        threshold1_rad=tuple(float(t) for t in thr.thr0[:, 0]),
        threshold2_rad=tuple(float(t) for t in thr.thr0[:, 1]),
        threshold_gain1=tuple(float(t) for t in thr.gain[:, 0]),
        threshold_gain2=tuple(float(t) for t in thr.gain[:, 1]),
        threshold3_rad=tuple(float(t) for t in thr.thr0[:, 2]),
        threshold_gain3=tuple(float(t) for t in thr.gain[:, 2]),
        threshold_b_rad_s=tuple(float(t) for t in thr.thr0[:, 3]),
        threshold_gain_b=tuple(float(t) for t in thr.gain[:, 3]),
    )


def onset_for(seed_index: int, n_seeds: int, base_s: float = 5.0) -> float:
    """Onset phase varied evenly over one period of the (paper's) slalom."""
    return base_s + (seed_index + 0.5) / n_seeds * SLALOM_PERIOD_S


def current_flowing_onset(
    sc: Scenario, choice: DesignChoice, seed_index: int, n_seeds: int, level: float = 0.7
) -> float:
    """An onset at which the motor current is at least `level` of its peak over the period.

    A drop of the motor constant is a multiplicative fault: with no current it has no
    effect to detect. The same seed's fault-free run is the run before the onset, so
    its current says where the current flows; onsets are spread over those instants.
    """
    pre = run_scenario(replace(sc, fault="none"), calibration_for(choice)).meas
    t = pre.t_s
    win = (t >= sc.onset_s) & (t < sc.onset_s + SLALOM_PERIOD_S)
    i = np.abs(pre.true_current_A[win])
    times = t[win][i >= level * i.max()]
    return float(times[int((seed_index + 0.5) / n_seeds * times.size)])


@dataclass(frozen=True)
class FaultRun:
    fault: str
    magnitude: float
    speed_m_s: float
    seed: int
    onset_s: float
    diagnosis: str
    delay_s: float | None
    false_alarm: bool
    peak_rho1_after_deg: float
    peak_rho2_after_deg: float
    rho1_crossed: bool
    rho2_crossed: bool


def _fault_job(args: tuple[DesignChoice, Scenario, int, int]) -> FaultRun:
    choice, sc, j, n = args
    if sc.fault == "motor-constant-drop":
        sc = replace(sc, onset_s=current_flowing_onset(sc, choice, j, n))
    else:
        sc = replace(sc, onset_s=onset_for(j, n, sc.onset_s))
    s = run_scenario(sc, calibration_for(choice)).summary()
    return FaultRun(
        sc.fault,
        sc.magnitude_value,
        sc.speed_m_s,
        sc.seed,
        sc.onset_s,
        s["diagnosis"],
        s["detection_delay_s"],
        s["false_alarm"],
        s["peak_rho1_after"],
        s["peak_rho2_after"],
        s["rho1_crossed_after"],
        s["rho2_crossed_after"],
    )


def fault_runs(
    choice: DesignChoice,
    fault: str,
    speeds: Iterable[float],
    seeds: Sequence[int] = tuple(VAL_SEEDS),
    magnitude: float | None = None,
    maneuver: str = "slalom",
    duration_s: float = 8.0,
) -> list[FaultRun]:
    """Fault runs at each speed and seed; the onset phase varies with the seed's index."""
    jobs = [
        (
            choice,
            Scenario(
                fault=fault,
                magnitude=magnitude,
                speed_m_s=v,
                seed=s,
                maneuver=maneuver,
                duration_s=duration_s,
            ),
            j,
            len(seeds),
        )
        for v in speeds
        for j, s in enumerate(seeds)
    ]
    return pool_map(_fault_job, jobs)


EXPECTED = {  # the sudden faults and the diagnosis that names each
    "steer-angle-bias": "STEER_ANGLE_SENSOR",
    "yaw-rate-bias": "YAW_RATE_SENSOR",
    "current-sensor-bias": "MOTOR_OR_CURRENT_SENSOR",
    "motor-constant-drop": "MOTOR_OR_CURRENT_SENSOR",
}


def success(runs: Iterable[FaultRun], deadline_s: float = math.inf) -> tuple[int, int]:
    """(correct isolations within the deadline and without false alarm, runs)."""
    runs = list(runs)
    ok = sum(
        1
        for r in runs
        if r.diagnosis == EXPECTED[r.fault]
        and not r.false_alarm
        and r.delay_s is not None
        and r.delay_s <= deadline_s
    )
    return ok, len(runs)


def smallest_detectable(
    choice: DesignChoice,
    fault: str,
    speed_m_s: float,
    seeds: Sequence[int] = tuple(range(1000, 1010)),
    hi: float | None = None,
    iterations: int = 6,
) -> float:
    """Smallest magnitude isolated correctly in every seed (fault's unit), inf if none.

    Not a plain bisection: isolation is not monotonic in the magnitude (a large current
    fault leaks into rho2 and reads as a steer-angle fault), so magnitudes are scanned
    upwards in steps of 25 % to the first that works, then bisected below it.
    """
    hi = (
        hi
        or {
            "steer-angle-bias": 4.0,
            "yaw-rate-bias": 12.0,
            "current-sensor-bias": 20.0,
            "motor-constant-drop": 0.9,
        }[fault]
    )

    def works(m: float) -> bool:
        ok, n = success(fault_runs(choice, fault, [speed_m_s], seeds, m))
        return ok == n

    scan = [hi * 1.25**-k for k in range(20, -1, -1)]
    below = 0.0
    for m in scan:
        if works(m):
            lo, up = below, m
            break
        below = m
    else:
        return math.inf
    for _ in range(iterations):
        mid = 0.5 * (lo + up)
        lo, up = (lo, mid) if works(mid) else (mid, up)
    return up


def shipped_choice(variant: str | None = None) -> DesignChoice:
    """The variant's design from the settings the programs run with ($SBW_CAN_SETTINGS,
    else the bundled calibration.toml), as the thresholds campaign reads them."""
    from sbw_can.sim.calibration import settings_path

    return choice_from_settings(load_settings(settings_path()), variant)
