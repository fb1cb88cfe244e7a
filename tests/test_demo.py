"""The main job: emulator, monitor and supervisor on one virtual bus."""

import json
import subprocess
import sys

import pytest

from sbw_can.demo import run_demo
from sbw_can.sim.scenario import Scenario


@pytest.mark.parametrize(
    ("fault", "mode"),
    [
        ("yaw-rate-bias", "REDUNDANT_YAW_RATE_SENSOR"),
        ("steer-angle-bias", "REDUNDANT_STEER_ANGLE_SENSOR"),
        ("none", "NORMAL"),
    ],
)
def test_demo_reaches_the_matching_mode_within_50ms(cal, layout, fault, mode):
    res = run_demo(Scenario(fault=fault, onset_s=1.6, duration_s=2.0), cal, layout, echo=False)
    s = res.summary()
    assert s["final_mode"] == mode and res.ok
    assert s["e2e_errors"] == 0
    assert s["frames"] > 2.0 / 0.005 * 2.25  # emulator frames, plus status and mode frames
    if fault == "none":
        assert s["switch_delay_s"] is None and s["diagnosis"] == "NONE"
    else:
        assert 0.0 <= s["detection_delay_s"] <= s["switch_delay_s"] <= 0.050


def test_demo_cli_json_and_exit_code():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "sbw_can",
            "demo",
            "--fault",
            "yaw-rate-bias",
            "--onset",
            "1.6",
            "--duration",
            "2.0",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert {
        "final_mode",
        "diagnosis",
        "detection_delay_s",
        "switch_delay_s",
        "frames",
        "e2e_errors",
    } <= s.keys()
    assert s["final_mode"] == "REDUNDANT_YAW_RATE_SENSOR"
