"""Threshold calibration as the paper did it: from fault-free runs, no false positive.

The campaign runs every speed breakpoint x manoeuvre of the no-fault set x seed with
random +-10 % mismatch, 60 s each, and sets thresholds at a margin above the worst
fault-free sample. Unfiltered and filtered thresholds are printed side by side
(the paper: the filtered ones are an order of magnitude lower).

A fit is written into a user's settings file, never into the installed package, and
only from a campaign at least as large as the one the shipped thresholds come from.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from sbw_can.sim.bounds import line_bound
from sbw_can.sim.calibration import settings_path
from sbw_can.sim.campaign import (
    CAL_SEEDS,
    GAIN_GRID,
    MARGIN,
    N_RES,
    SLOW_GAIN_GRID,
    SLOW_RESIDUALS,
    THRESHOLD_SPEEDS_M_S,
    NoFaultStats,
    SlowThresholds,
    Thresholds,
    fit_thresholds,
    no_fault_stats,
)
from sbw_can.sim.design import SLOW_KEYS, DesignChoice, choice_from_settings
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
    choice = choice_from_settings(settings, variant, cusum_fit=False)  # thresholds first, on |rho'|
    stats = no_fault_stats(choice, speeds, seeds=seeds, duration_s=duration_s)
    return choice, stats, fit_thresholds(stats, adaptive=False), fit_thresholds(stats, adaptive=True)


def format_table(stats: NoFaultStats, fixed: Thresholds, adaptive: Thresholds) -> str:
    """Per speed: unfiltered and filtered fixed thresholds, their ratio, and the adaptive line."""
    deg = math.degrees
    lines = [
        f"margin {fixed.margin:g} x worst fault-free sample; manoeuvres {', '.join(stats.maneuvers)}",
        f"{'speed':>6s} | {'unfiltered thr (deg)':>21s} | {'filtered thr (deg)':>19s} | {'raw/filt':>10s} |"
        f" {'adaptive: thr0 + g*E (deg, deg/deg; rho_b deg/s, deg/s per deg)':>78s} | {'mean E':>6s}",
        f"{'m/s':>6s} | {'rho1':>10s} {'rho2':>10s} | {'rho1':>9s} {'rho2':>9s} | {'rho1':>4s} {'rho2':>5s} |"
        f" {'rho1':>18s} {'rho2':>19s} {'rho3':>19s} {'rho_b':>19s} | {'deg':>6s}",
    ]
    for s, v in enumerate(stats.speeds):
        r1, r2 = deg(fixed.raw[s, 0]), deg(fixed.raw[s, 1])
        f1, f2 = deg(fixed.thr0[s, 0]), deg(fixed.thr0[s, 1])
        a = adaptive
        lines.append(
            f"{v:6.1f} | {r1:10.3f} {r2:10.3f} | {f1:9.3f} {f2:9.3f} | {r1 / f1:4.1f} {r2 / f2:5.1f} |"
            f" {deg(a.thr0[s, 0]):8.3f} + {a.gain[s, 0]:.3f}E"
            f" {deg(a.thr0[s, 1]):8.3f} + {a.gain[s, 1]:.3f}E"
            f" {deg(a.thr0[s, 2]):8.3f} + {a.gain[s, 2]:.3f}E"
            f" {deg(a.thr0[s, 3]):8.3f} + {a.gain[s, 3]:.3f}E |"
            f" {deg(stats.mean_excitation[s]):6.2f}"
        )
    return "\n".join(lines)


def render_section(variant: str, thr: Thresholds) -> str:
    deg = math.degrees
    fmt = ", ".join
    return (
        f"# BEGIN thresholds.{variant}\n"
        f"[thresholds.{variant}]\n"
        f"speeds_m_s = [{fmt(f'{v:.10g}' for v in thr.speeds)}]\n"
        f"rho1_deg = [{fmt(f'{deg(t):.4f}' for t in thr.thr0[:, 0])}]\n"
        f"rho2_deg = [{fmt(f'{deg(t):.4f}' for t in thr.thr0[:, 1])}]\n"
        f"gain1 = [{fmt(f'{g:.4f}' for g in thr.gain[:, 0])}]\n"
        f"gain2 = [{fmt(f'{g:.4f}' for g in thr.gain[:, 1])}]\n"
        f"rho3_deg = [{fmt(f'{deg(t):.4f}' for t in thr.thr0[:, 2])}]\n"
        f"rhob_deg_s = [{fmt(f'{deg(t):.4f}' for t in thr.thr0[:, 3])}]\n"
        f"gain3 = [{fmt(f'{g:.4f}' for g in thr.gain[:, 2])}]\n"
        f"gainb = [{fmt(f'{g:.4f}' for g in thr.gain[:, 3])}]\n"
        f"# END thresholds.{variant}"
    )


def render_slow_section(variant: str, slow: SlowThresholds) -> str:
    """The marked [slow.<variant>] block of a slow channel's schedule (angles in degrees)."""
    deg = math.degrees
    fmt = ", ".join
    rows = [f"speeds_m_s = [{fmt(f'{v:.10g}' for v in slow.speeds)}]"]
    n = len(SLOW_RESIDUALS)  # SLOW_KEYS: the thresholds in SLOW_RESIDUALS' order, then the gains
    for j in range(n):
        rows.append(f"{SLOW_KEYS[j][1]} = [{fmt(f'{deg(t):.4f}' for t in slow.thr0[:, j])}]")
        rows.append(f"{SLOW_KEYS[n + j][1]} = [{fmt(f'{g:.4f}' for g in slow.gain[:, j])}]")
    return "\n".join([f"# BEGIN slow.{variant}", f"[slow.{variant}]", *rows, f"# END slow.{variant}"])


def format_slow(slow: SlowThresholds) -> str:
    """The slow schedule per speed: thr0 + g |command| of each offset."""
    deg = math.degrees
    lines = ["slow channel: offsets' thresholds thr0 + g C, C the command's slow level (deg)",
             f"{'m/s':>6s} | {'rho_b (deg/s)':>20s} {'rho3 (deg)':>20s} {'rho1 (deg)':>20s}"]  # fmt: skip
    for s, v in enumerate(slow.speeds):
        cells = [f"{deg(slow.thr0[s, j]):8.3f} + {slow.gain[s, j]:.3f}C" for j in range(len(SLOW_RESIDUALS))]
        lines.append(f"{v:6.1f} | " + " ".join(f"{c:>20s}" for c in cells))
    return "\n".join(lines)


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


def write_section(
    path: Path,
    variant: str,
    thr: Thresholds,
    base: Path | None = None,
    provenance: str | None = None,
    fresh: bool = False,
    ratios: tuple[float, ...] | None = None,
    make_default: bool = False,
    blocks: tuple[tuple[str, str], ...] = (),
) -> None:
    """Replace the marked [thresholds.<variant>] block of the settings file at `path`; a
    missing file starts as a copy of `base` (default: the bundled calibration.toml).
    Written whole under a temporary name, then renamed. Refuses the package's own files.
    `provenance`: the marked [calibrated] block (`sbw-can calibrate`), replaced or appended;
    `fresh`: start from `base` even where `path` exists; `ratios`: the variant's noise
    ratios (observers 1, 2, 3) written in its [variant.<variant>] table; `make_default`:
    the file's default_variant becomes this one (a vehicle's calibration runs what was
    fitted, not the bundled default with thresholds of our own plant); `blocks`: (kind,
    text) of the variant's further marked blocks, [cusum.<variant>] (`sbw_can.sim.cusum`)
    or [slow.<variant>] (`render_slow_section`), each replaced or appended."""
    path = Path(path)
    if in_package(path):
        raise ValueError(f"{path} is inside the installed package: write a user file (--write FILE)")
    try:
        text = (path if path.exists() and not fresh else (base or bundled_settings_path())).read_text()
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from exc
    pattern = re.compile(
        rf"# BEGIN thresholds\.{re.escape(variant)}\n.*?# END thresholds\.{re.escape(variant)}", re.S
    )
    if not pattern.search(text):
        raise ValueError(f"{path}: no marked block for thresholds.{variant}")
    text = pattern.sub(lambda _: render_section(variant, thr), text)
    if ratios is not None:
        table = re.compile(rf"(\[variant\.{re.escape(variant)}\]\n(?:[^\[].*\n|\n)*)")
        match = table.search(text)
        if match is None:
            raise ValueError(f"{path}: no [variant.{variant}] table")
        body = match.group(1)
        for j, r in enumerate(ratios, start=1):
            line = f"ratio{j}_A2_per_rad2_s2 = {r:.6g}"
            body, found = re.subn(rf"^ratio{j}_A2_per_rad2_s2 = .*$", line, body, flags=re.M)
            if not found:  # a variant that left it at its default: written, so that it scales
                body = body.rstrip("\n") + f"\n{line}\n" + ("\n" if body.endswith("\n\n") else "")
        text = text[: match.start(1)] + body + text[match.end(1) :]
    if make_default:
        text, found = re.subn(
            r"^default_variant = .*$", f'default_variant = "{variant}"', text, count=1, flags=re.M
        )
        if not found:
            raise ValueError(f"{path}: no default_variant line")
    for kind, block in blocks:
        name = re.escape(f"{kind}.{variant}")
        fit = re.compile(rf"# BEGIN {name}\n.*?# END {name}", re.S)
        text = (
            fit.sub(lambda _, b=block: b, text)
            if fit.search(text)
            else text.rstrip("\n") + "\n\n" + block + "\n"
        )
    if provenance is not None:
        made = re.compile(r"# BEGIN calibrated\n.*?# END calibrated\n?", re.S)
        block = f"# BEGIN calibrated\n{provenance.strip()}\n# END calibrated\n"
        text = made.sub(lambda _: block, text) if made.search(text) else text.rstrip("\n") + "\n\n" + block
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


# --- Thresholds from the user's own fault-free logs (`sbw-can calibrate`) -------------
# A log's steps are binned by speed around the breakpoints (edges at the geometric
# midpoints), each bin's thresholds fit as the campaign's are, and written as a
# staircase, flat over each bin, NaN (the core: SUSPENDED) over a bin without data.
MIN_BIN_S = 60.0  # ACTIVE seconds a bin needs before thresholds are set from it
MIN_LOG_ACTIVE_S = 10.0  # a log diagnosed for less is too short to calibrate on
# Logs whose driver's filtered steering activity E never exceeds this hold no manoeuvre:
# the driver's corrections alone reach 0.08 deg (straight driving or a steady turn), every
# manoeuvre of the set exceeds 0.13 deg, up to 39 m/s. Thresholds set on such logs alone
# stand on noise and false-alarm at the first manoeuvre.
QUIET_EXCITATION_DEG = 0.1
EDGE_GAP = 1e-9  # relative step between a bin's last breakpoint and the next bin's first


@dataclass(frozen=True)
class LogSamples:
    """A log's ACTIVE steps: the speed row the core used (m/s), the |rho_j'| of RESIDUALS
    (rad; rho_b's rad/s) and E (rad); with a slow channel, the |offset estimates| of
    SLOW_RESIDUALS and the command's level they scale with (rad)."""

    name: str
    row_speed_m_s: np.ndarray
    rho_abs_rad: np.ndarray  # (n, N_RES)
    excitation_rad: np.ndarray
    slow_abs_rad: np.ndarray | None = None  # (n, 3)
    slow_level_rad: np.ndarray | None = None  # (n,)


def bin_edges(speeds: tuple[float, ...], v_min: float, v_max: float) -> np.ndarray:
    """Edges of the bins around the breakpoints: v_min, geometric midpoints, v_max."""
    mids = [math.sqrt(a * b) for a, b in itertools.pairwise(speeds)]
    return np.array([v_min, *mids, v_max])


def row_speeds(grid_m_s: tuple[float, ...], speed_m_s: np.ndarray) -> np.ndarray:
    """The speed of the grid row the core reads its thresholds from (nearest in log speed)."""
    grid = np.asarray(grid_m_s)
    pos = np.log(speed_m_s / grid[0]) / math.log(grid[1] / grid[0])
    k0 = np.clip(np.floor(pos).astype(np.int64), 0, grid.size - 2)
    k = np.where(pos - k0 >= 0.5, k0 + 1, k0)
    return grid[np.clip(k, 0, grid.size - 1)]


@dataclass(frozen=True)
class BinSums:
    """Logs' samples reduced per speed bin to maxima and sums, so that logs reduce one
    at a time (a cluster's tasks, sbw_can.fleet.calibrate) to what `log_stats` needs.
    Maxima are exact in any grouping; the sums are folded in path order, so that a
    cluster and one process give the same bits. NaN: no sample in the bin."""

    count: np.ndarray  # (bins,) ACTIVE steps
    peak: np.ndarray  # (bins, N_RES) max |rho_j'|
    bound: np.ndarray  # (bins, N_RES, candidates) max(|rho_j'| - g E), bounds.line_bound
    sum_e: np.ndarray  # (bins,) sum of E
    slow_bound: np.ndarray | None = None  # (bins, len(SLOW_RESIDUALS), candidates)
    sum_level: np.ndarray | None = None  # (bins,) sum of the command's slow level

    def __add__(self, other: BinSums) -> BinSums:
        slow = self.slow_bound is not None and other.slow_bound is not None
        return BinSums(
            self.count + other.count, np.fmax(self.peak, other.peak), np.fmax(self.bound, other.bound),
            self.sum_e + other.sum_e,
            np.fmax(self.slow_bound, other.slow_bound) if slow else None,
            self.sum_level + other.sum_level if slow else None,  # type: ignore[operator]
        )  # fmt: skip


def bin_sums(sample: LogSamples, edges: np.ndarray) -> BinSums:
    """One log's samples reduced per bin of `edges`."""
    nb = edges.size - 1
    which = np.searchsorted(edges[1:-1], sample.row_speed_m_s)
    slow = sample.slow_abs_rad is not None and sample.slow_level_rad is not None
    out = BinSums(
        np.zeros(nb, dtype=np.int64), np.full((nb, N_RES), np.nan),
        np.full((nb, N_RES, GAIN_GRID.shape[1]), np.nan), np.zeros(nb),
        np.full((nb, len(SLOW_RESIDUALS), SLOW_GAIN_GRID.shape[1]), np.nan) if slow else None,
        np.zeros(nb) if slow else None,
    )  # fmt: skip
    for b in range(nb):
        sel = which == b
        if not sel.any():
            continue
        rho, e = sample.rho_abs_rad[sel], sample.excitation_rad[sel]
        out.count[b] = sel.sum()
        out.peak[b] = rho.max(axis=0)
        out.bound[b] = line_bound(rho, e, GAIN_GRID)
        out.sum_e[b] = e.sum()
        if out.slow_bound is not None and out.sum_level is not None:
            level = sample.slow_level_rad[sel]  # type: ignore[index]
            out.slow_bound[b] = line_bound(sample.slow_abs_rad[sel], level, SLOW_GAIN_GRID)  # type: ignore[index]
            out.sum_level[b] = level.sum()
    return out


def log_stats(sums: BinSums, speeds: tuple[float, ...], T_s: float) -> tuple[NoFaultStats, np.ndarray]:
    """The campaign's statistics (NaN where a bin has no sample) from logs' reduced
    samples, and the ACTIVE seconds per bin."""
    n = np.maximum(sums.count, 1)
    peak = np.full((len(speeds), N_RES + 2), np.nan)
    peak[:, :N_RES] = sums.peak
    mean_e = np.where(sums.count > 0, sums.sum_e / n, 0.0)
    slow_level = None if sums.sum_level is None else np.where(sums.count > 0, sums.sum_level / n, 0.0)
    stats = NoFaultStats(
        speeds, ("logs",), peak, sums.bound, mean_e, peak[:, None, :], sums.slow_bound, slow_level
    )
    return stats, sums.count * T_s


def staircase(thr: Thresholds, edges: np.ndarray, covered: np.ndarray) -> Thresholds:
    """Each bin's fitted values held flat across it (two breakpoints per bin), NaN over the
    bins not covered, so that the core's linear schedule reads a bin's own values at
    every speed row inside it."""
    speeds, thr0, gain = [], [], []
    for b in range(len(thr.speeds)):
        lo = edges[b] if b == 0 else edges[b] * (1.0 + EDGE_GAP)
        for v in (lo, edges[b + 1]):
            speeds.append(float(v))
            thr0.append(thr.thr0[b] if covered[b] else (math.nan,) * thr.thr0.shape[1])
            gain.append(thr.gain[b] if covered[b] else (math.nan,) * thr.gain.shape[1])
    raw = np.full((len(speeds), 2), np.nan)
    return Thresholds(tuple(speeds), np.array(thr0), np.array(gain), raw, thr.margin)


def slow_staircase(slow: SlowThresholds, edges: np.ndarray, covered: np.ndarray) -> SlowThresholds:
    """The slow schedule held flat across each bin as `staircase` holds the thresholds."""
    flat = staircase(Thresholds(slow.speeds, slow.thr0, slow.gain, np.zeros((len(slow.speeds), 2)), 1.0),
                     edges, covered)  # fmt: skip
    return SlowThresholds(flat.speeds, flat.thr0, flat.gain)
