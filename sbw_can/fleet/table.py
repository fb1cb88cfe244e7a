"""The fleet table: one row per log, written as Parquet (pyarrow) and CSV side by side.

Rows are ordered by path whatever the order the tasks finished in. A log that could not
be read is a row with its `error` and zero counts. `wall_s`, the task's time, is the one
column that differs from run to run; every other column is the log's alone.
"""

from __future__ import annotations

import contextlib
import csv
import os
from collections import Counter
from pathlib import Path
from typing import Any

AUTH_FAILED_VERDICTS = ("AUTH_FAILED", "REPLAYED")
# name: (pyarrow type name, what it is)
COLUMNS = {
    "path": ("string", "the log, absolute"),
    "profile": ("string", "the vehicle profile's name (sbw: today's contract)"),
    "frames": ("int64", "frames read"),
    "steps": ("int64", "monitor steps taken"),
    "bus_s": ("float64", "bus time stepped: steps x T_s"),
    "diagnosis": ("string", "the first diagnosis latched (NONE: none; empty: not diagnosed, or unreadable)"),
    "detection_time_s": ("float64", "its time on the log's clock (empty: none)"),
    "detection_step": ("int64", "its step"),
    "not_diagnosed": ("string", "why the monitor diagnosed nothing: no step, or none ACTIVE (empty: it ran)"),
    "sessions": ("int64", "sessions in the log (its clock jumped between them)"),
    "transitions": ("int64", "status, diagnosis and time-base transitions"),
    "e2e_errors": ("int64", "input frames failing E2E, checksum, counter, length or authentication"),
    "auth_failed": ("int64", "secured input frames forged or replayed (a profile's [auth])"),
    "timeouts": ("int64", "steps with an input timed out"),
    "malformed_lines": ("int64", "log lines that are not frames"),
    "other_bus_frames": ("int64", "frames of another channel"),
    "truncated": ("bool", "the log breaks off (a cut .gz, a torn last line)"),
    "time_backwards": ("int64", "frames behind the clock"),
    "time_jumps": ("int64", "jumps of the frames' clock"),
    "error": ("string", "why the log could not be replayed (empty: it was)"),
    "wall_s": ("float64", "the task's wall time (the one column that varies between runs)"),
}
DIAGNOSTIC = tuple(c for c in COLUMNS if c != "wall_s")  # identical however the run is spread


def row_of_error(path: str, profile: Any, exc: BaseException, wall_s: float) -> dict[str, Any]:
    """The row of a log that could not be replayed: its error, nothing counted."""
    row: dict[str, Any] = {c: None for c in COLUMNS}
    row.update(path=path, profile=profile.name if profile is not None else "sbw", truncated=False)
    row.update({c: 0 for c, (t, _) in COLUMNS.items() if t == "int64" and c != "detection_step"})
    row.update(diagnosis="", not_diagnosed="", error=f"{type(exc).__name__}: {exc}", wall_s=round(wall_s, 4))
    return row


def _schema():
    import pyarrow as pa

    types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_()}
    return pa.schema([(name, types[t]) for name, (t, _) in COLUMNS.items()])


def paths_of(stem: Path) -> tuple[Path, Path]:
    """The Parquet and CSV files of a table given either name."""
    base = stem.with_suffix("") if stem.suffix.lower() in (".parquet", ".csv") else stem
    return base.with_suffix(".parquet"), base.with_suffix(".csv")


def write(rows: list[dict[str, Any]], stem: Path) -> tuple[Path, Path]:
    """The rows, sorted by path, into STEM.parquet and STEM.csv (each written to a
    temporary name and renamed: an interrupted write leaves the last table whole).
    ValueError naming the file when it cannot be written."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = sorted(rows, key=lambda r: r["path"])
    parquet, csv_path = paths_of(stem)
    table = pa.Table.from_pylist(rows, schema=_schema())
    target = parquet
    tmp = parquet.with_name(f".{parquet.name}.tmp")
    try:
        pq.write_table(table, tmp)
        tmp.replace(parquet)
        target = csv_path
        tmp = csv_path.with_name(f".{csv_path.name}.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(COLUMNS))
            w.writeheader()
            w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)
        tmp.replace(csv_path)
    except OSError as exc:  # pyarrow's errors on a file are OSErrors too
        with contextlib.suppress(OSError):  # the temporary may be what could not be made
            tmp.unlink(missing_ok=True)
        raise ValueError(f"cannot write the fleet table {target}: {exc.strerror or exc}") from exc
    return parquet, csv_path


def check_writable(stem: Path) -> None:
    """ValueError unless the table's two files can be written where `stem` says: checked
    before a run, not found out after its hours of replay."""
    for path in paths_of(stem):
        if path.is_dir():
            raise ValueError(f"cannot write the fleet table {path}: it is a directory")
        parent = Path(os.path.realpath(path)).parent
        if not parent.is_dir():
            raise ValueError(f"cannot write the fleet table {path}: no such directory {parent}")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise ValueError(f"cannot write the fleet table {path}: {parent} is not writable")


def read(stem: Path) -> list[dict[str, Any]]:
    """The rows of an existing table (its Parquet file), for --resume; [] if none."""
    import pyarrow.parquet as pq

    parquet, _ = paths_of(stem)
    if not parquet.exists():
        return []
    try:
        table = pq.read_table(parquet)
    except Exception as exc:  # pyarrow raises several kinds on a damaged file
        raise ValueError(f"--resume: cannot read {parquet}: {exc}") from exc
    if table.schema.names != list(COLUMNS):
        raise ValueError(f"--resume: {parquet} is not a fleet table of this version (its columns differ)")
    return table.to_pylist()


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The fleet's figures: logs, frames, diagnoses by kind (of the logs the monitor ran
    on: a log it never took ACTIVE is not diagnosed, not NONE), logs with errors."""
    ok = [r for r in rows if not r["error"]]
    ran = [r for r in ok if not r["not_diagnosed"]]
    return {
        "logs": len(rows),
        "replayed": len(ok),
        "unreadable": len(rows) - len(ok),
        "not_diagnosed": len(ok) - len(ran),
        "frames": sum(r["frames"] for r in rows),
        "bus_hours": round(sum(r["bus_s"] or 0.0 for r in ok) / 3600, 4),
        "diagnoses": dict(sorted(Counter(r["diagnosis"] for r in ran).items())),
        "e2e_errors": sum(r["e2e_errors"] for r in rows),
        "auth_failed": sum(r["auth_failed"] for r in rows),
        "malformed_lines": sum(r["malformed_lines"] for r in rows),
        "truncated": sum(bool(r["truncated"]) for r in rows),
    }
