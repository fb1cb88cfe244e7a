"""One log's replay as one row of the fleet table: what a worker runs.

A task gets a path and the run's settings and gives back a row (a dict of the table's
columns, sbw_can.fleet.table): nothing else crosses between processes. A log that cannot
be read, or that breaks off, is a row with its error: a fleet run never fails for one
log. The engine's setup (calibration, the profile's layout and inputs) is made once per
worker process and settings.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, NamedTuple

from sbw_can.fleet.table import AUTH_FAILED_VERDICTS, row_of_error

PATH_FIELDS = ("profile", "calibration", "dbc", "key_dir")  # files the workers read, as text


@dataclass(frozen=True)
class ReplaySettings:
    """What every log of a run is replayed with (paths as text: they travel to workers)."""

    profile: str | None = None
    calibration: str | None = None
    variant: str | None = None
    channel: str | None = None
    dbc: str | None = None
    key_dir: str | None = None

    def namespace(self) -> argparse.Namespace:
        """As the CLI's options, for the shared set-up (sbw_can.cli.vehicle)."""
        d = asdict(self)
        d.update({k: Path(d[k]) for k in PATH_FIELDS if d[k] is not None})
        return argparse.Namespace(command="replay", state_dir=None, **d)


class Setup(NamedTuple):
    cal: Any  # firmware_model.Calibration
    layout: Any  # sbw_can.bus.wire.Layout
    spec: Any  # InputSpec, None for today's contract
    profile: Any  # Profile, None for today's contract
    key: Any  # the profile's [auth] key, None where it secures nothing


@lru_cache(maxsize=4)
def setup(settings: ReplaySettings) -> Setup:
    """The engine's set-up and the secured inputs' key of the settings, made once per
    process. ValueError for settings that cannot run at all (a missing key among them)."""
    from sbw_can.cli.keygen import input_key
    from sbw_can.cli.vehicle import engine_setup, profile_of

    args = settings.namespace()
    profile = profile_of(args)
    return Setup(*engine_setup(args, profile), profile, input_key(args, profile))


def replay_row(path: str, settings: ReplaySettings) -> dict[str, Any]:
    """The row of the log at `path`: its frames, steps, diagnosis and errors."""
    from sbw_can.bus.logs import LogError
    from sbw_can.bus.secured_inputs import InputGuard
    from sbw_can.cli.replay import not_diagnosed
    from sbw_can.diag.replay import replay, summary

    t0 = time.perf_counter()
    cal, layout, spec, profile, key = setup(settings)
    guard = InputGuard(profile.auth, key, None) if key is not None else None  # fresh floors per log
    try:
        engine, report, _ = replay(Path(path), cal, layout, channel=settings.channel, spec=spec, guard=guard)
    except (LogError, OSError, ValueError, EOFError) as exc:  # the log's fault: a row, not a failed run
        return row_of_error(path, profile, exc, time.perf_counter() - t0)
    s = summary(engine, report)
    auth = guard.counts() if guard is not None else {}
    why = not_diagnosed(Path(path), engine, report, layout)  # as `sbw-can replay LOG` says it
    why = None if why is None else why.splitlines()[0].removeprefix("no diagnosis: ").rstrip(".")
    return {
        "path": path,
        "profile": profile.name if profile is not None else "sbw",
        "frames": s["frames"],
        "steps": s["steps"],
        "bus_s": round(s["steps"] * cal.T_s_s, 6),
        "diagnosis": s["diagnosis"] if why is None else "",  # not NONE: nothing was watched
        "detection_time_s": s["detection_time_s"],
        "detection_step": s["detection_step"],
        "not_diagnosed": why or "",
        "sessions": len(s["sessions"]),
        "transitions": len(s["transitions"]),
        "e2e_errors": s["e2e_errors"],
        "auth_failed": sum(c for v in auth.values() for k, c in v.items() if k in AUTH_FAILED_VERDICTS),
        "timeouts": s["timeouts"],
        "malformed_lines": s["malformed_lines"],
        "other_bus_frames": s["other_bus_frames"],
        "truncated": s["truncated"],
        "time_backwards": s["time_backwards"],
        "time_jumps": s["time_jumps"],
        "error": "",
        "wall_s": round(time.perf_counter() - t0, 4),
    }
