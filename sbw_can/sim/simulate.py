"""Offline simulation (paper section 3): truth plant + driver -> firmware core."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

import firmware_model as fm
from firmware_model.layout import SLC_FLAG
from sbw_can._cache import cache_dir, source_hash, store
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.params import VehicleParams
from sbw_can.sim.scenario import FAULT_UNITS, FAULTS, Measurements, Scenario

if TYPE_CHECKING:
    from sbw_can.sim import plant


@dataclass(frozen=True)
class Result:
    scenario: Scenario
    meas: Measurements
    trace: fm.Trace
    cal: fm.Calibration

    def summary(self) -> dict:
        return summarise(self)


def measurements(
    sc: Scenario,
    T_s: float,
    nominal: VehicleParams | None = None,
    extras: plant.PlantExtras | None = None,
    sensors: plant.Sensors | None = None,
    cache: bool = False,
) -> Measurements:
    """What the monitor receives in scenario `sc`: the truth plant under the driver,
    sampled every T_s (the emulator broadcasts exactly these values).

    `cache=True` (the emulator) keeps the result on disk under a hash of the scenario and
    the code and data that produce it, so a second start needs neither numba nor scipy.
    """
    if sc.fault not in FAULTS:
        raise ValueError(f"unknown fault {sc.fault!r}; one of {FAULTS}")
    if not (sc.duration_s > 0 and sc.speed_m_s > 0 and 0 <= sc.mismatch < 1):
        raise ValueError("duration and speed must be positive, mismatch in [0, 1)")
    if sc.duration_s < T_s:
        raise ValueError(f"duration {sc.duration_s:g} s is shorter than one step, {T_s:g} s")
    if sc.fault == "motor-constant-drop" and not 0 < sc.magnitude_value <= 1:
        raise ValueError(
            f"motor-constant-drop magnitude {sc.magnitude_value:g}: the fraction of k_m lost is in (0, 1]"
        )
    if sc.fault == "motor-constant-fade" and not sc.magnitude_value > 0:
        raise ValueError(
            f"motor-constant-fade rate {sc.magnitude_value:g}: a fraction of k_m lost per minute, > 0"
        )
    path = None
    if cache and nominal is None and extras is None and sensors is None:
        code = source_hash(
            "sbw_can.sim.plant",
            "sbw_can.sim.maneuvers",
            "sbw_can.sim.stream",
            "sbw_can.sim.simulate",
            "sbw_can.sim.model",
            data=("corvette_c5.toml", "sbw.dbc"),
        )
        which = hashlib.sha256(repr((sc, T_s)).encode()).hexdigest()[:16]
        path = cache_dir() / f"measurements-{code}-{which}.npz"
        try:
            with np.load(path) as z:
                return Measurements(**{f.name: z[f.name] for f in fields(Measurements)})
        except (OSError, KeyError, ValueError):
            pass
    from sbw_can.sim.stream import PlantStream

    run = PlantStream(sc, T_s, nominal, extras, sensors)
    meas = run.take(run.n_steps)  # the run whole: one piece
    if path is not None:
        arrays = {f.name: getattr(meas, f.name) for f in fields(Measurements)}
        store(path, lambda tmp: np.savez(tmp, **arrays))  # tmp ends in .npz: kept as named
    return meas


def run_scenario(
    sc: Scenario,
    cal: fm.Calibration | None = None,
    nominal: VehicleParams | None = None,
    extras: plant.PlantExtras | None = None,
    sensors: plant.Sensors | None = None,
) -> Result:
    """Simulate the plant for `sc` and run the core over its measurements."""
    cal = cal or default_calibration()
    meas = measurements(sc, cal.T_s_s, nominal, extras, sensors)
    trace = fm.run(cal, fm.State(), *meas.core_inputs())
    return Result(sc, meas, trace, cal)


def grid_index(cal: fm.Calibration, speed_m_s: float) -> int:
    """Row of the calibration grid nearest to `speed_m_s` (in log speed, as the core picks it)."""
    grid = np.asarray(cal.speed_grid_m_s())
    return int(np.argmin(np.abs(np.log(grid) - math.log(speed_m_s))))


def _peak(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if x.size else 0.0


def summarise(res: Result) -> dict:
    """The JSON summary of `sbw-can simulate` (angles in deg, times in s)."""
    sc, tr, t = res.scenario, res.trace, res.meas.t_s
    onset = sc.onset_s if sc.fault != "none" else math.inf
    active = tr.status == fm.Status.ACTIVE
    before = active & (t < onset)
    after = active & (t >= onset)
    flagged = np.flatnonzero(tr.diagnosis != fm.Diagnosis.NONE)
    det = float(t[flagged[0]]) if flagged.size else None
    k = grid_index(res.cal, sc.speed_m_s)
    thr1, thr2 = res.cal.threshold1_rad[k], res.cal.threshold2_rad[k]
    deg = math.degrees
    return {
        "fault": sc.fault,
        "magnitude": sc.magnitude_value,
        "magnitude_unit": FAULT_UNITS[sc.fault],
        "onset_s": sc.onset_s if sc.fault != "none" else None,
        "speed_m_s": sc.speed_m_s,
        "maneuver": sc.maneuver,
        "duration_s": sc.duration_s,
        "seed": sc.seed,
        "mismatch": sc.mismatch,
        "variant": res.cal.variant,
        # the model's inputs: one (steer-by-wire) or two, the driver's torque the second (EPS)
        "vehicle": "eps" if res.cal.driver_effort_per_N_m else "sbw",
        "diagnosis": fm.Diagnosis(int(tr.diagnosis[-1])).name,
        # drawn by the slow channel (firmware_model.drift) rather than the thresholds
        "slow": bool(tr.slow[-1, SLC_FLAG]),
        "detection_time_s": det,
        "detection_delay_s": (det - sc.onset_s) if (det is not None and sc.fault != "none") else None,
        "false_alarm": bool(det is not None and det < onset),
        "threshold1": deg(thr1),
        "threshold2": deg(thr2),
        "threshold_gain1": res.cal.threshold_gain1[k] if res.cal.threshold_gain1 else 0.0,
        "threshold_gain2": res.cal.threshold_gain2[k] if res.cal.threshold_gain2 else 0.0,
        "peak_rho1_before": deg(_peak(tr.rho_f_rad[before, 0])),
        "peak_rho2_before": deg(_peak(tr.rho_f_rad[before, 1])),
        "peak_rho1_after": deg(_peak(tr.rho_f_rad[after, 0])),
        "peak_rho2_after": deg(_peak(tr.rho_f_rad[after, 1])),
        "peak_raw_rho1_before": deg(_peak(tr.rho_raw_rad[before, 0])),
        "peak_raw_rho2_before": deg(_peak(tr.rho_raw_rad[before, 1])),
        "rho1_crossed_after": bool(np.any(np.abs(tr.rho_f_rad[after, 0]) > tr.threshold_rad[after, 0])),
        "rho2_crossed_after": bool(np.any(np.abs(tr.rho_f_rad[after, 1]) > tr.threshold_rad[after, 1])),
        "peak_lat_accel_m_s2": _peak(res.meas.lat_accel_m_s2),
        "units": "residuals and thresholds in deg (filtered unless raw), times in s; "
        "threshold = threshold + threshold_gain x E (E the filtered driver command, deg)",
    }
