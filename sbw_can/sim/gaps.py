"""Input gaps in simulated runs: what the core's ride-through costs and buys.

A gap is a run of steps whose inputs are invalid (NaN, as the monitor engine passes them
for a lost, late or failing frame). With a ride-through budget of G steps the core
predicts through gaps of up to G steps and re-initialises (1 s warm-up, blind) beyond;
with G = 0 it re-initialises on every gap, as before. The campaign measures, over seeds,
speeds and manoeuvres:

- false diagnoses in fault-free runs with gaps sprinkled through them;
- the faults isolated, and their delay, when a gap covers the onset, starts right after
  it, or ends right before it;
- the blind steps (not ACTIVE) the gaps cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

import firmware_model as fm
from sbw_can.sim.campaign import EXPECTED, calibration_for, pool_map, shipped_choice
from sbw_can.sim.scenario import NO_FAULT_SET, Measurements, Scenario
from sbw_can.sim.simulate import measurements

SPEEDS_M_S = (6.5, 15.0, 30.0)
FAULTS = ("steer-angle-bias", "yaw-rate-bias", "current-sensor-bias", "motor-constant-drop")
GAP_EVERY_S = 0.5  # one gap per half second on average in the fault-free runs
WHERE = ("covers onset", "starts after onset", "ends before onset")


def with_gaps(meas: Measurements, starts: np.ndarray, length: int) -> tuple[np.ndarray, ...]:
    """The core's five inputs of `meas` with NaN over [start, start + length) for each start."""
    cols = [
        np.array(a, dtype=np.float64)
        for a in (meas.current_A, meas.yaw_rate_rad_s, meas.steer_angle_rad, meas.speed_m_s)
    ]
    n = cols[0].shape[0]
    bad = np.zeros(n, dtype=bool)
    for s in starts:
        bad[max(s, 0) : min(s + length, n)] = True
    for a in cols:
        a[bad] = math.nan
    return (*cols, np.asarray(meas.handwheel_rad, dtype=np.float64))


def _with_gap_rules(cal: fm.Calibration, ride_steps: int, settle: int | None) -> fm.Calibration:
    """cal riding through `ride_steps`, waiting `settle` steps after a gap (None: its own)."""
    cal = replace(cal, ride_through_steps=ride_steps)
    return cal if settle is None else replace(cal, settle_steps=settle)


def _run(cal: fm.Calibration, inputs: tuple[np.ndarray, ...]) -> fm.Trace:
    return fm.run(cal, fm.State(), *inputs)


@dataclass(frozen=True)
class NoFaultResult:
    runs: int
    gaps: int
    false_diagnoses: int
    blind_fraction: float  # of the steps after the first warm-up


def _no_fault_job(args: tuple) -> tuple[int, int, float]:
    choice, sc, length, ride_steps, seed, settle = args
    cal = _with_gap_rules(calibration_for(choice), ride_steps, settle)
    meas = measurements(sc, cal.T_s_s)
    n = meas.t_s.shape[0]
    rng = np.random.default_rng(seed)
    warm = cal.warmup_steps + 1
    count = int((sc.duration_s - warm * cal.T_s_s) / GAP_EVERY_S)
    starts = np.sort(rng.integers(warm, n - length, count))
    tr = _run(cal, with_gaps(meas, starts, length))
    blind = float(np.mean(tr.status[warm:] != fm.Status.ACTIVE))
    return int(np.any(tr.diagnosis != fm.Diagnosis.NONE)), count, blind


def no_fault_campaign(
    length: int,
    ride_steps: int,
    settle: int | None,
    seeds: range = range(5),
    duration_s: float = 20.0,
    variant: str | None = None,
) -> NoFaultResult:
    """Fault-free runs over SPEEDS_M_S x NO_FAULT_SET x seeds, a gap of `length` steps every
    GAP_EVERY_S on average, the core riding through up to `ride_steps`."""
    choice = shipped_choice(variant)
    jobs = [
        (
            choice,
            Scenario(speed_m_s=v, maneuver=m, duration_s=duration_s, seed=s),
            length,
            ride_steps,
            s,
            settle,
        )
        for v in SPEEDS_M_S
        for m in NO_FAULT_SET
        for s in seeds
    ]
    out = pool_map(_no_fault_job, jobs)
    return NoFaultResult(
        len(out), sum(o[1] for o in out), sum(o[0] for o in out), float(np.mean([o[2] for o in out]))
    )


@dataclass(frozen=True)
class FaultResult:
    fault: str
    where: str
    runs: int
    isolated: int  # the expected diagnosis
    wrong: int  # another component named
    unisolated: int  # FAULT_UNISOLATED: detected, no component named
    worst_delay_s: float | None  # onset to the diagnosis, over the isolated runs


def _fault_job(args: tuple) -> tuple[str, str, int, float]:
    choice, sc, length, ride_steps, where, settle = args
    cal = _with_gap_rules(calibration_for(choice), ride_steps, settle)
    meas = measurements(sc, cal.T_s_s)
    k_on = round(sc.onset_s / cal.T_s_s)
    start = {WHERE[0]: k_on - length // 2, WHERE[1]: k_on + 1, WHERE[2]: k_on - length}[where]
    tr = _run(cal, with_gaps(meas, np.array([start]), length))
    flagged = np.flatnonzero(tr.diagnosis != fm.Diagnosis.NONE)
    if not flagged.size:
        return sc.fault, where, 0, math.nan
    return sc.fault, where, int(tr.diagnosis[-1]), float(meas.t_s[flagged[0]] - sc.onset_s)


def fault_campaign(
    length: int, ride_steps: int, settle: int | None, seeds: range = range(5), variant: str | None = None
) -> list[FaultResult]:
    """Each fault at the paper's magnitude, at each speed, on the slalom, onset at 5 s plus
    a seed-dependent phase, with one gap of `length` steps placed as in WHERE."""
    choice = shipped_choice(variant)
    jobs = [
        (choice, Scenario(fault=f, speed_m_s=v, onset_s=5.0 + 0.37 * s, duration_s=8.0, seed=s), length,
         ride_steps, where, settle)
        for f in FAULTS
        for v in SPEEDS_M_S
        for s in seeds
        for where in WHERE
    ]  # fmt: skip
    out = pool_map(_fault_job, jobs)
    results = []
    for f in FAULTS:
        for where in WHERE:
            rows = [o for o in out if o[0] == f and o[1] == where]
            want = fm.Diagnosis[EXPECTED[f]]
            ok = [o for o in rows if o[2] == want]
            wrong = [o for o in rows if o[2] != want and fm.Diagnosis(o[2]).names_component]
            unisolated = sum(o[2] == fm.Diagnosis.FAULT_UNISOLATED for o in rows)
            delays = [o[3] for o in ok]
            results.append(
                FaultResult(f, where, len(rows), len(ok), len(wrong), unisolated, max(delays, default=None))
            )
    return results
