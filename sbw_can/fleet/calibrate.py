"""`sbw-can calibrate`'s passes over the logs, one log a task: what a worker runs.

Each pass gets a log's path and the run's settings (the profile's path, a designed
calibration, a few numbers) and gives back that log's figures reduced: its sensors'
noise, its residuals per speed bin (sbw_can.sim.thresholds.BinSums), the CUSUM's
regression sums and peaks, a held-out log's verdict. The driver (sbw_can.cli.calibrate)
folds them in path order, so that a cluster and one process write the same file.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

NOISE_QUANTITIES = ("yaw_rate", "steer_angle")  # the sensors whose noise calibrate measures


@lru_cache(maxsize=4)
def vehicle(profile_path: str | None) -> tuple[Any, Any, Any]:
    """(profile, layout, input spec) of the profile at `profile_path` (None: the bundled
    sbw profile), made once per process."""
    from sbw_can.bus.profile import load_profile
    from sbw_can.cli.vehicle import spec_of

    profile = load_profile(None if profile_path is None else Path(profile_path))
    return profile, profile.layout(), spec_of(profile)


def noise(path: str, profile_path: str | None) -> dict[str, tuple[float, int]]:
    """Per quantity of NOISE_QUANTITIES: its white noise's rms on this log (SI, from the
    frames whose checksum holds) and the samples it came from."""
    from sbw_can.bus.logs import signal_series, white_noise_rms

    profile, layout, _ = vehicle(profile_path)
    out = {}
    for quantity in NOISE_QUANTITIES:
        mapped = profile.quantities[quantity]  # signals summed (coarse + fine) come in the same frames
        values = sum(signal_series(Path(path), layout, mapped.message, s)[1] for s in mapped.signals)
        out[quantity] = (white_noise_rms(values * mapped.to_si), int(values.size))
    return out


@dataclass(frozen=True)
class Probed:
    """A log replayed with the probe (thresholds nothing reaches): its reduced samples."""

    frames: int
    steps: int
    active_s: float
    excitation_max_deg: float  # the driver's largest filtered steering activity E, ACTIVE
    bins: Any  # sbw_can.sim.thresholds.BinSums


def probe(
    path: str, profile_path: str | None, cal: Any, margin: float, slow: bool, edges: np.ndarray
) -> Probed:
    """Every ACTIVE step's |residuals|, E and speed row (and with a slow channel its
    offsets), reduced per speed bin of `edges`."""
    import firmware_model as fm
    from sbw_can.diag.replay import replay
    from sbw_can.sim.thresholds import LogSamples, bin_sums, row_speeds

    _, layout, spec = vehicle(profile_path)
    _, rep, trace = replay(Path(path), cal, layout, keep=True, spec=spec)
    act = trace.status == fm.Status.ACTIVE
    offsets = np.radians(np.abs(trace.slow_deg[act])) if slow else None
    sample = LogSamples(
        path, row_speeds(cal.speed_grid_m_s(), trace.speed_m_s[act]),
        np.radians(trace.uncovered_rho_deg(margin)[act]), np.radians(trace.excitation_deg[act]),
        None if offsets is None else offsets[:, :3], None if offsets is None else offsets[:, 3],
    )  # fmt: skip
    e_max = float(trace.excitation_deg[act].max()) if act.any() else 0.0
    active_s = float(act.sum()) * cal.T_s_s
    return Probed(rep.frames, int(trace.t_s.size), active_s, e_max, bin_sums(sample, edges))


def _normalised_active(path: str, profile_path: str | None, cal: Any) -> np.ndarray:
    """The CUSUM's residuals (rho_b, rho3, rho1 over their thresholds) of the ACTIVE steps."""
    import firmware_model as fm
    from sbw_can.diag.replay import replay
    from sbw_can.sim.campaign import RESIDUALS
    from sbw_can.sim.cusum import RESIDUAL_NAMES

    _, layout, spec = vehicle(profile_path)
    _, _, tr = replay(Path(path), cal, layout, keep=True, spec=spec)
    z = tr.rho_deg / tr.threshold_deg
    return z[tr.status == fm.Status.ACTIVE][:, [RESIDUALS.index(r) for r in RESIDUAL_NAMES]]


def cusum_sums(path: str, profile_path: str | None, cal: Any) -> Any:
    """The AR(2) regression's sums over this log (sbw_can.sim.cusum.Ar2Sums)."""
    from sbw_can.sim.cusum import ar2_sums

    return ar2_sums(_normalised_active(path, profile_path, cal))


def cusum_peak(path: str, profile_path: str | None, cal: Any, k: float, ar: tuple) -> np.ndarray:
    """The largest CUSUM statistic each residual reaches over this log, whitened by `ar`."""
    from sbw_can.sim.cusum import peak_g

    return peak_g(_normalised_active(path, profile_path, cal), k, ar)


def held_out(path: str, profile_path: str | None, cal: Any, used: tuple[int, ...]) -> dict[str, Any]:
    """A held-out log replayed with the fit made without it: its verdict."""
    import firmware_model as fm
    from sbw_can.diag.replay import replay

    _, layout, spec = vehicle(profile_path)
    engine, _, trace = replay(Path(path), cal, layout, keep=True, spec=spec)
    act = trace.status == fm.Status.ACTIVE
    over = np.abs(trace.rho_deg[act][:, list(used)]) > trace.threshold_deg[act][:, list(used)]
    return {
        "log": path,
        "diagnosis": engine.state.diagnosis.name,
        "active_s": float(act.sum()) * cal.T_s_s,
        "steps_over_threshold": int(over.any(axis=1).sum()),
    }
