"""Scenarios of the SocketCAN tests, shared with the cache warm-up that .ci/run does on
the host before booting the VM (so the emulator starts from cached measurements)."""

SESSION = {"fault": "yaw-rate-bias", "onset": 8.0, "duration": 36.0, "seed": 11, "stop_monitor_at_s": 33.0}
CANPLAYER = {"fault": "yaw-rate-bias", "onset": 3.0, "duration": 5.0, "seed": 12}
FLOOD = {"fault": "none", "onset": 5.0, "duration": 14.0, "seed": 13, "flood_frames": 3000}
IFDOWN = {"fault": "none", "onset": 5.0, "duration": 40.0, "seed": 14}


def emulate_args(sc: dict) -> list[str]:
    return [
        "--fault",
        sc["fault"],
        "--onset",
        str(sc["onset"]),
        "--duration",
        str(sc["duration"]),
        "--seed",
        str(sc["seed"]),
    ]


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
    for sc in (SESSION, CANPLAYER, FLOOD, IFDOWN):
        args = build_parser("emulate").parse_args(["emulate", *emulate_args(sc)])
        meas = measurements(scenario_of(args), T_s, cache=True)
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
