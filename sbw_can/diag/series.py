"""A log's profile quantities as time series on one uniform grid (design time: `identify`).

Each mapped message's frames are checked as the monitor checks them (length, checksum or
CRC, quality flag) and decoded by cantools into SI; each quantity is then interpolated
onto the grid of the profile's step. A step in a gap of a quantity's frames (more than
four of its cycles) is NaN, so that a gap in the log is never read as a value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sbw_can.bus.frames import Frames
from sbw_can.bus.logs import BLOCK_FRAMES, open_log
from sbw_can.bus.profile import Profile

STALE_CYCLES = 4.0  # as the engine's (sbw_can.diag.inputs)


@dataclass(frozen=True)
class Series:
    """One log on the grid t_s (s): each quantity in SI (NaN where it is invalid)."""

    path: str
    t_s: np.ndarray
    values: dict[str, np.ndarray]

    def get(self, quantity: str) -> np.ndarray | None:
        return self.values.get(quantity)


def read_series(path: Path, profile: Profile) -> Series:
    """The profile's quantities of the log at `path`, on the profile's step grid: each
    interpolated linearly between its good frames (a hold would delay each by half its
    cycle, the yaw rate beside the steer angle), NaN across a gap of more than four cycles
    and outside its first and last frame."""
    by_id = {spec.frame_id: name for name, spec in profile.messages.items()}
    times: dict[str, list[float]] = {q: [] for q in profile.quantities}
    vals: dict[str, list[float]] = {q: [] for q in profile.quantities}
    reader = open_log(path, profile.channel)
    fr = Frames.empty(BLOCK_FRAMES)
    while k := reader.read(fr):
        for j in range(k):
            name = by_id.get(int(fr.ids[j]))
            if name is None or fr.flags[j]:
                continue
            spec = profile.messages[name]
            data = bytes(fr.data[j, : fr.dlen[j]])
            if len(data) != spec.length or not spec.protection.check(spec.frame_id, data):
                continue
            decoded = profile.db.decode_message(name, data, decode_choices=False, scaling=True)
            for q, m in profile.quantities.items():
                if m.message != name:
                    continue
                if m.quality is not None and int(decoded[m.quality[0]]) not in m.quality[1]:
                    continue
                times[q].append(float(fr.ts[j]))
                vals[q].append(sum(float(decoded[s]) for s in m.signals) * m.to_si)
    starts = [ts[0] for ts in times.values() if ts]
    if not starts:
        raise ValueError(f"{path}: no frame of the profile's quantities")
    t0, t1 = min(starts), max(ts[-1] for ts in times.values() if ts)
    grid = t0 + profile.step_s * np.arange(max(int((t1 - t0) / profile.step_s), 0) + 1)
    out = {}
    for q in profile.quantities:
        ts, vs = np.asarray(times[q]), np.asarray(vals[q])
        on_grid = np.full(grid.shape, math.nan)
        if ts.size >= 2:
            k = np.clip(np.searchsorted(ts, grid, side="right") - 1, 0, ts.size - 2)
            gap = ts[k + 1] - ts[k]
            inside = (grid >= ts[0]) & (grid <= ts[-1])
            ok = inside & (gap <= STALE_CYCLES * profile.messages[profile.quantities[q].message].cycle_s)
            on_grid[ok] = np.interp(grid[ok], ts, vs)
        out[q] = on_grid
    return Series(str(path), grid, out)
