"""Design sweep: isolation performance against observer 2's noise ratio.

For each ratio the thresholds are refitted from fault-free runs (they depend on the
observer), then every fault is run over seeds and speeds. What a calibration
engineer reads off it: the band of ratios where every fault isolates correctly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from sbw_can.sim.campaign import (
    EXPECTED,
    fault_runs,
    fit_thresholds,
    no_fault_stats,
    with_thresholds,
)
from sbw_can.sim.design import DesignChoice


@dataclass(frozen=True)
class SweepRow:
    ratio2: float
    speed_m_s: float
    fault: str
    correct: int
    runs: int
    worst_delay_s: float | None
    threshold1_deg: float  # fixed part at this speed
    threshold2_deg: float


def sweep(
    base: DesignChoice,
    ratios: list[float],
    speeds: list[float],
    n_seeds: int = 10,
    adaptive: bool = True,
    duration_s: float = 30.0,
) -> list[SweepRow]:
    rows: list[SweepRow] = []
    for ratio in ratios:
        choice = replace(base, ratio2=ratio)
        stats = no_fault_stats(choice, speeds, seeds=range(n_seeds), duration_s=duration_s)
        thr = fit_thresholds(stats, adaptive)
        choice = with_thresholds(choice, thr)
        for fault in EXPECTED:
            runs = fault_runs(choice, fault, speeds, seeds=tuple(range(1000, 1000 + n_seeds)))
            for s, v in enumerate(speeds):
                mine = [r for r in runs if r.speed_m_s == v]
                good = [r for r in mine if r.diagnosis == EXPECTED[fault] and not r.false_alarm]
                delays = [r.delay_s for r in good if r.delay_s is not None]
                rows.append(
                    SweepRow(
                        ratio,
                        v,
                        fault,
                        len(good),
                        len(mine),
                        max(delays) if delays else None,
                        math.degrees(thr.thr0[s, 0]),
                        math.degrees(thr.thr0[s, 1]),
                    )
                )
    return rows


def format_rows(rows: list[SweepRow]) -> str:
    faults = list(EXPECTED)
    speeds = sorted({r.speed_m_s for r in rows})
    head = "ratio2 (A^2/(rad/s)^2)  speed  " + "  ".join(f"{f:>20s}" for f in faults)
    lines = [head, "-" * len(head)]
    for ratio in sorted({r.ratio2 for r in rows}):
        for v in speeds:
            cells = []
            for f in faults:
                r = next(x for x in rows if x.ratio2 == ratio and x.speed_m_s == v and x.fault == f)
                d = f"{1000 * r.worst_delay_s:.0f} ms" if r.worst_delay_s is not None else "-"
                cells.append(f"{r.correct:>3d}/{r.runs:<3d} {d:>8s}")
            lines.append(f"{ratio:>22.0e}  {v:5.1f}  " + "  ".join(f"{c:>20s}" for c in cells))
    return "\n".join(lines)


def plot_rows(rows: list[SweepRow], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speeds = sorted({r.speed_m_s for r in rows})
    fig, axes = plt.subplots(1, len(speeds), figsize=(4.2 * len(speeds), 3.6), sharey=True)
    for ax, v in zip(np.atleast_1d(axes), speeds, strict=True):
        for f in EXPECTED:
            pts = sorted((r.ratio2, r.correct / r.runs) for r in rows if r.speed_m_s == v and r.fault == f)
            ax.semilogx([p[0] for p in pts], [100 * p[1] for p in pts], "o-", label=f)
        ax.set_title(f"{v:g} m/s")
        ax.set_xlabel("observer 2 noise ratio, A^2/(rad/s)^2")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("correctly isolated, % of seeds")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
