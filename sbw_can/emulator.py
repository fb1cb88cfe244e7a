"""Vehicle-ECU emulator: the truth plant and driver of the simulation on the bus.

The frames carry exactly the measurements `sbw-can simulate` feeds the core (same
scenario, same seed, same samples), each message at its DBC cycle time, protected by
E2E Profile 1. Live, frames go out on monotonic deadlines (start + n T_s, so the
period does not drift with the time spent sending); to a file, they are written as a
candump log on the simulated clock, as fast as the machine allows.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import can

from sbw_can.codec import Transmitter
from sbw_can.contract import Contract, bus_load, clamp_to_signal
from sbw_can.scenario import Measurements

EMULATED = ("SBW_Actuator", "SBW_DriverCmd", "ESC_Yaw", "ESC_Speed")


@dataclass(frozen=True, slots=True)
class Frame:
    t_s: float  # simulated bus time
    arbitration_id: int
    data: bytes


def _signals(meas: Measurements, n: int) -> dict[str, dict[str, float]]:
    deg = math.degrees
    return {
        "SBW_Actuator": {
            "SteerAngle": deg(meas.steer_angle_rad[n]),
            "MotorCurrent": float(meas.current_A[n]),
        },
        "SBW_DriverCmd": {"HandwheelAngle": deg(meas.handwheel_rad[n])},
        "ESC_Yaw": {"YawRate": deg(meas.yaw_rate_rad_s[n]), "LatAccel": float(meas.lat_accel_m_s2[n])},
        "ESC_Speed": {"VehicleSpeed": float(meas.speed_m_s[n])},
    }


def frames_from(meas: Measurements, contract: Contract, T_s: float, t0: float = 0.0) -> Iterator[Frame]:
    """Frames of the emulated ECUs in time order; within one instant by identifier (priority)."""
    tx = Transmitter(contract)
    every = {name: round(contract.cycle_s(name) / T_s) for name in EMULATED}
    order = sorted(EMULATED, key=lambda name: contract.message(name).frame_id)
    for n in range(meas.t_s.shape[0]):
        due = [name for name in order if n % every[name] == 0]
        values = _signals(meas, n)
        t = t0 + n * T_s
        for name in due:
            sig = {k: clamp_to_signal(contract, name, k, v) for k, v in values[name].items()}
            arb, data = tx.encode(name, sig)
            yield Frame(t, arb, data)


def candump_line(t_s: float, channel: str, arbitration_id: int, data: bytes) -> str:
    """One line of `candump -l`: (timestamp) channel ID#DATA."""
    return f"({t_s:.6f}) {channel} {arbitration_id:03X}#{data.hex().upper()}\n"


def write_candump(frames: Iterator[Frame], out: TextIO, channel: str = "vcan0") -> int:
    n = 0
    for f in frames:
        out.write(candump_line(f.t_s, channel, f.arbitration_id, f.data))
        n += 1
    return n


def send_live(
    bus: can.BusABC,
    frames: Iterator[Frame],
    stop: threading.Event | None = None,
    on_sent: Callable[[Frame, float], None] | None = None,
) -> int:
    """Send frames on monotonic deadlines start + t_s (drift-free); returns frames sent.
    `on_sent(frame, wall_time_of_send)` is called after each frame."""
    start = time.monotonic()
    t_first = None
    sent = 0
    for f in frames:
        if stop is not None and stop.is_set():
            break
        if t_first is None:
            t_first = f.t_s
        delay = start + (f.t_s - t_first) - time.monotonic()
        if delay > 0:
            if stop is not None:
                if stop.wait(delay):
                    break
            else:
                time.sleep(delay)
        msg = can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
        sent_at = time.time()
        try:
            bus.send(msg)
        except can.CanError:
            continue  # a full queue or a bus error must not stop the emulator: the frame is lost
        sent += 1
        if on_sent is not None:
            on_sent(f, sent_at)
    return sent


def info(contract: Contract) -> str:
    """Bus load of the emulator (and of the whole contract), computed from the DBC."""
    lines = [
        f"bus load at {contract.bitrate / 1000:g} kbit/s "
        "(classic CAN, 11-bit IDs; worst case with bit stuffing)",
        f"{'message':>18s} {'ID':>5s} {'cycle ms':>9s} {'frames/s':>9s} {'nominal %':>10s} {'worst %':>8s}",
    ]
    total_nom = total_worst = 0.0
    for name, rate, _dlc, nom, worst in bus_load(contract, EMULATED):
        msg = contract.message(name)
        lines.append(
            f"{name:>18s} 0x{msg.frame_id:03X} {msg.cycle_time:>9d} {rate:>9.0f} {100 * nom:>10.2f}"
            f" {100 * worst:>8.2f}"
        )
        total_nom += nom
        total_worst += worst
    lines.append(
        f"{'emulator total':>18s} {'':>5s} {'':>9s} {'':>9s} {100 * total_nom:>10.2f}"
        f" {100 * total_worst:>8.2f}"
    )
    rest = bus_load(contract, ("DIAG_FaultStatus", "SUP_State"))
    all_worst = total_worst + sum(r[4] for r in rest)
    lines.append(
        f"{'with monitor+sup':>18s} {'':>5s} {'':>9s} {'':>9s} "
        f"{100 * (total_nom + sum(r[3] for r in rest)):>10.2f} {100 * all_worst:>8.2f}"
    )
    return "\n".join(lines)


def emulator_load(contract: Contract) -> float:
    """Worst-case bus load of the emulated messages, fraction of the bitrate."""
    return sum(r[4] for r in bus_load(contract, EMULATED))


def write_log(
    meas: Measurements, contract: Contract, T_s: float, path: Path, channel: str = "vcan0", t0: float = 0.0
) -> int:
    with open(path, "w") as out:
        return write_candump(frames_from(meas, contract, T_s, t0), out, channel)
