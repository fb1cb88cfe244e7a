"""Fleet tests' parts: fault-free logs in two folders (tests/test_fleet_calibrate.py,
tests/test_fleet_tools.py), and the fault the fleet's resilience target names: a Dask
worker process killed (SIGKILL) at a random row in each block of `every` rows (an
`on_row` callback of sbw_can.fleet.run.run, in tests/test_fleet.py and
scripts/bench_fleet.py)."""

from __future__ import annotations

import gzip
import random
from pathlib import Path
from typing import Any


def fault_free_logs(d: Path, n: int, duration_s: float, speeds_m_s: tuple, seed: int, stem: str) -> Path:
    """n emulated fault-free logs, the speeds and the fault-free manoeuvres in turn, seeds
    from `seed`: the first half in d/a, the rest in d/b, the last one gzipped."""
    from sbw_can.bus.contract import load_layout
    from sbw_can.sim.emulator import run_pieces, write_log
    from sbw_can.sim.scenario import NO_FAULT_SET, Scenario

    for k in range(n):
        sc = Scenario(
            duration_s=duration_s, speed_m_s=speeds_m_s[k % len(speeds_m_s)], maneuver=NO_FAULT_SET[k % 4],
            seed=seed + k,
        )  # fmt: skip
        sub = d / ("a" if k < n // 2 else "b")
        sub.mkdir(exist_ok=True)
        write_log(run_pieces(sc, 0.005), load_layout(None), 0.005, sub / f"{stem}{k}.log")
    plain = d / "b" / f"{stem}{n - 1}.log"
    plain.with_suffix(".log.gz").write_bytes(gzip.compress(plain.read_bytes()))
    plain.unlink()
    return d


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
