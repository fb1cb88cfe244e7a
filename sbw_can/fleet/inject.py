"""`sbw-can inject` over many logs: one log a task, its faulty copy written beside the
others under the output directory, its report a row.

A task gets a path and the run's settings and writes OUT/<the log's path under the
inputs' common folder> (gzipped if the log was), through a temporary name: a task run
twice (its worker died) writes the same file once. A log that cannot be read is a row
with its error, never a failed run; one that got no fault (no frame of the message
after the onset) has no copy.
"""

from __future__ import annotations

import gzip
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class InjectSettings:
    """What every log of a run gets (paths as text: they travel to workers)."""

    fault: str
    magnitude: float
    onset_s: float
    root: str  # the inputs' common folder: a log's place under it is its copy's under out_dir
    out_dir: str
    profile: str | None = None
    key_dir: str | None = None


@lru_cache(maxsize=4)
def vehicle_key(profile: str | None, key_dir: str | None) -> tuple[Any, Any]:
    """(profile, the [auth] key to re-authenticate with or None), once per process."""
    from sbw_can.bus.profile import load_profile

    prof = load_profile(None if profile is None else Path(profile))
    if key_dir is None or prof.auth is None:
        return prof, None
    from sbw_can.bus.keys import load_key

    return prof, load_key(Path(key_dir), prof.auth.key)


def output_of(path: str, s: InjectSettings) -> Path:
    """Where the faulty copy of the log at `path` goes."""
    return Path(s.out_dir) / Path(path).relative_to(s.root)


def check(s: InjectSettings) -> None:
    """ValueError for settings no log can run with (here first: one error, not a row per log)."""
    from sbw_can.bus.inject import Injector

    prof, key = vehicle_key(s.profile, s.key_dir)
    Injector(prof, s.fault, s.magnitude, s.onset_s, key)


def inject_row(path: str, s: InjectSettings) -> dict[str, Any]:
    """Inject the fault into the log at `path`; its row: the report's figures, or its error."""
    from sbw_can.bus.inject import inject
    from sbw_can.bus.logs import LogError

    t0 = time.perf_counter()
    out = output_of(path, s)
    row: dict[str, Any] = {"path": path, "output": str(out), "error": ""}
    prof, key = vehicle_key(s.profile, s.key_dir)
    gz = path.lower().endswith(".gz")
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with (gzip.open if gz else open)(path, "rb") as src, open(tmp, "wb") as raw:
            # gzip without a name or time in its header: the same log gives the same bytes
            with gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) if gz else raw as dst:
                report = inject(src, dst, prof, s.fault, s.magnitude, s.onset_s, key)
        if report.changed == 0:  # no copy that would pass for a faulty log: the row says why
            tmp.unlink()
            row["output"] = ""
        else:
            tmp.replace(out)
    except (LogError, OSError, ValueError, EOFError) as exc:  # the log's fault: a row
        tmp.unlink(missing_ok=True)
        return {**row, "output": "", "error": f"{type(exc).__name__}: {exc}", "wall_s": _since(t0)}
    return {**row, **report.summary(), "wall_s": _since(t0)}


def _since(t0: float) -> float:
    return round(time.perf_counter() - t0, 4)
