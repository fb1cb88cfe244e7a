"""`sbw-can evaluate` over a vehicle's own logs: each fault-free log replayed as it is
(a diagnosis there is a false alarm), then with each fault of the plan injected at the
bus level (sbw_can.bus.inject) and replayed again: named, unisolated, missed, the wrong
component, or early (diagnosed before the onset). One log is one task; its rows come
back, the faulty copies live in the worker's temporary folder for one replay each.
"""

from __future__ import annotations

import gzip
import statistics
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sbw_can.fleet.task import ReplaySettings, replay_row

# A fault of the bus and the diagnosis that names it (a drift: its bias's)
EXPECTED = {
    "steer-angle-bias": "STEER_ANGLE_SENSOR", "steer-angle-drift": "STEER_ANGLE_SENSOR",
    "yaw-rate-bias": "YAW_RATE_SENSOR", "yaw-rate-drift": "YAW_RATE_SENSOR",
    "current-sensor-bias": "MOTOR_OR_CURRENT_SENSOR", "current-sensor-drift": "MOTOR_OR_CURRENT_SENSOR",
}  # fmt: skip
# The paper's fault sizes (sbw_can.sim.scenario.DEFAULT_MAGNITUDE) in the monitor's terms
PAPER_FAULTS = (("steer-angle-bias", 1.0), ("yaw-rate-bias", 2.8), ("current-sensor-bias", 5.0))
VERDICTS = ("named", "unisolated", "missed", "wrong_component", "early", "clean", "false_alarm",
            "not_diagnosed", "error")  # fmt: skip
NOT_A_VERDICT = ("not_diagnosed", "error")  # the monitor never ran ACTIVE on the log; it could not run


@dataclass(frozen=True)
class EvaluateSettings:
    """The replay's settings, the faults (name, magnitude in the monitor's terms; a current
    bias in A, in N m on a torque actuator) and their onset after each log's first frame
    (None: the middle of its bus time)."""

    replay: ReplaySettings
    faults: tuple[tuple[str, float], ...] = PAPER_FAULTS
    onset_s: float | None = None


def verdict(fault: str, diagnosis: str, detection_s: float | None, onset_abs_s: float | None) -> str:
    """What a run's diagnosis says of its fault (fault "none": the log as recorded)."""
    if fault == "none":
        return "clean" if diagnosis == "NONE" else "false_alarm"
    if diagnosis == "NONE":
        return "missed"
    if detection_s is not None and onset_abs_s is not None and detection_s < onset_abs_s:
        return "early"
    if diagnosis == "FAULT_UNISOLATED":
        return "unisolated"
    return "named" if diagnosis == EXPECTED[fault] else "wrong_component"


def _run(base: dict[str, Any], fault: str, magnitude: float, row: dict[str, Any], onset_abs: float | None):
    diagnosis, t = row["diagnosis"], row["detection_time_s"]
    if row["error"]:
        v = "error"
    elif row["not_diagnosed"]:
        v = "not_diagnosed"
    else:
        v = verdict(fault, diagnosis, t, onset_abs)
    delay = None if v != "named" or t is None or onset_abs is None else round(t - onset_abs, 6)
    return {**base, "fault": fault, "magnitude": magnitude, "expected": EXPECTED.get(fault, "NONE"),
            "diagnosis": diagnosis, "verdict": v, "detection_time_s": t, "delay_s": delay,
            "onset_s": None if onset_abs is None else round(onset_abs - base["log_start_s"], 6),
            "bus_s": row["bus_s"], "e2e_errors": row["e2e_errors"], "not_diagnosed": row["not_diagnosed"],
            "error": row["error"]}  # fmt: skip


def _not_run(clean: dict[str, Any], fault: str, magnitude: float, error: str) -> dict[str, Any]:
    """The row of a fault that could not be injected into the log: an error, no verdict."""
    return {**clean, "fault": fault, "magnitude": magnitude, "expected": EXPECTED.get(fault, "NONE"),
            "diagnosis": "", "verdict": "error", "detection_time_s": None, "delay_s": None,
            "error": error}  # fmt: skip


def evaluate_log(path: str, s: EvaluateSettings) -> list[dict[str, Any]]:
    """The log's rows: as recorded, then each fault of the plan injected."""
    from sbw_can.bus.inject import inject
    from sbw_can.bus.logs import LogError
    from sbw_can.fleet.inject import vehicle_key

    clean = replay_row(path, s.replay)
    base = {"path": path, "profile": clean["profile"], "log_start_s": 0.0}
    rows = [_run(base, "none", 0.0, clean, None)]
    if clean["error"] or clean["not_diagnosed"]:  # a fault injected would be no more diagnosed
        return rows
    prof, key = vehicle_key(s.replay.profile, s.replay.key_dir)
    onset = s.onset_s if s.onset_s is not None else round(clean["bus_s"] / 2, 3)
    opener = gzip.open if path.lower().endswith(".gz") else open
    with tempfile.TemporaryDirectory(prefix="sbw-evaluate-") as tmp:
        faulty = Path(tmp) / "faulty.log"
        for fault, magnitude in s.faults:
            try:
                with opener(path, "rb") as src, open(faulty, "wb") as dst:
                    report = inject(src, dst, prof, fault, magnitude, onset, key)
            except (LogError, OSError, ValueError, EOFError) as exc:
                rows.append(_not_run(rows[0], fault, magnitude, f"{type(exc).__name__}: {exc}"))
                continue
            base["log_start_s"] = report.t0_s or 0.0
            if report.changed == 0:  # the log as recorded again: not a run of this fault
                why = f"no {report.message} frame after {onset:g} s"
                rows.append(_not_run(rows[0], fault, magnitude, why))
                continue
            row = replay_row(str(faulty), s.replay)
            rows.append(_run(base, fault, magnitude, row, (report.t0_s or 0.0) + onset))
    rows[0]["log_start_s"] = base["log_start_s"]
    return rows


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per fault and magnitude: runs by verdict and the named runs' delays; the logs as
    recorded: their hours and false alarms per hour."""
    out: dict[str, Any] = {"faults": {}}
    clean = [r for r in rows if r["fault"] == "none" and r["verdict"] not in NOT_A_VERDICT]
    hours = sum(r["bus_s"] or 0.0 for r in clean) / 3600
    alarms = sum(r["verdict"] == "false_alarm" for r in clean)
    out["fault_free"] = {
        "logs": len(clean), "bus_hours": round(hours, 4), "false_alarms": alarms,
        "not_diagnosed": sum(r["fault"] == "none" and r["verdict"] == "not_diagnosed" for r in rows),
        "false_alarms_per_hour": round(alarms / hours, 4) if hours > 0 else None,
    }  # fmt: skip
    for fault, magnitude in sorted({(r["fault"], r["magnitude"]) for r in rows if r["fault"] != "none"}):
        runs = [r for r in rows if r["fault"] == fault and r["magnitude"] == magnitude]
        delays = sorted(r["delay_s"] for r in runs if r["delay_s"] is not None)
        by = Counter(r["verdict"] for r in runs)
        out["faults"][f"{fault} {magnitude:g}"] = {
            "runs": len(runs), **{v: by[v] for v in VERDICTS[:5]}, **{v: by[v] for v in NOT_A_VERDICT},
            "delay_median_s": round(statistics.median(delays), 4) if delays else None,
            "delay_max_s": round(delays[-1], 4) if delays else None,
        }  # fmt: skip
    out["wrong_component"] = sum(f["wrong_component"] for f in out["faults"].values())
    out["unreadable"] = sum(r["fault"] == "none" and r["verdict"] == "error" for r in rows)
    return out
