"""The command line, run as a user runs it."""

import json
import subprocess
import sys

import pytest

KEYS = {
    "fault",
    "magnitude",
    "onset_s",
    "diagnosis",
    "detection_time_s",
    "detection_delay_s",
    "false_alarm",
    "threshold1",
    "threshold2",
    "peak_rho1_before",
    "peak_rho2_before",
    "peak_rho1_after",
    "peak_rho2_after",
}


def sbw(*args):
    return subprocess.run(
        [sys.executable, "-m", "sbw_can", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize(
    ("fault", "diagnosis", "deadline_s"),
    [
        ("steer-angle-bias", "STEER_ANGLE_SENSOR", 0.020),
        ("yaw-rate-bias", "YAW_RATE_SENSOR", 0.050),
        ("none", "NONE", None),
    ],
)
def test_simulate_json_meets_targets(fault, diagnosis, deadline_s):
    out = sbw("simulate", "--fault", fault, "--json")
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert KEYS <= s.keys()
    assert s["diagnosis"] == diagnosis and s["false_alarm"] is False
    if deadline_s is None:
        assert s["detection_time_s"] is None
    else:
        assert 0.0 <= s["detection_delay_s"] <= deadline_s
        assert (
            s["onset_s"] == 5.0 and s["magnitude"] == {"steer-angle-bias": 1.0, "yaw-rate-bias": 2.8}[fault]
        )


def test_simulate_plot_writes_png(tmp_path):
    png = tmp_path / "r.png"
    out = sbw("simulate", "--fault", "yaw-rate-bias", "--duration", "7", "--plot", str(png))
    assert out.returncode == 0, out.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "bad", [["--speed", "-1"], ["--fault", "gremlins"], ["--duration", "nan"], ["--maneuver", "drift"]]
)
def test_bad_arguments_exit_2_with_message(bad):
    out = sbw("simulate", *bad)
    assert out.returncode == 2
    assert "error" in out.stderr


def test_design_prints_stable_eigenvalues():
    out = sbw("design", "--speed", "6.5")
    assert out.returncode == 0, out.stderr
    assert "open-loop eigenvalues" in out.stdout and "observer 2" in out.stdout
