"""The fault the fleet's resilience target names: a Dask worker process killed (SIGKILL)
at a random row in each block of `every` rows. Used by tests/test_fleet.py and
scripts/bench_fleet.py as an `on_row` callback of sbw_can.fleet.run.run."""

from __future__ import annotations

import random
from typing import Any


def worker_processes() -> list[Any]:
    """This process's local Dask worker processes (the LocalCluster's nannies spawn them)."""
    import psutil

    return [c for c in psutil.Process().children() if "spawn_main" in " ".join(c.cmdline())]


class WorkerKiller:
    """on_row(row): at a random row of each block of `every`, one live worker killed."""

    def __init__(self, every: int = 50, seed: int = 0) -> None:
        self.rng = random.Random(seed)
        self.every = every
        self.rows = 0
        self.killed: list[int] = []  # the pids, in order
        self._at = self.rng.randrange(1, every + 1)

    def __call__(self, row: Any) -> None:
        self.rows += 1
        if self.rows != self._at:
            return
        live = worker_processes()
        if live:
            victim = self.rng.choice(live)
            victim.kill()
            self.killed.append(victim.pid)
        block_end = -(-self.rows // self.every) * self.every
        self._at = block_end + self.rng.randrange(1, self.every + 1)
