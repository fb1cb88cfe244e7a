"""Figures in the manner of the paper's Fig. 4-9: raw and filtered residuals, thresholds."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import firmware_model as fm
from sbw_can.sim.simulate import Result, grid_index


def plot_result(res: Result, path: Path) -> None:
    """Raw residuals (with the unfiltered threshold if known) and filtered residuals with
    the thresholds in force (dotted), the fault onset marked; written as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.meas.t_s
    tr = res.trace
    sc = res.scenario
    active = tr.status != fm.Status.INIT
    deg = np.degrees
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    names = ("rho1 (trusts current)", "rho2 (trusts yaw rate)")
    for j, colour in enumerate(("tab:blue", "tab:orange")):
        axes[0].plot(t, deg(tr.rho_raw_rad[:, j]), color=colour, lw=0.9, label=names[j])
        axes[j + 1].plot(
            t[active], deg(tr.rho_f_rad[active, j]), color=colour, lw=0.9, label=f"filtered {names[j]}"
        )
        thr = deg(tr.threshold_rad[:, j])
        axes[j + 1].plot(t[active], thr[active], "k:", lw=1.0, label="threshold")
        axes[j + 1].plot(t[active], -thr[active], "k:", lw=1.0)
        axes[j + 1].set_ylabel("deg")
    axes[0].set_ylabel("deg")
    axes[0].set_title(
        f"{sc.fault} {sc.magnitude_value:g} at {sc.onset_s:g} s, {sc.maneuver} at {sc.speed_m_s:g} m/s, "
        f"seed {sc.seed}, variant {res.cal.variant}"
    )
    flagged = np.flatnonzero(tr.diagnosis != fm.Diagnosis.NONE)
    for ax in axes:
        if sc.fault != "none":
            ax.axvline(sc.onset_s, color="tab:red", lw=0.8, ls="--", label="onset")
        if flagged.size:
            ax.axvline(
                t[flagged[0]], color="tab:green", lw=0.8, label=fm.Diagnosis(int(tr.diagnosis[-1])).name
            )
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    k = grid_index(res.cal, sc.speed_m_s)
    thr1, thr2 = res.cal.threshold1_rad[k], res.cal.threshold2_rad[k]
    axes[2].set_xlabel(
        f"time (s); fixed part of the thresholds {math.degrees(thr1):.3f} / {math.degrees(thr2):.3f} deg"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_status_frames(trace, path: Path, title: str) -> None:
    """Filtered residuals and thresholds of a replay (a `replay.StatusTrace`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = trace.t_s
    active = trace.status == fm.Status.ACTIVE
    flagged = np.flatnonzero(trace.diagnosis != fm.Diagnosis.NONE)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for j, (ax, colour) in enumerate(zip(axes, ("tab:blue", "tab:orange"), strict=True)):
        rho, thr = trace.rho_deg[:, j], trace.threshold_deg[:, j]
        ax.plot(t, np.where(active, rho, np.nan), color=colour, lw=0.9, label=f"filtered rho{j + 1}")
        ax.plot(t, np.where(active, thr, np.nan), "k:", lw=1.0, label="threshold")
        ax.plot(t, np.where(active, -thr, np.nan), "k:", lw=1.0)
        if len(flagged):
            k = flagged[0]
            ax.axvline(t[k], color="tab:green", lw=0.8, label=fm.Diagnosis(int(trace.diagnosis[k])).name)
        ax.set_ylabel("deg")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[0].set_title(title)
    axes[1].set_xlabel("time (s, log timebase)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
