"""Bad input and misuse, as a user meets them: no data lost, no silent all-clear, a
message instead of a traceback. Real files, real pipes, `python -m sbw_can` processes."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sbw_can.bus.contract import INPUTS, bundled_dbc, load_contract
from sbw_can.bus.logs import candump_line
from sbw_can.sim.thresholds import bundled_settings_path

DURATION_S, ONSET_S = 4.0, 2.5
FORD = Path("/work/shared/reallogs/ford_fusion_2017/car_60km.log")


def sbw(*args, env=None, **kw):
    return subprocess.run(
        [sys.executable, "-m", "sbw_can", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
        env=None if env is None else {**os.environ, **env},
        **kw,
    )


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """An emulator log with a steer-angle fault: DURATION_S of the four input messages."""
    path = tmp_path_factory.mktemp("logs") / "a.log"
    out = sbw("emulate", "--fault", "steer-angle-bias", "--onset", ONSET_S, "--duration", DURATION_S,
              "--seed", 3, "--output", path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    return path


@pytest.fixture(scope="module")
def expected(contract, cal):
    """Frames and steps of `log`, from the DBC's cycle times and the step time."""
    return {
        "frames": round(sum(DURATION_S / contract.cycle_s(n) for n in INPUTS)),
        "steps": round(DURATION_S / cal.T_s_s),
    }


@pytest.fixture(scope="module")
def file_replay(log, tmp_path_factory):
    status = tmp_path_factory.mktemp("status") / "d.log"
    out = sbw("replay", log, "--json", "--output", status)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout), status.read_bytes()


def comparable(s: dict) -> dict:
    return {k: v for k, v in s.items() if k not in ("seconds", "frames_per_s", "plot")}


# -- no data lost -----------------------------------------------------------------------


@pytest.mark.parametrize("option", ["--output", "--plot"])
@pytest.mark.parametrize("how", ["same", "symlink", "hardlink"])
def test_an_output_onto_the_input_is_refused_and_the_log_kept(log, tmp_path, option, how):
    rec = tmp_path / "s.log"
    rec.write_bytes(log.read_bytes())
    target = {"same": rec, "symlink": tmp_path / "l.log", "hardlink": tmp_path / "h.log"}[how]
    if how == "symlink":
        target.symlink_to(rec.name)
    elif how == "hardlink":
        os.link(rec, target)
    out = sbw("replay", rec, option, target)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "is the input" in out.stderr
    assert rec.read_bytes() == log.read_bytes()


def test_output_and_plot_onto_one_file_is_refused(log, tmp_path):
    out = sbw("replay", log, "--output", tmp_path / "x.png", "--plot", tmp_path / "x.png")
    assert out.returncode == 2 and "is an output already" in out.stderr
    assert list(tmp_path.iterdir()) == []


def test_dash_reads_standard_input_through_a_pipe(log, expected, file_replay, tmp_path):
    """`cat a.log | sbw-can replay -`: every frame, the same summary and status frames as
    the file replay; the same for a gzip fed through the pipe."""
    summary, status = file_replay
    assert {k: summary[k] for k in expected} == expected
    for feed in (["cat", str(log)], ["gzip", "-c", str(log)]):
        cat = subprocess.Popen(feed, stdout=subprocess.PIPE)
        piped = subprocess.run(
            [sys.executable, "-m", "sbw_can", "replay", "-", "--json", "--output", str(tmp_path / "p.log")],
            stdin=cat.stdout, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        cat.stdout.close()
        assert cat.wait() == 0 and piped.returncode == 0, piped.stderr
        assert comparable(json.loads(piped.stdout)) == comparable(summary)
        assert (tmp_path / "p.log").read_bytes() == status


def test_a_gzip_whose_first_byte_comes_alone_through_the_pipe(log, file_replay):
    """The gzip magic split over two reads of the pipe: still told a gzip."""
    import gzip
    import time

    data = gzip.compress(log.read_bytes())
    p = subprocess.Popen([sys.executable, "-m", "sbw_can", "replay", "-", "--json"], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    p.stdin.write(data[:1])
    p.stdin.flush()
    time.sleep(2.0)  # the replay is at its first read by now (its start-up takes about 1 s)
    out, err = p.communicate(data[1:], timeout=300)
    assert p.returncode == 0, err
    assert comparable(json.loads(out)) == comparable(file_replay[0])


def test_dev_stdin_reads_every_frame(log, expected):
    with open(log, "rb") as f:
        cat = subprocess.Popen(["cat"], stdin=f, stdout=subprocess.PIPE)
        out = sbw("replay", "/dev/stdin", "--json", stdin=cat.stdout)
        cat.stdout.close()
        cat.wait()
    s = json.loads(out.stdout)
    assert out.returncode == 0 and {k: s[k] for k in expected} == expected and s["malformed_lines"] == 0


def test_dash_onto_its_own_file_is_refused(log, tmp_path):
    rec = tmp_path / "s.log"
    rec.write_bytes(log.read_bytes())
    with open(rec, "rb") as f:
        out = sbw("replay", "-", "--output", rec, stdin=f)
    assert out.returncode == 2 and "is the input" in out.stderr
    assert rec.read_bytes() == log.read_bytes()


OUTPUTS = {
    "replay --output": lambda log, p: ("replay", log, "--output", p),
    "replay --plot": lambda log, p: ("replay", log, "--plot", p),
    "emulate --output": lambda log, p: ("emulate", "--duration", 2, "--output", p),
    "simulate --plot": lambda log, p: ("simulate", "--duration", 2, "--plot", p),
}


@pytest.mark.parametrize("command", OUTPUTS)
@pytest.mark.parametrize("where", ["missing directory", "directory"])
def test_an_output_in_a_missing_directory_or_onto_a_directory(log, tmp_path, command, where):
    target = tmp_path / "nodir" / "x.png" if where == "missing directory" else tmp_path
    out = sbw(*OUTPUTS[command](log, target))
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert ("no such directory" if where == "missing directory" else "is a directory") in out.stderr
    assert list(tmp_path.iterdir()) == []  # nothing written
    assert not tmp_path.with_name(tmp_path.name + ".png").exists()  # nor a PNG beside the directory


def test_a_failed_replay_leaves_no_output(tmp_path):
    bad = tmp_path / "x.log"
    bad.write_bytes(b"\x00\x01binary nonsense\n" * 50)
    out = sbw("replay", bad, "--output", tmp_path / "d.log", "--plot", tmp_path / "r.png")
    assert out.returncode == 2 and "not a candump log" in out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.log"]


@pytest.mark.parametrize("args", [["--json"], []])
def test_a_closed_standard_output_ends_quietly(log, args):
    """`sbw-can replay a.log | head`: the reader has gone before the summary is written."""
    p = subprocess.Popen([sys.executable, "-m", "sbw_can", "replay", str(log), *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait() == 141 and "Traceback" not in err and "BrokenPipe" not in err, err


def test_thresholds_write_refuses_a_small_campaign_and_the_package(tmp_path):
    before = digest(bundled_settings_path())
    small = sbw("thresholds", "--seeds", 1, "--duration", 5, "--write", tmp_path / "c.toml")
    assert small.returncode == 2 and "20 seeds x 60 s" in small.stderr
    package = sbw("thresholds", "--write", bundled_settings_path())
    assert package.returncode == 2 and "inside the installed package" in package.stderr
    assert digest(bundled_settings_path()) == before and list(tmp_path.iterdir()) == []


def test_thresholds_write_makes_a_user_file_the_programs_read(tmp_path):
    """The full campaign (20 seeds x 60 s; the one the shipped thresholds come from) into
    $XDG_CONFIG_HOME/sbw-can/calibration.toml; the package's file untouched; simulate
    runs with the file when SBW_CAN_SETTINGS names it."""
    import tomllib

    before = digest(bundled_settings_path())
    out = sbw("thresholds", "--write", env={"XDG_CONFIG_HOME": str(tmp_path), "SBW_CAN_SETTINGS": ""})
    assert out.returncode == 0, out.stderr
    user = tmp_path / "sbw-can" / "calibration.toml"
    assert f"to {user}" in out.stdout and digest(bundled_settings_path()) == before
    written = tomllib.loads(user.read_text())["thresholds"]["shipped"]
    shipped = tomllib.loads(bundled_settings_path().read_text())["thresholds"]["shipped"]
    for key in ("rho1_deg", "rho2_deg", "gain1", "gain2"):  # the same campaign, the same fit
        assert written[key] == pytest.approx(shipped[key], abs=2e-4)
    # a user file with the rho1 line doubled: simulate reports the doubled threshold
    doubled = user.read_text().replace(
        "rho1_deg = [" + ", ".join(f"{v:.4f}" for v in written["rho1_deg"]),
        "rho1_deg = [" + ", ".join(f"{2 * v:.4f}" for v in written["rho1_deg"]),
    )
    user.write_text(doubled)
    plain = json.loads(sbw("simulate", "--duration", 2, "--json").stdout)
    mine = json.loads(sbw("simulate", "--duration", 2, "--json", env={"SBW_CAN_SETTINGS": str(user)}).stdout)
    assert mine["threshold1"] == pytest.approx(2 * plain["threshold1"], rel=2e-3)
    assert mine["threshold2"] == pytest.approx(plain["threshold2"], rel=1e-9)


# -- no silent all-clear ------------------------------------------------------------------


def test_an_empty_log_is_not_an_all_clear(tmp_path):
    (tmp_path / "e.log").write_bytes(b"")
    out = sbw("replay", tmp_path / "e.log")
    assert out.returncode == 3 and "no monitor step" in out.stderr and "no CAN frame" in out.stderr


def test_a_log_without_the_inputs_says_what_it_held(contract, tmp_path):
    """Frames of a foreign identifier only: exit 3, the missing inputs named with their
    identifiers, and what came instead with its count."""
    n = 1000
    lines = [candump_line(0.01 * k, "can0", 0x3A5, bytes(8)) for k in range(n)]
    lines += [candump_line(0.01 * k + 0.005, "can0", 0x217, bytes(8)) for k in range(n // 2)]
    path = tmp_path / "foreign.log"
    path.write_text("".join(sorted(lines)))
    out = sbw("replay", path, "--json")
    assert out.returncode == 3 and json.loads(out.stdout)["steps"] == 0
    act = contract.message("SBW_Actuator").frame_id
    assert f"SBW_Actuator 0x{act:03X}: 0" in out.stderr and "channel can0" in out.stderr
    assert f"0x3A5 x{n}, 0x217 x{n // 2}" in out.stderr


@pytest.mark.skipif(not FORD.exists(), reason="the shared Ford Fusion recording is not here")
def test_a_real_car_log_is_not_an_all_clear():
    out = sbw("replay", FORD)
    assert out.returncode == 3
    assert "SBW_Actuator 0x0A0: 0" in out.stderr and "18914 frames on channel can0" in out.stderr


def test_an_absent_channel_names_the_channels_seen(log, expected):
    out = sbw("replay", log, "--channel", "can7")
    assert out.returncode == 3 and "channel can7" in out.stderr
    assert f"{expected['frames']} frames on other channels (vcan0 x{expected['frames']})" in out.stderr


def test_a_log_shorter_than_the_warm_up_is_not_an_all_clear(log, tmp_path, cal):
    lines = log.read_text().splitlines(keepends=True)
    short = tmp_path / "short.log"
    short.write_text("".join(line for line in lines if float(line[1 : line.index(")")]) < 0.5))
    out = sbw("replay", short)
    assert out.returncode == 3 and "none ACTIVE" in out.stderr
    assert f"the warm-up alone is {cal.warmup_steps}" in out.stderr


YAW = ["--fault", "yaw-rate-bias", "--duration", 10]
BAD_RUNS = {
    "speed 100": (["--speed", 100], "outside the calibrated 3-40 m/s"),
    "onset beyond the run": ([*YAW, "--onset", 20], "onset < duration"),
    "onset in the warm-up": ([*YAW, "--onset", 0.5], "1 <= onset"),
}


@pytest.mark.parametrize("command", ["simulate", "emulate", "demo"])
@pytest.mark.parametrize("case", BAD_RUNS)
def test_a_run_that_could_only_say_none_is_refused(command, case, tmp_path):
    args, message = BAD_RUNS[case]
    out_file = tmp_path / "x.log"
    extra = ["--output", out_file] if command == "emulate" else []
    out = sbw(command, *args, *extra)
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert not out_file.exists()


@pytest.mark.parametrize("duration", ["0.001", "1"])
def test_a_simulation_shorter_than_the_warm_up_is_refused(duration):
    out = sbw("simulate", "--duration", duration)
    assert out.returncode == 2 and "warm-up" in out.stderr and "Traceback" not in out.stderr


def test_a_dbc_with_two_messages_on_one_frame_id_is_refused(log, tmp_path):
    text = bundled_dbc().read_text()
    act = load_contract().message("SBW_Actuator").frame_id
    anchor = text.index("BO_ ", text.index("BO_ ") + 1)
    dup = tmp_path / "dup.dbc"
    extra = f'BO_ {act} Aux_Status: 8 ESC\n SG_ Flags : 0|8@1+ (1,0) [0|255] "" DIAG_MON\n\n'
    dup.write_text(text[:anchor] + extra + text[anchor:])
    with pytest.raises(ValueError, match=rf"frame ID 0x{act:03X} is defined 2 times") as exc:
        load_contract(dup)
    assert "SBW_Actuator" in str(exc.value) and "Aux_Status" in str(exc.value)
    out = sbw("replay", log, "--dbc", dup)
    assert out.returncode == 2 and "breaks the contract" in out.stderr


# -- messages, not tracebacks -------------------------------------------------------------


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "--variant", "nosuch"],
        ["design", "--variant", "nosuch"],
        ["demo", "--variant", "nosuch"],
        ["thresholds", "--variant", "nosuch"],
        ["replay", "{log}", "--variant", "nosuch"],
    ],
)
def test_an_unknown_variant_lists_the_known_ones(args, log):
    out = sbw(*(str(log) if a == "{log}" else a for a in args))
    assert out.returncode == 2 and "unknown --variant 'nosuch'" in out.stderr
    assert all(v in out.stderr for v in ("shipped", "paper", "fixed-thresholds"))


@pytest.mark.parametrize("args", [["design", "--speed", 100], ["design", "--sweep", "--speeds", 6.5, 100]])
def test_design_outside_the_grid(args):
    out = sbw(*args)
    assert out.returncode == 2 and "outside the calibration grid, 3-40 m/s" in out.stderr


def test_a_simulation_too_long_for_memory_is_refused():
    """simulate holds the run and the core's trace whole (the emulator streams instead:
    tests/test_stream.py)."""
    out = sbw("simulate", "--duration", "1e7")
    assert out.returncode == 2 and "GiB" in out.stderr and "limit is 4 GiB" in out.stderr


def test_a_motor_constant_drop_beyond_the_whole_constant_is_refused():
    out = sbw("simulate", "--fault", "motor-constant-drop", "--magnitude", 2)
    assert out.returncode == 2 and "(0, 1]" in out.stderr
