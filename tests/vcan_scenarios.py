"""Scenarios of the SocketCAN tests, shared with the cache warm-up that .ci/run does on
the host before booting the VM (so the emulator starts from cached measurements)."""

from pathlib import Path

# The guest runs ~20x slower than the host and stalls now and then for tens of ms: its
# monitor's steps go STALE for that long, which the 100 ms coverage budget (tested on the
# host, tests/test_coverage.py) would read as blindness. Here the supervisor's silence
# rule is what is measured, so the budget is wider.
GUEST_SUPERVISOR = ["--startup-grace", "600", "--coverage-budget", "0.5"]
SESSION = {"fault": "yaw-rate-bias", "onset": 8.0, "duration": 36.0, "seed": 11, "stop_monitor_at_s": 33.0}
CANPLAYER = {"fault": "yaw-rate-bias", "onset": 3.0, "duration": 5.0, "seed": 12}
FLOOD = {"fault": "none", "onset": 5.0, "duration": 14.0, "seed": 13, "flood_frames": 3000}
IFDOWN = {"fault": "none", "onset": 5.0, "duration": 40.0, "seed": 14}
# The synthetic foreign vehicle (tests/data/foreign.toml) live, with its own calibration
FOREIGN = {"fault": "yaw-rate-bias", "onset": 6.0, "duration": 14.0, "seed": 15, "speed": 15.0}
# scripts/fault_campaign.py's session: fault-free, long enough for the faults it makes
CAMPAIGN = {"fault": "none", "onset": 5.0, "duration": 150.0, "seed": 22}
# The monitor and the supervisor in their units' sandbox (tests/test_vcan_sandbox.py)
SANDBOX = {"fault": "yaw-rate-bias", "onset": 6.0, "duration": 14.0, "seed": 16}
# The secured vehicle (tests/data/secured.toml) with a rogue yaw-rate sender (tests/test_vcan_secured.py)
SECURED = {"fault": "none", "onset": 5.0, "duration": 12.0, "seed": 17, "speed": 20.0}
FOREIGN_PROFILE = Path(__file__).resolve().parent / "data" / "foreign.toml"
FOREIGN_CAL_LOGS = ("slalom", "lane-change", "constant-radius")  # 30 s each at 15 m/s


def emulate_args(sc: dict) -> list[str]:
    speed = ["--speed", str(sc["speed"])] if "speed" in sc else []
    return [
        "--fault",
        sc["fault"],
        "--onset",
        str(sc["onset"]),
        "--duration",
        str(sc["duration"]),
        "--seed",
        str(sc["seed"]),
        *speed,
    ]


def foreign_calibration() -> Path:
    """The foreign vehicle's calibration, in the disk cache under its profile's fingerprint
    and the settings and code that make it: made (emulated fault-free logs, `sbw-can
    calibrate`) where it is not there yet."""
    import subprocess
    import sys
    import tempfile

    from sbw_can._cache import cache_dir, source_hash, store
    from sbw_can.bus.profile import load_profile

    profile = load_profile(FOREIGN_PROFILE)
    code = source_hash(
        "sbw_can.cli.calibrate", "sbw_can.sim.thresholds", "sbw_can.sim.design", "sbw_can.sim.plant",
        data=("calibration.toml",),
    )  # fmt: skip
    out = cache_dir() / f"vcan-foreign-{profile.fingerprint[:16]}-{code}.toml"
    if out.exists():
        return out
    sbw = [sys.executable, "-m", "sbw_can"]
    with tempfile.TemporaryDirectory() as tmp:
        logs = []
        for k, maneuver in enumerate(FOREIGN_CAL_LOGS):
            log = Path(tmp) / f"{maneuver}.log"
            args = ["emulate", "--profile", str(FOREIGN_PROFILE), "--speed", "15", "--maneuver", maneuver,
                    "--duration", "30", "--seed", str(60 + k), "--output", str(log)]  # fmt: skip
            subprocess.run([*sbw, *args], check=True, capture_output=True)
            logs.append(str(log))
        made = Path(tmp) / "cal.toml"
        cmd = [*sbw, "calibrate", *logs, "--profile", str(FOREIGN_PROFILE), "--output", str(made)]
        subprocess.run(cmd, check=True, capture_output=True)
        text = made.read_bytes()
        store(out, lambda tmp: tmp.write_bytes(text))
    return out


def warm() -> None:
    """Fill the caches the VM's processes read: calibration, measurements, the compiled
    DBC layout, and every numba kernel they load (compiled here for the CPU named by
    NUMBA_CPU_NAME)."""
    import tempfile
    from pathlib import Path

    import firmware_model as fm
    from sbw_can.bus.codec import Receiver, Transmitter
    from sbw_can.bus.contract import load_layout
    from sbw_can.cli import build_parser, scenario_of
    from sbw_can.diag.replay import replay
    from sbw_can.sim.calibration import default_calibration
    from sbw_can.sim.emulator import write_log
    from sbw_can.sim.params import load_settings
    from sbw_can.sim.simulate import measurements, run_scenario

    cal = default_calibration()
    layout = load_layout()
    T_s = float(load_settings()["core"]["T_s_s"])
    meas = None
    for sc in (SESSION, CANPLAYER, FLOOD, IFDOWN, FOREIGN, SANDBOX, CAMPAIGN, SECURED):
        args = build_parser("emulate").parse_args(["emulate", *emulate_args(sc)])
        meas = measurements(scenario_of(args), T_s, cache=True)
    foreign_calibration()
    fm.step(cal, fm.State(), 0.0, 0.0, 0.0, 10.0, 0.0)
    run_scenario(scenario_of(build_parser("simulate").parse_args(["simulate", "--duration", "1"])), cal)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "warm.log"
        write_log(meas, layout, T_s, log)  # emulator encode, candump writer
        replay(log, cal, layout, Path(tmp) / "out.log")  # parser, engine, status writer
    arb, data = Transmitter(layout).encode("SUP_State", {"Mode": 0})
    rx = Receiver(layout, ("SUP_State",))
    rx.check(0.0, arb, data)
    rx.fresh("SUP_State", 0.0)


if __name__ == "__main__":
    warm()
