"""The command line, run as a user runs it."""

import argparse
import json
import subprocess
import sys

import pytest

import sbw_can
from sbw_can.cli import COMMANDS, build_parser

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


def test_a_calibration_margin_below_1_is_refused(tmp_path):
    """A margin under 1 would set every threshold below the logs' own worst sample."""
    out = sbw("calibrate", "--output", str(tmp_path / "c.toml"), "--margin", "0.9", "x.log")
    assert out.returncode == 2
    assert "margin 0.9 below 1" in out.stderr


def test_design_prints_stable_eigenvalues():
    out = sbw("design", "--speed", "6.5")
    assert out.returncode == 0, out.stderr
    assert "open-loop eigenvalues" in out.stdout and "observer 2" in out.stdout


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (action,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def _dests(p: argparse.ArgumentParser) -> set[str]:
    return {a.dest for a in p._actions}


def test_version():
    out = sbw("--version")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"sbw-can {sbw_can.__version__}"


def test_help_lists_every_command():
    out = sbw("--help")
    assert out.returncode == 0, out.stderr
    for command in COMMANDS:
        assert command in out.stdout


@pytest.mark.parametrize("command", COMMANDS)
def test_command_help_exits_0(command):
    out = sbw(command, "--help")
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f"usage: sbw-can {command}")


def test_every_option_has_help():
    parsers = subparsers(build_parser())
    assert set(parsers) == set(COMMANDS)
    missing = [
        f"{name} {'/'.join(a.option_strings) or a.dest}"
        for name, p in parsers.items()
        for a in p._actions
        if not a.help or a.help == argparse.SUPPRESS
    ]
    assert not missing


def test_only_the_command_run_gets_the_bus_options():
    assert {name for name, p in subparsers(build_parser()).items() if "interface" in _dests(p)} == {
        "emulate",
        "monitor",
        "supervise",
    }
    for command in ("emulate", "monitor", "supervise", "replay"):
        with_bus = {name for name, p in subparsers(build_parser(command)).items() if "interface" in _dests(p)}
        assert with_bus == ({command} & {"emulate", "monitor", "supervise"})


def test_replay_parser_imports_nothing_heavy():
    code = (
        "import sys\n"
        "from sbw_can.cli import build_parser\n"
        "build_parser('replay').parse_args(['replay', 'x.log', '--json'])\n"
        "heavy = ('can', 'cantools', 'numba', 'llvmlite', 'scipy', 'matplotlib', 'firmware_model')\n"
        "print(' '.join(m for m in heavy if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == []


def _help_text(*args):
    out = sbw(*args, "--help")
    assert out.returncode == 0, out.stderr
    return " ".join(out.stdout.split())


def test_replay_help_states_the_exit_codes_and_stdin():
    text = _help_text("replay")
    for code in ("0 the log was read through", "2 the log cannot be read", "3 the log was read but", "141"):
        assert code in text
    assert "- for standard input" in text


def test_thresholds_help_says_where_it_writes_and_the_minimum():
    text = _help_text("thresholds")
    assert "SBW_CAN_SETTINGS" in text and "$XDG_CONFIG_HOME/sbw-can/calibration.toml" in text
    assert "20 seeds x 60 s" in text and "never written" in text


def test_the_write_minimum_is_the_shipped_campaign():
    from sbw_can.cli import thresholds as cli_thresholds
    from sbw_can.sim import thresholds
    from sbw_can.sim.campaign import CAL_SEEDS

    assert cli_thresholds.MIN_SEEDS == thresholds.MIN_WRITE_SEEDS == len(CAL_SEEDS)
    assert cli_thresholds.MIN_DURATION_S == thresholds.MIN_WRITE_DURATION_S == 60.0
