"""Threshold calibration as the paper did it: from fault-free runs, no false positive.

The campaign runs every speed breakpoint x manoeuvre of the no-fault set x seed with
random +-10 % mismatch, 60 s each, and sets thresholds at a margin above the worst
fault-free sample. Unfiltered and filtered thresholds are printed side by side
(the paper: the filtered ones are an order of magnitude lower).

A fit is written into a user's settings file, never into the installed package, and
only from a campaign at least as large as the one the shipped thresholds come from.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from importlib import resources
from pathlib import Path

from sbw_can.sim.calibration import settings_path
from sbw_can.sim.campaign import (
    CAL_SEEDS,
    MARGIN,
    THRESHOLD_SPEEDS_M_S,
    NoFaultStats,
    Thresholds,
    fit_thresholds,
    no_fault_stats,
)
from sbw_can.sim.design import DesignChoice, choice_from_settings
from sbw_can.sim.params import load_settings

# The smallest campaign whose fit may be written: the one the shipped thresholds come
# from, whose false-alarm rate was measured (0 of 240 fault-free 60 s runs,
# scripts/targets.py). The thresholds sit a margin above the worst fault-free peak, and
# fewer or shorter runs see a lower worst peak: 1 seed x 5 s gave false alarms.
MIN_WRITE_SEEDS = len(CAL_SEEDS)
MIN_WRITE_DURATION_S = 60.0


def recompute(
    variant: str | None = None,
    seeds: range = CAL_SEEDS,
    duration_s: float = 60.0,
    speeds: tuple[float, ...] = THRESHOLD_SPEEDS_M_S,
) -> tuple[DesignChoice, NoFaultStats, Thresholds, Thresholds]:
    """Run the campaign; returns the design choice, the statistics, fixed and adaptive fits."""
    settings = load_settings(settings_path())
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


def check_campaign(seeds: int, duration_s: float) -> None:
    """ValueError unless a campaign of `seeds` x `duration_s` is large enough to write."""
    if seeds < MIN_WRITE_SEEDS or duration_s < MIN_WRITE_DURATION_S:
        raise ValueError(
            f"a campaign of {seeds} seeds x {duration_s:g} s is too small to write: the thresholds are "
            f"{MARGIN:g} x the worst fault-free peak, and fewer or shorter runs miss the peaks that "
            f"raise false alarms; the minimum is the shipped campaign, {MIN_WRITE_SEEDS} seeds x "
            f"{MIN_WRITE_DURATION_S:g} s per speed and manoeuvre"
        )


def in_package(path: Path) -> bool:
    """Whether `path` lies in the installed sbw_can package (its data directory included)."""
    package = Path(os.path.realpath(str(resources.files("sbw_can"))))
    return Path(os.path.realpath(path)).is_relative_to(package)


def write_section(path: Path, variant: str, thr: Thresholds, base: Path | None = None) -> None:
    """Replace the marked [thresholds.<variant>] block of the settings file at `path`; a
    missing file starts as a copy of `base` (default: the bundled calibration.toml).
    Written whole under a temporary name, then renamed. Refuses the package's own files."""
    path = Path(path)
    if in_package(path):
        raise ValueError(f"{path} is inside the installed package: write a user file (--write FILE)")
    try:
        text = (path if path.exists() else (base or bundled_settings_path())).read_text()
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from exc
    pattern = re.compile(
        rf"# BEGIN thresholds\.{re.escape(variant)}\n.*?# END thresholds\.{re.escape(variant)}", re.S
    )
    if not pattern.search(text):
        raise ValueError(f"{path}: no marked block for thresholds.{variant}")
    text = pattern.sub(lambda _: render_section(variant, thr), text)
    tomllib.loads(text)  # what is written reads back
    real = Path(os.path.realpath(path))
    tmp = real.with_name(f".{real.name}.{os.getpid()}.part")
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text)
        os.replace(tmp, real)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ValueError(f"cannot write {path}: {exc.strerror or exc}") from exc
