"""Threshold calibration as the paper did it: from fault-free runs, no false positive.

The campaign runs every speed breakpoint x manoeuvre of the no-fault set x seed with
random +-10 % mismatch, 60 s each, and sets thresholds at a margin above the worst
fault-free sample. Unfiltered and filtered thresholds are printed side by side
(the paper: the filtered ones are an order of magnitude lower).
"""

from __future__ import annotations

import math
import re
from importlib import resources
from pathlib import Path

from sbw_can.sim.campaign import (
    CAL_SEEDS,
    THRESHOLD_SPEEDS_M_S,
    NoFaultStats,
    Thresholds,
    fit_thresholds,
    no_fault_stats,
)
from sbw_can.sim.design import DesignChoice, choice_from_settings
from sbw_can.sim.params import load_settings


def recompute(
    variant: str | None = None,
    seeds: range = CAL_SEEDS,
    duration_s: float = 60.0,
    speeds: tuple[float, ...] = THRESHOLD_SPEEDS_M_S,
) -> tuple[DesignChoice, NoFaultStats, Thresholds, Thresholds]:
    """Run the campaign; returns the design choice, the statistics, fixed and adaptive fits."""
    settings = load_settings()
    variant = variant or settings["default_variant"]
    choice = choice_from_settings(settings, variant)
    stats = no_fault_stats(choice, speeds, seeds=seeds, duration_s=duration_s)
    return choice, stats, fit_thresholds(stats, adaptive=False), fit_thresholds(stats, adaptive=True)


def format_table(stats: NoFaultStats, fixed: Thresholds, adaptive: Thresholds) -> str:
    """Per speed: unfiltered and filtered fixed thresholds, their ratio, and the adaptive line."""
    deg = math.degrees
    lines = [
        f"margin {fixed.margin:g} x worst fault-free sample; manoeuvres {', '.join(stats.maneuvers)}",
        f"{'speed':>6s} | {'unfiltered thr (deg)':>21s} | {'filtered thr (deg)':>19s} | {'raw/filt':>10s} |"
        f" {'adaptive: thr0 + g*E (deg, deg/deg)':>38s} | {'mean E':>6s}",
        f"{'m/s':>6s} | {'rho1':>10s} {'rho2':>10s} | {'rho1':>9s} {'rho2':>9s} | {'rho1':>4s} {'rho2':>5s} |"
        f" {'rho1':>18s} {'rho2':>19s} | {'deg':>6s}",
    ]
    for s, v in enumerate(stats.speeds):
        r1, r2 = deg(fixed.raw[s, 0]), deg(fixed.raw[s, 1])
        f1, f2 = deg(fixed.thr0[s, 0]), deg(fixed.thr0[s, 1])
        a = adaptive
        lines.append(
            f"{v:6.1f} | {r1:10.3f} {r2:10.3f} | {f1:9.3f} {f2:9.3f} | {r1 / f1:4.1f} {r2 / f2:5.1f} |"
            f" {deg(a.thr0[s, 0]):8.3f} + {a.gain[s, 0]:.3f}E"
            f" {deg(a.thr0[s, 1]):8.3f} + {a.gain[s, 1]:.3f}E |"
            f" {deg(stats.mean_excitation[s]):6.2f}"
        )
    return "\n".join(lines)


def render_section(variant: str, thr: Thresholds) -> str:
    deg = math.degrees
    fmt = ", ".join
    return (
        f"# BEGIN thresholds.{variant}\n"
        f"[thresholds.{variant}]\n"
        f"speeds_m_s = [{fmt(f'{v:g}' for v in thr.speeds)}]\n"
        f"rho1_deg = [{fmt(f'{deg(t):.4f}' for t in thr.thr0[:, 0])}]\n"
        f"rho2_deg = [{fmt(f'{deg(t):.4f}' for t in thr.thr0[:, 1])}]\n"
        f"gain1 = [{fmt(f'{g:.4f}' for g in thr.gain[:, 0])}]\n"
        f"gain2 = [{fmt(f'{g:.4f}' for g in thr.gain[:, 1])}]\n"
        f"# END thresholds.{variant}"
    )


def bundled_settings_path() -> Path:
    return Path(str(resources.files("sbw_can").joinpath("data", "calibration.toml")))


def write_section(path: Path, variant: str, thr: Thresholds) -> None:
    """Replace the marked [thresholds.<variant>] block of calibration.toml."""
    text = path.read_text()
    pattern = re.compile(
        rf"# BEGIN thresholds\.{re.escape(variant)}\n.*?# END thresholds\.{re.escape(variant)}", re.S
    )
    if not pattern.search(text):
        raise ValueError(f"{path}: no marked block for thresholds.{variant}")
    path.write_text(pattern.sub(lambda _: render_section(variant, thr), text))
