"""Vehicle-ECU emulator: the truth plant and driver of the simulation on the bus.

The frames carry exactly the measurements `sbw-can simulate` feeds the core (same
scenario, same seed, same samples), each message at its DBC cycle time, protected by
E2E Profile 1. Live, frames go out on monotonic deadlines (start + n T_s, so the
period does not drift with the time spent sending); to a file, they are written as a
candump log on the simulated clock, as fast as the machine allows. A long run streams:
the plant runs in pieces (sbw_can.sim.stream) encoded and sent or written as they come.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from queue import Full, Queue

import can
import numpy as np

from firmware_model.kernel_cache import flush_stale
from sbw_can._jit import KERNEL_SOURCES, kernel
from sbw_can.bus import wire
from sbw_can.bus.contract import INPUTS, Contract, bus_load
from sbw_can.bus.frames import frame_io
from sbw_can.bus.logs import write_frames
from sbw_can.bus.wire import Layout
from sbw_can.sim.scenario import Measurements, Scenario
from sbw_can.sim.simulate import measurements

# Runs up to this long are simulated whole and cached; longer ones stream in pieces.
CACHED_S = 600.0


@dataclass(frozen=True, slots=True)
class Frame:
    t_s: float  # simulated bus time
    arbitration_id: int
    data: bytes


def _signals(meas: Measurements) -> dict[str, dict[str, np.ndarray]]:
    """Physical values of every sample, per message and signal (DBC units)."""
    deg = np.degrees
    return {
        "SBW_Actuator": {"SteerAngle": deg(meas.steer_angle_rad), "MotorCurrent": meas.current_A},
        "SBW_DriverCmd": {"HandwheelAngle": deg(meas.handwheel_rad)},
        "ESC_Yaw": {"YawRate": deg(meas.yaw_rate_rad_s), "LatAccel": meas.lat_accel_m_s2},
        "ESC_Speed": {"VehicleSpeed": meas.speed_m_s},
    }


@kernel
def _encode_rows(sig_i, sig_f, first, count, frame_id, values, counter0, data):
    """Row r of values (n, count) into data[r], alive counter (counter0 + r) mod 15."""
    for r in range(values.shape[0]):
        counter = (counter0 + r) % wire.COUNTER_MODULO
        wire.encode_into(sig_i, sig_f, first, count, frame_id, values[r], counter, data[r])


def frame_arrays(
    meas: Measurements, layout: Layout, T_s: float, t0: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, ids, data) of the emulated ECUs' frames in time order, within one instant by
    identifier (priority); each message every cycle, encoded (saturated at the DBC's
    ranges) with counter and CRC by the compiled codec, all samples at once.

    `meas` may be a piece of a run (PlantStream): its steps are numbered from the time of
    its first, so that the pieces' frames are the frames of the run whole."""
    lay = layout
    signals = _signals(meas)
    n_samples = meas.t_s.shape[0]
    step0 = round(float(meas.t_s[0]) / T_s) if n_samples else 0
    parts = []
    for name in INPUTS:
        m = lay.index(name)
        frame_id, _, first, count = (int(v) for v in lay.msg_i[m])
        every = round(lay.cycle_s(name) / T_s)
        rows = np.arange(-step0 % every, n_samples, every)  # the steps on the message's cycle
        values = np.empty((rows.shape[0], count))
        for q, sig in enumerate(lay.signal_names[m]):
            values[:, q] = np.asarray(signals[name][sig], dtype=np.float64)[rows]
        data = np.zeros((rows.shape[0], 8), dtype=np.uint8)
        counter0 = -(-step0 // every)  # frames of this message before the piece
        _encode_rows(lay.sig_i, lay.sig_f, first, count, frame_id, values, counter0, data)
        parts.append((rows + step0, np.full(rows.shape[0], frame_id, dtype=np.int64), data))
    sample = np.concatenate([p[0] for p in parts])
    ids = np.concatenate([p[1] for p in parts])
    data = np.concatenate([p[2] for p in parts])
    order = np.lexsort((ids, sample))
    return t0 + sample[order] * T_s, ids[order], data[order]


def frames_from(meas: Measurements, layout: Layout, T_s: float, t0: float = 0.0) -> Iterator[Frame]:
    """Frames of the emulated ECUs in time order; within one instant by identifier (priority)."""
    t, ids, data = frame_arrays(meas, layout, T_s, t0)
    for k in range(t.shape[0]):
        yield Frame(float(t[k]), int(ids[k]), data[k].tobytes())


def run_pieces(sc: Scenario, T_s: float, cache: bool = False) -> Iterator[Measurements]:
    """The scenario's measurements in pieces: a run of up to CACHED_S whole (kept on disk
    with `cache`, so that a second start needs neither numba nor scipy), a longer one
    streamed (PlantStream.pieces), with the same values either way."""
    if sc.duration_s <= CACHED_S:
        yield measurements(sc, T_s, cache=cache)
        return
    from sbw_can.sim.stream import PlantStream

    yield from PlantStream(sc, T_s).pieces()


def frames_ahead(
    pieces: Iterator[Measurements], layout: Layout, T_s: float, stop: threading.Event, depth: int = 3
) -> Iterator[Frame]:
    """The pieces' frames, encoded by a thread up to `depth` pieces ahead of the consumer,
    so that a sender on deadlines never waits for the plant. An error in the producer is
    raised in the consumer."""
    queue: Queue[list[Frame] | BaseException | None] = Queue(maxsize=depth)

    def put(item: list[Frame] | BaseException | None) -> bool:
        while not stop.is_set():
            try:
                queue.put(item, timeout=0.1)
                return True
            except Full:
                continue
        return False

    def produce() -> None:
        try:
            for piece in pieces:
                if not put(list(frames_from(piece, layout, T_s))):
                    return
        except BaseException as exc:  # handed to the consumer, which raises it
            put(exc)
            return
        put(None)

    threading.Thread(target=produce, name="emulator-plant", daemon=True).start()
    while True:
        item = queue.get()
        if item is None:
            return
        if isinstance(item, BaseException):
            raise item
        yield from item


def send_live(
    bus: can.BusABC,
    frames: Iterator[Frame],
    stop: threading.Event | None = None,
    on_sent: Callable[[Frame, float], None] | None = None,
) -> int:
    """Send frames on monotonic deadlines start + t_s (drift-free); returns frames sent.
    `on_sent(frame, wall_time_of_send)` is called after each frame."""
    send = frame_io(bus).send  # on SocketCAN an instant's frames go out back to back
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
        sent_at = time.time()
        try:
            send(f.arbitration_id, f.data)
        except (can.CanError, OSError):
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
    for name, rate, _dlc, nom, worst in bus_load(contract, INPUTS):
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


# A candump -l line of an 8-byte classic frame on a 5-character channel, in bytes:
# "(1700000000.123456) vcan0 0C0#0011223344556677\n".
LOG_LINE_BYTES = 47


def log_bytes(layout: Layout, duration_s: float) -> int:
    """Size of the emulator's candump log of a run (channel names up to 5 characters)."""
    per_s = sum(1.0 / layout.cycle_s(name) for name in INPUTS)
    return int(per_s * duration_s * LOG_LINE_BYTES)


def emulator_load(contract: Contract) -> float:
    """Worst-case bus load of the emulated messages, fraction of the bitrate."""
    return sum(r[4] for r in bus_load(contract, INPUTS))


def write_log(
    meas: Measurements | Iterable[Measurements],
    layout: Layout,
    T_s: float,
    path: Path,
    channel: str = "vcan0",
    t0: float = 0.0,
) -> int:
    """The emulator's frames as a candump -l log at `path`, from a run's measurements or
    its pieces in order (written as they come); returns the frames written."""
    pieces = (meas,) if isinstance(meas, Measurements) else meas
    with open(path, "wb") as out:
        return sum(write_frames(out, *frame_arrays(p, layout, T_s, t0), channel) for p in pieces)


flush_stale(globals(), KERNEL_SOURCES)  # cached kernels are stale when what they compile in changes
