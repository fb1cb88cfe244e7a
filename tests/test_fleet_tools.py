"""`sbw-can inject` and `sbw-can evaluate` over many logs, on a real Dask LocalCluster:
each log's faulty copy is the bytes `sbw-can inject LOG` writes alone; the evaluation's
rows are the same serially and on the cluster, and on fault-free emulated logs with the
paper's fault sizes it names every steer-angle and yaw-rate bias within the residuals'
transient, never the wrong component, and raises no false alarm."""

from __future__ import annotations

import csv
import gzip
import json
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from sbw_can.fleet.evaluate import EXPECTED, verdict
from tests.fleet_support import fault_free_logs

pytest.importorskip("dask.distributed")
# H(s) = s^2/(s^2+20s+100): a double pole at 10 rad/s; the paper's filtered residuals
# return to zero "within roughly five time constants" (0.5 s) of a sudden fault, so a
# diagnosis must come within that transient or not at all.
TRANSIENT_S = 5 / 10.0


def sbw(*args):
    return subprocess.run([sys.executable, "-m", "sbw_can", *map(str, args)], capture_output=True, text=True)


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    """Six fault-free 12 s logs (speeds 6.5 to 25 m/s, the fault-free manoeuvres, distinct
    seeds) in two directories, one gzipped, and a file that is not a log."""
    d = fault_free_logs(tmp_path_factory.mktemp("drives"), 6, 12.0, (6.5, 15.0, 25.0), 700, "drive")
    (d / "a" / "notes.log").write_text("this is not a candump log\n")
    return d


def test_each_copy_is_what_inject_writes_for_that_log_alone(drives, tmp_path):
    out = tmp_path / "faulty"
    r = sbw("inject", drives, "--fault", "yaw-rate-bias", "--magnitude", "2.8", "--onset", "6",
            "--output", out, "--workers", "2", "--json")  # fmt: skip
    assert r.returncode == 3, r.stderr  # notes.log got no fault: said, and the exit says it
    assert "notes.log: nothing injected" in r.stderr
    report = json.loads(r.stdout)
    assert (report["logs"], report["injected"]) == (7, 6)
    for row in report["rows"]:
        rel = row["path"][len(str(drives)) + 1 :]
        if rel.endswith("notes.log"):
            assert row["output"] == "" and row["frames_changed"] == 0 and row["lines_not_frames"] == 1
            assert not (out / rel).exists()  # no copy to pass for a faulty log
            continue
        alone = tmp_path / "alone.log"
        one = sbw("inject", row["path"], "--fault", "yaw-rate-bias", "--magnitude", "2.8", "--onset", "6",
                  "--output", alone)  # fmt: skip
        assert one.returncode == 0, one.stderr
        copy = (out / rel).read_bytes()
        if rel.endswith(".gz"):  # gzipped as the log was, with a fixed header: the same bytes each run
            copy = gzip.decompress(copy)
            assert (out / rel).read_bytes()[4:8] == b"\0\0\0\0"  # mtime 0
        assert copy == alone.read_bytes(), rel
        assert row["frames_changed"] > 0 and row["output"] == str(out / rel)
    assert not list(out.rglob(".*.tmp"))


def test_many_logs_refuse_an_output_among_the_logs(drives):
    r = sbw("inject", drives, "--fault", "yaw-rate-bias", "--magnitude", "1", "--onset", "1",
            "--output", drives / "a" / "out")  # fmt: skip
    assert r.returncode == 2 and "in the logs' folder" in r.stderr


@pytest.fixture(scope="module")
def evaluated(drives, tmp_path_factory):
    """The paper's faults into each drive at 6 s, serially and on a cluster of two."""
    out = {}
    for workers in (0, 2):
        d = tmp_path_factory.mktemp(f"eval{workers}")
        r = sbw("evaluate", drives, "--onset", "6", "--output", d, "--workers", workers, "--json")
        assert r.returncode == 0, r.stderr
        out[workers] = (json.loads(r.stdout), d)
    return out


def test_evaluation_is_the_same_serially_and_on_the_cluster(evaluated):
    (s0, d0), (s2, d2) = evaluated[0], evaluated[2]
    assert s0 == s2
    rows0, rows2 = (json.loads((d / "report.json").read_text())["rows"] for d in (d0, d2))
    assert rows0 == rows2  # every field: verdicts, detection times to the step, paths in order
    assert [r["path"] for r in rows0] == sorted(r["path"] for r in rows0)
    with open(d2 / "runs.csv") as f:
        assert len(list(csv.DictReader(f))) == len(rows2) == pq.read_table(d2 / "runs.parquet").num_rows


def test_the_paper_faults_are_named_within_the_transient_and_nothing_else(evaluated):
    summary, d = evaluated[2]
    rows = json.loads((d / "report.json").read_text())["rows"]
    assert summary["unreadable"] == 1  # notes.log: one row with its error, not a failed run
    assert [r["path"].endswith("notes.log") for r in rows if r["verdict"] == "error"] == [True]
    ff = summary["fault_free"]
    assert (ff["logs"], ff["false_alarms"]) == (6, 0)
    assert ff["bus_hours"] == pytest.approx(6 * 12.0 / 3600, rel=0.02)
    assert summary["wrong_component"] == 0
    for fault in ("steer-angle-bias", "yaw-rate-bias"):  # the paper's figures 4 and 5
        runs = [r for r in rows if r["fault"] == fault]
        assert len(runs) == 6 and {r["verdict"] for r in runs} == {"named"}, fault
        assert {r["diagnosis"] for r in runs} == {EXPECTED[fault]}
        assert all(0 <= r["delay_s"] <= TRANSIENT_S for r in runs), [r["delay_s"] for r in runs]
        assert all(r["onset_s"] == 6.0 for r in runs)
    # A 5 A current bias is isolated in about half the simulated campaign's runs
    # (docs/evaluation.md): here too named, unisolated or missed, never another component.
    runs = [r for r in rows if r["fault"] == "current-sensor-bias"]
    assert len(runs) == 6 and {r["verdict"] for r in runs} <= {"named", "unisolated", "missed"}
    assert any(r["verdict"] == "named" for r in runs)
    assert {r["diagnosis"] for r in runs} <= {EXPECTED["current-sensor-bias"], "FAULT_UNISOLATED", "NONE"}


def test_a_fault_the_log_cannot_take_is_an_error_not_a_miss(drives, tmp_path):
    """An onset after the log's end changes no frame: replaying the log as recorded again
    would count a miss the monitor never had."""
    done = sbw("evaluate", drives / "b", "--onset", "100", "--output", tmp_path, "--workers", "0", "--json")
    assert done.returncode == 0, done.stderr
    rows = json.loads((tmp_path / "report.json").read_text())["rows"]
    faulty = [r for r in rows if r["fault"] != "none"]
    assert len(faulty) == 9 and {r["verdict"] for r in faulty} == {"error"}
    assert all("frame after 100 s" in r["error"] and r["diagnosis"] == "" for r in faulty)
    assert all(g["missed"] == 0 and g["error"] == 3 for g in json.loads(done.stdout)["faults"].values())


@pytest.mark.parametrize(
    ("fault", "diagnosis", "detection_s", "onset_s", "expected"),
    [
        ("none", "NONE", None, None, "clean"),
        ("none", "YAW_RATE_SENSOR", 3.0, None, "false_alarm"),
        ("yaw-rate-bias", "NONE", None, 5.0, "missed"),
        ("yaw-rate-bias", "YAW_RATE_SENSOR", 4.9, 5.0, "early"),  # before the fault was there
        ("yaw-rate-bias", "YAW_RATE_SENSOR", 5.1, 5.0, "named"),
        ("yaw-rate-drift", "YAW_RATE_SENSOR", 5.1, 5.0, "named"),
        ("yaw-rate-bias", "FAULT_UNISOLATED", 5.1, 5.0, "unisolated"),
        ("yaw-rate-bias", "STEER_ANGLE_SENSOR", 5.1, 5.0, "wrong_component"),
        ("current-sensor-bias", "MOTOR_OR_CURRENT_SENSOR", 5.0, 5.0, "named"),
    ],
)
def test_verdicts(fault, diagnosis, detection_s, onset_s, expected):
    assert verdict(fault, diagnosis, detection_s, onset_s) == expected
