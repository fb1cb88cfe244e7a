"""The evaluation report: Markdown, two figures and the figures as JSON.

Read by a calibration engineer: what the monitor concludes against the truth (confusion
matrix, NONE and FAULT_UNISOLATED as columns), how fast (delay distributions), how small
a fault it names (per speed), what slow faults it names, and how often it alarms with no
fault (per hour of driving) — every table with the variants side by side.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np

from sbw_can.sim.campaign import THRESHOLD_SPEEDS_M_S
from sbw_can.sim.evaluate import DIAGNOSES, DRIFTS, SUDDEN, Outcome, Plan
from sbw_can.sim.scenario import DESIGN_MISMATCH, FAULT_UNITS, NO_FAULT_SET

SHORT = {"NONE": "none", "STEER_ANGLE_SENSOR": "steer", "YAW_RATE_SENSOR": "yaw",
         "MOTOR_OR_CURRENT_SENSOR": "motor/current", "FAULT_UNISOLATED": "unisolated"}  # fmt: skip


def _table(head: list[str], rows: list[list]) -> list[str]:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return [*out, ""]


def _ms(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{1000 * x:.0f}"


def summary(outcomes: list[Outcome], plan: Plan) -> dict:
    """The report's figures per variant, as plain data (report.json)."""
    out: dict = {"plan": plan.name, "variants": {}}
    for variant in plan.variants:
        mine = [o for o in outcomes if o.variant == variant]
        faulty = [o for o in mine if o.fault != "none"]
        free = [o for o in mine if o.fault == "none"]
        hours = {str(n): sum(o.duration_s for o in free if o.noise == n) / 3600.0 for n in plan.noises}
        alarms = {str(n): sum(o.diagnosis != "NONE" for o in free if o.noise == n) for n in plan.noises}
        confusion = {
            f: dict(Counter(o.diagnosis for o in faulty if o.fault == f and not o.false_alarm))
            | {"false alarm": sum(o.false_alarm for o in faulty if o.fault == f)}
            for f in plan.faults
        }
        out["variants"][variant] = {
            "fault_runs": len(faulty),
            "correct": sum(o.correct for o in faulty),
            "unisolated": sum(o.diagnosis == "FAULT_UNISOLATED" and not o.false_alarm for o in faulty),
            "none": sum(o.diagnosis == "NONE" for o in faulty),
            "wrong_component": sum(o.wrong for o in faulty),
            "wrong_component_by_noise": {
                str(n): sum(o.wrong for o in faulty if o.noise == n) for n in plan.noises
            },
            "wrong_component_by_mismatch": {
                str(m): sum(o.wrong for o in faulty if o.mismatch == m) for m in plan.mismatches
            },
            "fault_free_alarms_by_mismatch": {
                str(m): sum(o.diagnosis != "NONE" for o in free if o.mismatch == m) for m in plan.mismatches
            },
            "false_alarms_in_fault_runs": sum(o.false_alarm for o in faulty),
            "fault_free_hours": hours,
            "fault_free_alarms": alarms,
            "false_alarms_per_hour": {n: alarms[n] / hours[n] if hours[n] else None for n in hours},
            "confusion": confusion,
            "delays_ms": _delays(faulty, plan),
            "smallest": _smallest(faulty, plan),
        }
    return out


def _delays(faulty: list[Outcome], plan: Plan) -> dict:
    """Per sudden fault and speed: median, 95th percentile and worst delay of the correct
    runs at the paper's size and the plant's noise (ms), and how many of how many."""
    out: dict = {}
    for f in plan.faults:
        for v in plan.speeds_m_s:
            runs = [
                o for o in faulty if o.fault == f and o.speed_m_s == v and o.scale == 1.0 and o.noise == 1.0
            ]
            d = np.array([o.delay_s for o in runs if o.correct and o.delay_s is not None])
            out.setdefault(f, {})[str(v)] = {
                "correct": int(d.size),
                "runs": len(runs),
                "median": float(np.median(d)) * 1000 if d.size else None,
                "p95": float(np.percentile(d, 95)) * 1000 if d.size else None,
                "max": float(d.max()) * 1000 if d.size else None,
            }
    return out


def _smallest(faulty: list[Outcome], plan: Plan) -> dict:
    """Per fault and speed, at the plant's noise: the smallest magnitude on the plan's grid
    from which on every run (every manoeuvre, seed, mismatch) is named correctly."""
    out: dict = {}
    for f in plan.faults:
        for v in plan.speeds_m_s:
            best = None
            for scale in sorted(plan.scales, reverse=True):
                runs = [
                    o
                    for o in faulty
                    if o.fault == f and o.speed_m_s == v and o.scale == scale and o.noise == 1.0
                ]
                if not runs or not all(o.correct for o in runs):
                    break
                best = runs[0].magnitude
            out.setdefault(f, {})[str(v)] = best
    return out


def _plots(outcomes: list[Outcome], plan: Plan, out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    fig, axes = plt.subplots(1, len(plan.variants), figsize=(6 * len(plan.variants), 4.5), squeeze=False)
    for ax, variant in zip(axes[0], plan.variants, strict=True):
        data, labels = [], []
        for f in (f for f in plan.faults if f in SUDDEN):
            d = [1000 * o.delay_s for o in outcomes if o.variant == variant and o.fault == f and o.correct
                 and o.scale == 1.0 and o.noise == 1.0 and o.delay_s is not None]  # fmt: skip
            data.append(d or [math.nan])
            labels.append(f.replace("-", "\n"))
        ax.boxplot(data, whis=(0, 100))
        ax.set_xticks(range(1, len(labels) + 1), labels)
        ax.set_title(f"{variant}: delay of correct diagnoses, paper's sizes")
        ax.set_ylabel("onset to diagnosis (ms)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "delays.png", dpi=110)
    plt.close(fig)
    names.append("delays.png")

    fig, axes = plt.subplots(1, len(plan.variants), figsize=(6 * len(plan.variants), 5), squeeze=False)
    for ax, variant in zip(axes[0], plan.variants, strict=True):
        m = np.zeros((len(plan.faults), len(DIAGNOSES)))
        for i, f in enumerate(plan.faults):
            runs = [o for o in outcomes if o.variant == variant and o.fault == f and not o.false_alarm]
            for j, d in enumerate(DIAGNOSES):
                m[i, j] = sum(o.diagnosis == d for o in runs) / max(1, len(runs))
        ax.imshow(m, cmap="Blues", vmin=0, vmax=1)
        ax.set_xticks(range(len(DIAGNOSES)), [SHORT[d] for d in DIAGNOSES], rotation=30, ha="right")
        ax.set_yticks(range(len(plan.faults)), plan.faults)
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=7)
        ax.set_title(f"{variant}: diagnosis given the true fault")
    fig.tight_layout()
    fig.savefig(out_dir / "confusion.png", dpi=110)
    plt.close(fig)
    names.append("confusion.png")
    return names


def _write_runs(outcomes: list[Outcome], path: Path) -> None:
    """Every run, one CSV row: what was done and what the monitor concluded."""
    import csv

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        fields = [*outcomes[0].row(), "expected", "wrong"] if outcomes else []
        w.writerow(fields)
        for o in outcomes:
            w.writerow([*o.row().values(), o.expected, o.wrong])


def _calibration_text(plan: Plan) -> str:
    if plan.calibration == "vehicle":
        minutes = plan.vehicle_seeds * len(THRESHOLD_SPEEDS_M_S) * len(NO_FAULT_SET)
        return (
            f"Calibration `vehicle`: run j drives vehicle j of {plan.seeds}, its parameters drawn within the "
            "mismatch about the parameter file. Each vehicle is calibrated on its own fault-free driving, "
            f"{minutes} min ({plan.vehicle_seeds} runs of 60 s per threshold breakpoint and manoeuvre), as "
            "`sbw-can calibrate` fits a vehicle's logs; the fault-free runs below drive the same vehicles."
        )
    return (
        f"Calibration `shipped`: the shipped file, fit over vehicles within ±{100 * DESIGN_MISMATCH:g} % at "
        f"the plant's noise, on every vehicle; at 2x noise refit on {plan.calibration_seeds} runs per "
        "breakpoint and manoeuvre, each of its own vehicle. Every run draws its own vehicle."
    )


def write_report(outcomes: list[Outcome], plan: Plan, out_dir: Path, took_s: float) -> dict:
    """Write report.md, report.json and the figures into out_dir; returns the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_runs(outcomes, out_dir / "runs.csv")
    s = summary(outcomes, plan)
    s["took_s"] = round(took_s, 1)
    figures = _plots(outcomes, plan, out_dir)
    V = plan.variants
    lines = [
        "# sbw-can evaluation report",
        "",
        f"Plan `{plan.name}`: faults {', '.join(plan.faults)}; magnitudes "
        f"{', '.join(f'{x:g}' for x in plan.scales)} "
        f"x the paper's sizes; speeds {', '.join(f'{v:g}' for v in plan.speeds_m_s)} m/s; manoeuvres "
        f"{', '.join(plan.maneuvers)}; {plan.seeds} seeds; parameter mismatch "
        f"{', '.join(f'±{100 * m:g} %' for m in plan.mismatches)}; sensor noise "
        f"{', '.join(f'{n:g}x' for n in plan.noises)} the plant's. Fault-free: "
        f"{plan.fault_free_seeds} runs of {plan.fault_free_s:g} s per speed, manoeuvre, mismatch and noise. "
        f"{sum(v['fault_runs'] for v in s['variants'].values())} fault runs in {took_s:.0f} s.",
        "",
        _calibration_text(plan),
        "",
        "A diagnosis is *wrong* when it names a component that is not the faulty one; NONE (not "
        "detected) and FAULT_UNISOLATED (detected, not named) are not wrong. A diagnosis before "
        "the onset is a false alarm. Sudden faults are judged 3 s after their onset, ramps 25 s.",
        "",
        "## Summary",
        "",
    ]
    head = ["", *V]
    rows = [
        ["fault runs", *(s["variants"][v]["fault_runs"] for v in V)],
        ["named correctly", *(s["variants"][v]["correct"] for v in V)],
        ["FAULT_UNISOLATED", *(s["variants"][v]["unisolated"] for v in V)],
        ["not detected (NONE)", *(s["variants"][v]["none"] for v in V)],
        ["**wrong component**", *(f"**{s['variants'][v]['wrong_component']}**" for v in V)],
        ["false alarm before the onset", *(s["variants"][v]["false_alarms_in_fault_runs"] for v in V)],
    ]
    if len(plan.mismatches) > 1:
        for m in plan.mismatches:
            rows.append([f"wrong component at ±{100 * m:g} % mismatch",
                         *(s["variants"][v]["wrong_component_by_mismatch"][str(m)] for v in V)])  # fmt: skip
    for n in plan.noises:
        k = str(n)
        rows.append([
            f"fault-free, noise {n:g}x: alarms / hours",
            *(f"{s['variants'][v]['fault_free_alarms'][k]} / {s['variants'][v]['fault_free_hours'][k]:.1f} h"
              for v in V),
        ])  # fmt: skip
    lines += _table(head, rows)
    lines += ["## Confusion matrix: true fault against diagnosis", ""]
    for v in V:
        c = s["variants"][v]["confusion"]
        lines += [f"**{v}** (runs over all magnitudes, speeds, manoeuvres, seeds, mismatch and noise)", ""]
        lines += _table(
            ["true fault", *(SHORT[d] for d in DIAGNOSES), "false alarm"],
            [[f, *(c[f].get(d, 0) for d in DIAGNOSES), c[f]["false alarm"]] for f in plan.faults],
        )
    lines += [f"![confusion]({figures[1]})", ""]
    lines += ["## Detection delay at the paper's sizes (plant's noise)", "",
              "Correct runs / runs, and median / 95th percentile / worst delay in ms.", ""]  # fmt: skip
    rows = []
    for f in (f for f in plan.faults if f in SUDDEN):
        for sp in plan.speeds_m_s:
            cells = []
            for v in V:
                d = s["variants"][v]["delays_ms"][f][str(sp)]
                ms = [_ms(None if d[k] is None else d[k] / 1000) for k in ("median", "p95", "max")]
                cells.append(f"{d['correct']}/{d['runs']}: {' / '.join(ms)}")
            rows.append([f, f"{sp:g}", *cells])
    lines += _table(["fault", "m/s", *V], rows)
    lines += [f"![delays]({figures[0]})", ""]
    lines += ["## Smallest fault named in every run (plant's noise)", "",
              "The smallest magnitude of the grid from which on every run at that speed is named "
              "correctly; '-' when even the largest is not.", ""]  # fmt: skip
    rows = []
    for f in plan.faults:
        for v in V:
            vals = s["variants"][v]["smallest"][f]
            rows.append([f, FAULT_UNITS[f], v, *(("-" if vals[str(sp)] is None else f"{vals[str(sp)]:g}")
                                                  for sp in plan.speeds_m_s)])  # fmt: skip
    lines += _table(["fault", "unit", "variant", *(f"{sp:g} m/s" for sp in plan.speeds_m_s)], rows)
    lines += ["## Slow faults (ramps), all magnitudes", ""]
    rows = []
    for f in (f for f in plan.faults if f in DRIFTS):
        for v in V:
            runs = [o for o in outcomes if o.variant == v and o.fault == f]
            within = [o for o in runs if o.correct and o.delay_s is not None and o.delay_s <= 20.0]
            rows.append([f, v, len(runs), len(within), sum(o.diagnosis == "FAULT_UNISOLATED" for o in runs),
                         sum(o.diagnosis == "NONE" for o in runs), sum(o.wrong for o in runs)])  # fmt: skip
    lines += _table(["ramp", "variant", "runs", "named within 20 s", "unisolated", "none", "wrong"], rows)
    wrong = [o for o in outcomes if o.wrong]
    if wrong:
        lines += ["## Wrong components (the first 30)", ""]
        lines += _table(
            ["variant", "fault", "magnitude", "m/s", "manoeuvre", "seed", "mismatch", "noise", "diagnosis"],
            [[o.variant, o.fault, f"{o.magnitude:g}", f"{o.speed_m_s:g}", o.maneuver, o.seed, o.mismatch,
              f"{o.noise:g}x", o.diagnosis] for o in wrong[:30]],
        )  # fmt: skip
    (out_dir / "report.md").write_text("\n".join(lines))
    (out_dir / "report.json").write_text(json.dumps(s, indent=1))
    return s
