"""A fleet's rows: serially in this process (`workers=0`), on a local Dask cluster
(`workers=N` processes, one thread each: the engine holds the GIL), or on an existing
cluster (`scheduler="tcp://HOST:PORT"`, whose workers have sbw-can and the profile).

One log is one task; its row comes back, nothing else. Dask reschedules the tasks of a
worker that dies on another; a task that kills its workers over and over
(`KilledWorker`), or raises, is a row with its error. Ctrl-C cancels what is left and
raises RunInterruptedError with the rows done. Rows come back in path order.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from sbw_can.fleet.table import row_of_error
from sbw_can.fleet.task import ReplaySettings, replay_row, setup

FLEET_EXTRA = "pip install 'sbw-can[fleet]'"
RETRIES = 2  # a task's exceptions retried on another worker before it is an error row


class RunInterruptedError(Exception):
    """Ctrl-C during a run: the rows done so far."""

    def __init__(self, rows: list[dict[str, Any]]) -> None:
        super().__init__(f"interrupted after {len(rows)} logs")
        self.rows = rows


def dask_client(workers: int | None, scheduler: str | None):
    """(client, cluster or None): a local cluster of `workers` processes (default: the
    machine's cores), or a client of the cluster at `scheduler`. ValueError without Dask."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ValueError(f"many logs at once run on Dask, which is not installed: {FLEET_EXTRA}") from None
    if scheduler is not None:
        try:
            return Client(scheduler, timeout="10s"), None
        except OSError as exc:
            raise ValueError(f"--scheduler {scheduler}: {exc}") from exc
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=logging.ERROR
    )
    return Client(cluster), cluster


def run(
    paths: Iterable[Path],
    settings: ReplaySettings,
    workers: int | None = None,
    scheduler: str | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    progress: bool = False,
    client: Any = None,
) -> list[dict[str, Any]]:
    """The rows of `paths` (sorted by path). `on_row` gets each as it comes (in completion
    order); `client`: a Dask client of the caller's to run on (it stays open). Raises
    RunInterruptedError on Ctrl-C, ValueError for settings no log can run with."""
    todo = [str(p) for p in paths]
    setup(settings)  # here first: bad settings are one clear error, not a row per log
    rows: list[dict[str, Any]] = []
    bar = _bar(len(todo), progress)

    def take(row: dict[str, Any]) -> None:
        rows.append(row)
        bar.update(1)
        bar.set_postfix(frames=f"{sum(r['frames'] for r in rows) / 1e6:.1f}M", refresh=False)
        if on_row is not None:
            on_row(row)

    try:
        if workers == 0 and client is None:
            for path in todo:
                take(replay_row(path, settings))
        elif client is not None:
            _on_cluster(todo, settings, client, take)
        else:
            client, cluster = dask_client(workers, scheduler)
            try:
                _on_cluster(todo, settings, client, take)
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
    except KeyboardInterrupt:
        raise RunInterruptedError(sorted(rows, key=lambda r: r["path"])) from None
    finally:
        bar.close()
    return sorted(rows, key=lambda r: r["path"])


def _on_cluster(todo: list[str], settings: ReplaySettings, client: Any, take) -> None:
    from dask.distributed import as_completed

    futures = []
    try:
        futures = client.map(replay_row, todo, settings=settings, pure=False, retries=RETRIES)
        path_of = {f.key: p for f, p in zip(futures, todo, strict=True)}
        for fut in as_completed(futures):
            try:
                row = fut.result()  # a row lost with its worker is made again: this waits for it
            except Exception as exc:  # raised on every try, or killed its workers (KilledWorker)
                row = row_of_error(path_of[fut.key], setup(settings).profile, exc, 0.0)
            take(row)
            fut.release()
    finally:
        client.cancel(futures)  # what is left after Ctrl-C


def _bar(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="log", disable=not enabled, file=sys.stderr, dynamic_ncols=True)
