"""Fleet runs (sbw_can.fleet): many logs, one a task, serially and on a real Dask
LocalCluster; the table identical either way and to each log replayed alone, in path
order, a log that cannot be read a row with its error, no row lost when a worker dies."""

from __future__ import annotations

import gzip
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sbw_can.bus.contract import load_layout
from sbw_can.diag.replay import replay, summary
from sbw_can.fleet import table
from sbw_can.fleet.inputs import expand
from sbw_can.fleet.run import RunInterruptedError, run
from sbw_can.fleet.task import ReplaySettings
from sbw_can.sim.emulator import write_log
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements

pytest.importorskip("dask.distributed")
FAULTS = ("yaw-rate-bias", "steer-angle-bias", "none", "current-sensor-bias")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Eight emulated logs in two directories (faults, seeds, a .gz), a log that is not
    one, and a .gz cut in the middle."""
    d = tmp_path_factory.mktemp("fleet")
    (d / "a").mkdir()
    (d / "b").mkdir()
    layout = load_layout()
    for k in range(8):
        sc = Scenario(
            fault=FAULTS[k % 4], onset_s=2.0, duration_s=4.0, seed=50 + k, speed_m_s=(6.5, 15.0)[k % 2]
        )
        path = d / ("a" if k < 4 else "b") / f"run{k}.log"
        write_log(measurements(sc, 0.005), layout, 0.005, path)
    whole = (d / "b" / "run7.log").read_bytes()
    with gzip.open(d / "b" / "run7.log.gz", "wb") as f:
        f.write(whole)
    (d / "b" / "run7.log").unlink()
    (d / "a" / "notes.log").write_text("not a log\n")
    cut = gzip.compress(whole)
    (d / "b" / "cut.log.gz").write_bytes(cut[: len(cut) // 2])
    return d


def _diagnostic(rows):
    return [{c: r[c] for c in table.DIAGNOSTIC} for r in rows]


def test_inputs_expand_directories_globs_and_files(logs):
    every = expand([str(logs)])
    names = ["notes.log", "run0.log", "run1.log", "run2.log", "run3.log"]  # a/, then b/
    names += ["cut.log.gz", "run4.log", "run5.log", "run6.log", "run7.log.gz"]
    assert [p.name for p in every] == names
    assert expand([str(logs / "a" / "run*.log"), str(logs / "a" / "run0.log")]) == every[1:5]
    with pytest.raises(ValueError, match=re.escape("no log in 'nothing-here', '/no/such/*.log'")):
        expand(["nothing-here", str(logs / "a"), "/no/such/*.log"])


def test_serial_and_cluster_tables_are_identical_and_each_log_as_alone(logs, cal):
    paths = expand([str(logs)])
    settings = ReplaySettings()
    serial = run(paths, settings, workers=0)
    threads = run(paths, settings, workers=2)
    processes = run(paths, settings, workers=2, processes=True)
    assert [r["path"] for r in serial] == [str(p) for p in paths]  # path order, whatever finished first
    assert _diagnostic(serial) == _diagnostic(threads) == _diagnostic(processes)
    by = {Path(r["path"]).name: r for r in serial}
    assert by["notes.log"]["error"].startswith("LogError: ") and by["notes.log"]["frames"] == 0
    assert by["cut.log.gz"]["truncated"] and not by["cut.log.gz"]["error"]
    for p in paths[1:5] + paths[6:]:  # each log replayed alone gives its row
        engine, report, _ = replay(p, cal, load_layout())
        s, row = summary(engine, report), by[p.name]
        assert (row["frames"], row["steps"], row["diagnosis"], row["detection_time_s"]) == (
            s["frames"], s["steps"], s["diagnosis"], s["detection_time_s"],
        )  # fmt: skip
    named = {Path(r["path"]).name: r["diagnosis"] for r in serial}
    assert named["run0.log"] == "YAW_RATE_SENSOR" and named["run1.log"] == "STEER_ANGLE_SENSOR"
    assert named["run2.log"] == "NONE" and named["run6.log"] == "NONE"


def test_a_worker_killed_mid_run_loses_no_row(logs):
    """20 tasks on a local cluster of 2 worker processes, one killed (SIGKILL) when the
    third row comes: Dask runs its tasks on the other and the one restarted; every path
    comes back exactly once, with the serial run's row."""
    from tests.fleet_support import worker_processes

    paths = sorted(expand([str(logs)]) * 2)  # each log twice: 20 tasks
    killed = []

    def kill_a_worker(row, seen=[]):  # noqa: B006 (the count across calls)
        seen.append(row)
        if len(seen) == 3:
            workers = worker_processes()
            workers[0].kill()
            killed.append(workers[0].pid)

    rows = run(paths, ReplaySettings(), workers=2, processes=True, on_row=kill_a_worker)
    assert killed and len(rows) == 20 and [r["path"] for r in rows] == [str(p) for p in paths]
    serial = {r["path"]: r for r in run(sorted(set(paths)), ReplaySettings(), workers=0)}
    assert _diagnostic(rows) == _diagnostic([serial[r["path"]] for r in rows])


def test_a_worker_killed_at_random_once_per_50_tasks_loses_no_row(logs):
    """150 tasks, a worker killed at a random row of each 50 (3 kills, seeded): every
    task's row comes back once, none an error, each the serial run's."""
    from tests.fleet_support import WorkerKiller

    paths = sorted(expand([str(logs)]) * 15)
    killer = WorkerKiller(every=50, seed=16)
    rows = run(paths, ReplaySettings(), workers=2, processes=True, on_row=killer)
    assert len(killer.killed) == 3 and len(set(killer.killed)) == 3
    assert [r["path"] for r in rows] == [str(p) for p in paths]
    assert not [r for r in rows if r["error"].startswith("KilledWorker")]
    serial = {r["path"]: r for r in run(sorted(set(paths)), ReplaySettings(), workers=0)}
    assert _diagnostic(rows) == _diagnostic([serial[r["path"]] for r in rows])


def test_ctrl_c_keeps_the_rows_done(logs):
    paths = expand([str(logs)])

    def stop_after_two(row, seen=[]):  # noqa: B006 (the count across calls)
        seen.append(row)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(RunInterruptedError) as got:
        run(paths, ReplaySettings(), workers=0, on_row=stop_after_two)
    assert [r["path"] for r in got.value.rows] == [str(p) for p in paths[:2]]


def test_the_command_writes_parquet_and_csv_and_resumes(logs, tmp_path):
    import pyarrow.parquet as pq

    out = tmp_path / "fleet.parquet"
    sbw = [sys.executable, "-m", "sbw_can", "replay"]
    first = subprocess.run([*sbw, str(logs / "a"), "--workers", "0", "--output", str(out), "--json"],
                           capture_output=True, text=True)  # fmt: skip
    assert first.returncode == 0, first.stderr
    assert json.loads(first.stdout)["summary"]["logs"] == 5
    again = subprocess.run([*sbw, str(logs), "--workers", "2", "--output", str(out), "--resume", "--json"],
                           capture_output=True, text=True)  # fmt: skip
    assert again.returncode == 0, again.stderr
    s = json.loads(again.stdout)["summary"]
    assert (s["logs"], s["skipped_as_done"], s["unreadable"]) == (10, 5, 1)
    rows = pq.read_table(out).to_pylist()
    assert [r["path"] for r in rows] == [str(p) for p in expand([str(logs)])]
    assert _diagnostic(rows) == _diagnostic(run(expand([str(logs)]), ReplaySettings(), workers=0))
    csv_lines = (tmp_path / "fleet.csv").read_text().splitlines()
    assert csv_lines[0].split(",") == list(table.COLUMNS) and len(csv_lines) == 11
    bad = subprocess.run(
        [*sbw, str(logs), "--output", str(tmp_path / "x.log")], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "FLEET.parquet" in bad.stderr
    (tmp_path / "d.csv").mkdir()
    for where, why in (("nodir/f.parquet", "no such directory"), ("d.parquet", "d.csv: it is a directory")):
        bad = subprocess.run([*sbw, str(logs), "--workers", "0", "--output", str(tmp_path / where)],
                             capture_output=True, text=True)  # fmt: skip
        assert bad.returncode == 2 and why in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
        assert "logs:" not in bad.stdout  # refused before any log was replayed
    for shape in (["--processes", "--workers", "0"], ["--processes", "--scheduler", "tcp://127.0.0.1:1"]):
        bad = subprocess.run([*sbw, str(logs), *shape], capture_output=True, text=True)
        assert bad.returncode == 2 and "--processes shapes a local cluster" in bad.stderr, bad.stderr


def test_ctrl_c_on_threads_keeps_the_rows_done_and_starts_no_more(logs):
    """Ctrl-C (here: raised where the second result is taken, in the calling thread) on
    the threaded scheduler: the two rows done come back; at most the logs then under way
    (one a thread) were started beyond them."""
    from sbw_can.fleet.run import LocalThreads, map_logs
    from sbw_can.fleet.task import replay_row

    paths = [str(p) for p in expand([str(logs)])] * 3  # 30 tasks
    started = []

    def replay_noted(path, settings):
        started.append(path)
        return replay_row(path, settings)

    def stop_after_two(i, row, seen=[]):  # noqa: B006 (the count across calls)
        seen.append(row)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(RunInterruptedError) as got:
        map_logs(LocalThreads(2), replay_noted, paths, ReplaySettings(), take=stop_after_two)
    assert len(got.value.rows) == 2 and all(r["path"] in paths for r in got.value.rows)
    assert len(started) <= 2 + 2


def test_an_existing_cluster_by_its_address(logs):
    """`--scheduler tcp://...`: a cluster listening on TCP in this process, the command in
    another; its table is the serial one."""
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                      host="127.0.0.1", dashboard_address=None) as cluster:  # fmt: skip
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        done = subprocess.run(
            [sys.executable, "-m", "sbw_can", "replay", str(logs), "--scheduler", cluster.scheduler_address,
             "--json"], capture_output=True, text=True, timeout=300,
        )  # fmt: skip
    assert done.returncode == 0, done.stderr
    rows = json.loads(done.stdout)["rows"]
    assert _diagnostic(rows) == _diagnostic(run(expand([str(logs)]), ReplaySettings(), workers=0))
    refused = subprocess.run([sys.executable, "-m", "sbw_can", "replay", str(logs), "--scheduler",
                              "tcp://127.0.0.1:1"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert refused.returncode == 2 and "--scheduler tcp://127.0.0.1:1" in refused.stderr


def test_without_the_extra_a_clear_message(logs, monkeypatch):
    from sbw_can.fleet.run import dask_client, session

    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # as if the extra were not installed
    with pytest.raises(ValueError, match=r"pip install 'sbw-can\[fleet\]'"):
        dask_client(2, None)
    monkeypatch.setitem(sys.modules, "dask.threaded", None)
    with pytest.raises(ValueError, match=r"pip install 'sbw-can\[fleet\]'"), session(2, None):
        pass


def test_a_log_the_monitor_never_watched_is_not_diagnosed_not_none(tmp_path):
    """Four logs: a drive the monitor watches; an empty file (no step); the drive's yaw-rate
    frames alone (no actuator frame: INPUT_INVALID throughout); a drive at 2 m/s, under
    the calibration's 3 m/s (steps, none ACTIVE). The last three are rows with `sbw-can
    replay LOG`'s reason (its exit 3), an empty diagnosis and no place among the
    diagnoses; evaluate injects no fault into them and counts them apart from the clean
    hours."""
    layout = load_layout()
    d = tmp_path / "logs"
    d.mkdir()
    write_log(measurements(Scenario(duration_s=3.0, seed=8), 0.005), layout, 0.005, d / "a_watched.log")
    write_log(measurements(Scenario(duration_s=3.0, seed=9, speed_m_s=2.0), 0.005), layout, 0.005,
              d / "d_slow.log")  # fmt: skip
    (d / "b_empty.log").write_text("")
    yaw = f" {layout.frame_id('ESC_Yaw'):03X}#"
    lines = (d / "a_watched.log").read_text().splitlines()
    (d / "c_yaw_only.log").write_text("\n".join(x for x in lines if yaw in x) + "\n")
    rows = run(expand([str(d)]), ReplaySettings(), workers=2)
    by = {Path(r["path"]).stem: r for r in rows}
    assert by["a_watched"]["not_diagnosed"] == "" and by["a_watched"]["diagnosis"] == "NONE"
    assert by["b_empty"]["not_diagnosed"].endswith("the log holds no CAN frame")
    assert by["b_empty"]["not_diagnosed"].startswith("no monitor step, as the steps follow SBW_Actuator")
    yaw_only = by["c_yaw_only"]["not_diagnosed"]
    assert "none ACTIVE; its states: INPUT_INVALID (SBW_Actuator NO_NEW_DATA" in yaw_only
    assert by["d_slow"]["not_diagnosed"].startswith("the monitor took 600 steps but none ACTIVE")
    assert "SUSPENDED (speed outside the calibrated 3-40 m/s" in by["d_slow"]["not_diagnosed"]
    for name in ("b_empty", "c_yaw_only", "d_slow"):
        r = by[name]
        assert r["diagnosis"] == "" and r["error"] == ""
        alone = subprocess.run([sys.executable, "-m", "sbw_can", "replay", r["path"]], capture_output=True,
                               text=True)  # fmt: skip
        assert alone.returncode == 3
        said = alone.stderr.splitlines()[0].rstrip(".")
        assert said == f"sbw-can replay: {Path(r['path']).name}: no diagnosis: {r['not_diagnosed']}"
    s = table.summary(rows)
    assert (s["replayed"], s["not_diagnosed"], s["diagnoses"]) == (4, 3, {"NONE": 1})
    ev = tmp_path / "ev"
    done = subprocess.run([sys.executable, "-m", "sbw_can", "evaluate", str(d), "--output", str(ev), "--json",
                           "--workers", "0"], capture_output=True, text=True)  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["fault_free"]["logs"] == 1 and out["fault_free"]["not_diagnosed"] == 3
    assert all(f["runs"] == 1 for f in out["faults"].values())  # the watched log's only
