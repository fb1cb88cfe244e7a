"""`sbw-can evaluate`: the diagnosis measured over a campaign, for a calibration engineer.

Every fault of the plant (the paper's four sudden ones and their ramps) at magnitudes
from a quarter to three times the paper's sizes, at speeds over the calibrated range,
over the manoeuvre set, seeds, parameter mismatch and sensor noise (1x and 2x the
plant's), each run once per calibration variant; and fault-free driving for the false
alarms per hour. Runs are independent and spread over the machine's cores; what comes
back is one `Outcome` per run, which `sbw_can.sim.report` turns into the report.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace

import firmware_model as fm
from sbw_can.sim.campaign import (
    CAL_SEEDS,
    THRESHOLD_SPEEDS_M_S,
    NoFaultStats,
    current_flowing_onset,
    fault_free_runs,
    fit_slow,
    fit_thresholds,
    no_fault_stats,
    noise_fields,
    onset_for,
    pool_map,
    reduce_stats,
    shipped_choice,
    stats_job,
    with_slow,
    with_thresholds,
)  # fmt: skip
from sbw_can.sim.campaign import EXPECTED as SUDDEN_EXPECTED
from sbw_can.sim.design import DesignChoice
from sbw_can.sim.scenario import DEFAULT_MAGNITUDE, DRIFTS, NO_FAULT_SET, Scenario

SUDDEN = ("steer-angle-bias", "yaw-rate-bias", "current-sensor-bias", "motor-constant-drop")
# every fault and the diagnosis that names it: the sudden ones', and each ramp its sudden fault's
EXPECTED = SUDDEN_EXPECTED | {drift: SUDDEN_EXPECTED[sudden] for drift, sudden in DRIFTS.items()}
DIAGNOSES = tuple(d.name for d in fm.Diagnosis)  # the confusion matrix's columns
MOTOR_DROP_MAX = 0.9  # a drop of k_m is a fraction: 3 x the paper's 50 % is capped here
SUDDEN_AFTER_S = 3.0  # a sudden fault's run lasts this long after its onset
DRIFT_AFTER_S = 25.0  # a ramp's: its target is 20 s
ONSET_S = 5.0  # past the 1 s warm-up and the driver's first manoeuvre
CALIBRATIONS = ("vehicle", "shipped")  # Plan.calibration
# Seeds of the runs (each run's noise and driver; a fault run's also its vehicle), kept
# apart so that no calibration run repeats a test run
FAULT_SEED, FAULT_FREE_SEED, VEHICLE_CAL_SEED = 1000, 2000, 3000


@dataclass(frozen=True)
class Plan:
    """What the campaign runs: the product of its axes, per variant."""

    name: str
    faults: tuple[str, ...]
    scales: tuple[float, ...]  # multiples of the paper's size (DEFAULT_MAGNITUDE)
    speeds_m_s: tuple[float, ...]
    maneuvers: tuple[str, ...]
    seeds: int
    mismatches: tuple[float, ...]
    noises: tuple[float, ...]  # multiples of the plant's sensor noise
    fault_free_s: float  # length of each fault-free run
    fault_free_seeds: int  # fault-free runs per speed, manoeuvre, mismatch and noise
    variants: tuple[str, ...] = ("shipped", "paper-rule", "paper")
    # "vehicle": each test vehicle calibrated on its own fault-free runs, vehicle_seeds x
    # 60 s per breakpoint and manoeuvre (vehicle_choices), as a user runs `sbw-can
    # calibrate` on the vehicle's logs; "shipped": the shipped file on every vehicle, refit
    # away from the plant's noise on calibration_seeds runs of as many vehicles (choice_for)
    calibration: str = "vehicle"
    vehicle_seeds: int = 3
    calibration_seeds: int = 20

    def __post_init__(self) -> None:
        if self.calibration not in CALIBRATIONS:
            raise ValueError(f"calibration {self.calibration!r}: not one of {', '.join(CALIBRATIONS)}")

    def fault_runs(self) -> int:
        axes = (self.faults, self.scales, self.speeds_m_s, self.maneuvers, self.mismatches, self.noises)
        return math.prod(len(a) for a in axes) * self.seeds * len(self.variants)

    def fault_free_hours(self) -> float:
        n = len(self.speeds_m_s) * len(self.maneuvers) * len(self.mismatches) * len(self.noises)
        return n * self.fault_free_seeds * self.fault_free_s / 3600.0


ALL_FAULTS = SUDDEN + tuple(DRIFTS)
# 3.5-39 m/s: the threshold breakpoints' span, inside the calibrated 3-40 m/s so that the
# speed sensor's noise does not suspend the core at the ends
SPEEDS_M_S = (3.5, 6.5, 15.0, 30.0, 39.0)
PLANS = {
    # about 3 minutes on two cores: a smaller grid, the same axes
    "quick": Plan(
        "quick", ALL_FAULTS, (0.25, 0.5, 1.0, 3.0), SPEEDS_M_S, ("slalom", "lane-change"),
        4, (0.1,), (1.0, 2.0), 60.0, 2, 5,
    ),
    # the campaign: 20 seeds, the manoeuvre set, 10 fault-free hours per noise level
    "full": Plan(
        "full", ALL_FAULTS, (0.25, 0.5, 1.0, 2.0, 3.0), SPEEDS_M_S, NO_FAULT_SET,
        20, (0.1, 0.2), (1.0, 2.0), 60.0, 15, 20,
    ),
}  # fmt: skip


@dataclass(frozen=True)
class Outcome:
    """One run: what was done and what the monitor concluded (delay from the onset, s)."""

    variant: str
    fault: str
    scale: float
    magnitude: float
    speed_m_s: float
    maneuver: str
    seed: int
    vehicle: int  # the seed its truth parameters were drawn from
    mismatch: float
    noise: float
    onset_s: float | None
    duration_s: float
    diagnosis: str
    delay_s: float | None
    false_alarm: bool

    @property
    def expected(self) -> str:
        return EXPECTED.get(self.fault, "NONE")

    @property
    def wrong(self) -> bool:
        """Named a component, and not the faulty one (a false alarm is counted apart)."""
        named = fm.Diagnosis[self.diagnosis].names_component
        return named and not self.false_alarm and self.diagnosis != self.expected

    @property
    def correct(self) -> bool:
        return self.diagnosis == self.expected and not self.false_alarm and self.fault != "none"

    def row(self) -> dict:
        return asdict(self)


def magnitude_of(fault: str, scale: float) -> float:
    m = DEFAULT_MAGNITUDE[fault] * scale
    return min(m, MOTOR_DROP_MAX) if fault == "motor-constant-drop" else m


def _scenario(fault: str, scale: float, v: float, maneuver: str, seed: int, mismatch: float, noise: float):
    noisy = noise_fields(noise)
    after = DRIFT_AFTER_S if fault in DRIFTS else SUDDEN_AFTER_S
    return Scenario(
        fault=fault, magnitude=magnitude_of(fault, scale) if fault != "none" else None, onset_s=ONSET_S,
        speed_m_s=v, maneuver=maneuver, duration_s=ONSET_S + after, seed=seed, mismatch=mismatch, **noisy,
    )  # fmt: skip


def _job(args: tuple[DesignChoice, str, Scenario, float, float, int, int]) -> Outcome:
    from sbw_can.sim.campaign import calibration_for
    from sbw_can.sim.simulate import run_scenario

    choice, variant, sc, scale, noise, j, n = args
    if sc.fault == "motor-constant-drop":  # a multiplicative fault: onset where current flows
        sc = replace(sc, onset_s=current_flowing_onset(sc, choice, j, n))
    elif sc.fault != "none":
        sc = replace(sc, onset_s=onset_for(j, n, ONSET_S))
    s = run_scenario(sc, calibration_for(choice)).summary()
    return Outcome(
        variant, sc.fault, scale, sc.magnitude_value, sc.speed_m_s, sc.maneuver, sc.seed,
        sc.vehicle, sc.mismatch, noise,
        s["onset_s"], sc.duration_s, s["diagnosis"], s["detection_delay_s"], s["false_alarm"],
    )  # fmt: skip


def _at_noise(choice: DesignChoice, noise: float) -> DesignChoice:
    """Noise ratios Q/R scaled by 1 / noise^2: R grows with the noise's square."""
    k = 1.0 / noise**2
    return replace(choice, ratio1=choice.ratio1 * k, ratio2=choice.ratio2 * k, ratio3=choice.ratio3 * k)


def _refit(choice: DesignChoice, stats: NoFaultStats, cusum_runs: dict) -> DesignChoice:
    """`choice` with thresholds (adaptive where it is), slow schedule and change detection
    refit on fault-free statistics; the CUSUM's on fault_free_runs(**cusum_runs)."""
    adaptive = any(g > 0 for g in (*choice.threshold_gain1, *choice.threshold_gain2))
    choice = with_thresholds(choice, fit_thresholds(stats, adaptive=adaptive))
    if choice.slow_tau_s > 0:  # its slow channel, from the same runs
        choice = with_slow(choice, fit_slow(stats))
    if choice.cusum_h:  # its change detection refit on the new thresholds
        from sbw_can.sim.cusum import fit_cusum

        fit = fit_cusum(choice, **cusum_runs)
        choice = replace(choice, cusum_k=fit.k, cusum_ar=fit.ar, cusum_h=fit.h)
    return choice


def choice_for(variant: str, noise: float, seeds: int) -> DesignChoice:
    """The variant's design from the shipped file, for any vehicle (calibration "shipped").
    At the plant's noise that is the shipped calibration; at another, refit at that noise
    on `seeds` fault-free runs, each of its own vehicle within the design's mismatch, as
    `sbw-can thresholds` fits the shipped file."""
    choice = shipped_choice(variant)
    if noise == 1.0:
        return choice
    choice = _at_noise(choice, noise)
    if choice.slow_tau_s > 0:
        # the slow offsets' fault-free excursions follow each run's parameter mismatch (a few
        # independent values per run, not thousands of samples): fewer draws than the
        # shipped campaign's set its schedule too low (5 seeds: 4 false alarms in 0.3 h)
        seeds = max(seeds, len(CAL_SEEDS))
    runs = {"seeds": range(seeds), "noise": noise}
    return _refit(choice, no_fault_stats(choice, **runs), runs)


def vehicle_choices(
    variant: str,
    noise: float,
    mismatch: float,
    vehicles: Sequence[int],
    seeds: int,
    base: DesignChoice | None = None,
) -> dict[int, DesignChoice]:
    """Each vehicle's design (calibration "vehicle"): the variant's observers at that noise
    (or `base`'s, as it is), thresholds and slow schedule refit on `seeds` fault-free runs
    of that vehicle alone per breakpoint and manoeuvre, as `sbw-can calibrate` fits them
    from a vehicle's own logs. All vehicles' runs go to the pool at once."""
    if base is None:
        base = _at_noise(shipped_choice(variant), noise)
    cal = range(VEHICLE_CAL_SEED, VEHICLE_CAL_SEED + seeds)
    speeds, maneuvers = THRESHOLD_SPEEDS_M_S, NO_FAULT_SET
    runs = [fault_free_runs(speeds, maneuvers, cal, 60.0, noise, mismatch, v) for v in vehicles]
    out = pool_map(stats_job, [(base, sc) for rs in runs for sc in rs])
    n = len(runs[0])
    return {
        v: _refit(
            base,
            reduce_stats(base, speeds, maneuvers, seeds, out[i * n : (i + 1) * n]),
            {"seeds": cal, "noise": noise, "mismatch": mismatch, "vehicle_seed": v},
        )
        for i, v in enumerate(vehicles)
    }


def jobs(plan: Plan) -> list[tuple]:
    """Every run of the plan, fault runs then fault-free ones, per variant. Run j's vehicle
    is seed FAULT_SEED + j's; with calibration "vehicle" the fault-free runs drive the
    same vehicles (run j: vehicle j mod seeds) with noise and driver of their own seeds."""
    out = []
    own = plan.calibration == "vehicle"
    vehicles = [FAULT_SEED + j for j in range(plan.seeds)]
    for variant in plan.variants:
        choices = {}  # (noise, mismatch, vehicle) -> its design
        shipped = {} if own else {n: choice_for(variant, n, plan.calibration_seeds) for n in plan.noises}
        for n, mis in itertools.product(plan.noises, plan.mismatches):
            if own:
                mine = vehicle_choices(variant, n, mis, vehicles, plan.vehicle_seeds)
            else:
                mine = dict.fromkeys(vehicles, shipped[n])
            choices.update({(n, mis, v): c for v, c in mine.items()})
        for fault, scale, v, m, mis, noise in itertools.product(
            plan.faults, plan.scales, plan.speeds_m_s, plan.maneuvers, plan.mismatches, plan.noises
        ):
            for j, vehicle in enumerate(vehicles):
                sc = _scenario(fault, scale, v, m, vehicle, mis, noise)
                out.append((choices[noise, mis, vehicle], variant, sc, scale, noise, j, plan.seeds))
        for v, m, mis, noise in itertools.product(
            plan.speeds_m_s, plan.maneuvers, plan.mismatches, plan.noises
        ):
            for j in range(plan.fault_free_seeds):
                vehicle = vehicles[j % plan.seeds]
                sc = replace(_scenario("none", 0.0, v, m, FAULT_FREE_SEED + j, mis, noise),
                             duration_s=plan.fault_free_s, vehicle_seed=vehicle if own else None)  # fmt: skip
                out.append((choices[noise, mis, vehicle], variant, sc, 0.0, noise, j, plan.fault_free_seeds))
    return out


def evaluate(plan: Plan, workers: int | None = None) -> list[Outcome]:
    """Run the plan on the machine's cores (`workers`: at most this many processes)."""
    return pool_map(_job, jobs(plan), workers)
