"""Vehicle-ECU emulator: the truth plant and driver of the simulation on the bus.

The frames carry exactly the measurements `sbw-can simulate` feeds the core (same
scenario, same seed, same samples), each message at its DBC cycle time, protected by
E2E Profile 1. Live, frames go out on monotonic deadlines (start + n T_s, so the
period does not drift with the time spent sending); to a file, they are written as a
candump log on the simulated clock, as fast as the machine allows. A long run streams:
the plant runs in pieces (sbw_can.sim.stream) encoded and sent or written as they come.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from queue import Full, Queue
from typing import NamedTuple

import can
import numpy as np

from sbw_can.bus import wire
from sbw_can.bus.contract import INPUTS, Contract, bus_load
from sbw_can.bus.frames import frame_io
from sbw_can.bus.inject import Field, split_sum
from sbw_can.bus.logs import write_frames
from sbw_can.bus.profile import Profile, load_profile
from sbw_can.bus.secured_inputs import InputSealer
from sbw_can.bus.wire import Layout
from sbw_can.sim.params import VehicleParams, load_vehicle
from sbw_can.sim.scenario import Measurements, Scenario
from sbw_can.sim.simulate import measurements

# Runs up to this long are simulated whole and cached; longer ones stream in pieces.
CACHED_S = 600.0


@dataclass(frozen=True, slots=True)
class Frame:
    t_s: float  # simulated bus time
    arbitration_id: int
    data: bytes


class FrameArrays(NamedTuple):
    """Frames as arrays, in time order: time (s), identifier, data rows and lengths."""

    t: np.ndarray
    ids: np.ndarray
    data: np.ndarray  # (n, 8) uint8; row r's first lens[r] bytes are the frame's
    lens: np.ndarray


@lru_cache(maxsize=1)
def _default_profile() -> Profile:
    return load_profile()


def _quantities(meas: Measurements, kind: str) -> dict[str, np.ndarray]:
    """The plant's measurements as the profile's quantities, SI. An actuator reporting
    torque reports the nominal torque per ampere times the current."""
    effort = meas.current_A
    if kind == "torque":
        effort = meas.current_A * load_vehicle().torque_per_amp_N_m_A
    return {
        "steer_angle": meas.steer_angle_rad, "yaw_rate": meas.yaw_rate_rad_s, "speed": meas.speed_m_s,
        "actuator": effort, "handwheel": meas.handwheel_rad, "lat_accel": meas.lat_accel_m_s2,
        "driver_torque": meas.driver_torque_N_m,
    }  # fmt: skip


def _message_values(prof: Profile, lay: Layout, name: str, q: dict[str, np.ndarray], rows, ks) -> np.ndarray:
    """Physical values (DBC units) of message `name`'s signals for the frames sampling
    steps `rows` (frame numbers `ks`): its quantities, quality flags valid, counter."""
    m = lay.index(name)
    values = np.zeros((rows.shape[0], int(lay.msg_i[m, wire.M_COUNT])))
    msg = prof.db.get_message_by_name(name)
    taken: set[tuple[str, ...]] = set()
    # the steer angle first: where it is the handwheel's signal, the sensor it stands for wins
    for quantity in sorted(prof.quantities, key=lambda x: x != "steer_angle"):
        mapped = prof.quantities[quantity]
        if mapped.message != name or mapped.signals in taken:
            continue
        taken.add(mapped.signals)
        target = q[quantity][rows] / mapped.to_si
        if len(mapped.signals) == 1:
            values[:, lay.signal(name, mapped.signals[0])] = target
        else:
            fields = sorted(
                (Field.of(msg.get_signal_by_name(s)) for s in mapped.signals), key=lambda f: -abs(f.scale)
            )
            coarse, fine = (lay.signal(name, s) for s in sorted(mapped.signals, key=lambda s: -abs(
                msg.get_signal_by_name(s).scale)))  # fmt: skip
            for r, v in enumerate(target):
                rc, rf, _ = split_sum(float(v), *fields)
                values[r, coarse] = rc * fields[0].scale + fields[0].offset
                values[r, fine] = rf * fields[1].scale + fields[1].offset
        if mapped.quality is not None:
            sig = msg.get_signal_by_name(mapped.quality[0])
            values[:, lay.signal(name, sig.name)] = mapped.quality[1][0] * float(sig.scale) + float(
                sig.offset
            )
    prot = prof.messages[name].protection
    if prot.name == "counter":
        sig = msg.get_signal_by_name(prot.counter)
        values[:, lay.signal(name, sig.name)] = (ks % prot.counter_modulo(sig)) * float(sig.scale) + float(
            sig.offset
        )
    return values


def frame_arrays(
    meas: Measurements,
    layout: Layout,
    T_s: float,
    t0: float = 0.0,
    profile: Profile | None = None,
    sealer: InputSealer | None = None,
) -> FrameArrays:
    """The emulated ECUs' frames in time order, within one instant by identifier
    (priority): each message of the profile (default: today's contract) every cycle, its
    quantities encoded by the compiled codec (saturated at the DBC's ranges), its counter
    counting and its checksum or CRC sealed, all samples at once. A message whose cycle
    is not a whole number of steps samples the step it falls in.

    `layout` holds the profile's messages; `meas` may be a piece of a run (PlantStream):
    its steps are numbered from the time of its first, so that the pieces' frames are the
    frames of the run whole. `sealer`: the profile's secured messages authenticated, with
    their sync frames (sbw_can.bus.secured_inputs)."""
    prof = profile or _default_profile()
    lay = layout
    n_samples = meas.t_s.shape[0]
    step0 = round(float(meas.t_s[0]) / T_s) if n_samples else 0
    actuator = prof.quantities.get("actuator")
    q = _quantities(meas, actuator.kind if actuator else "current")
    parts = []
    for name, spec in prof.messages.items():
        m = lay.index(name)
        frame_id, length = int(lay.msg_i[m, wire.M_ID]), int(lay.msg_i[m, wire.M_LEN])
        every = spec.cycle_s / T_s
        if abs(every - round(every)) < 1e-9:  # frames on steps: times from the step number
            every = round(every)
            steps = np.arange(-step0 % every, n_samples, every) + step0
            ks, t = steps // every, steps * T_s
        else:
            k0 = math.ceil(step0 * T_s / spec.cycle_s - 1e-9)
            k1 = math.ceil((step0 + n_samples) * T_s / spec.cycle_s - 1e-9)
            ks = np.arange(k0, k1)
            t = ks * spec.cycle_s
            steps = np.floor(t / T_s + 1e-9).astype(np.int64)
        values = _message_values(prof, lay, name, q, steps - step0, ks)
        data = np.zeros((ks.shape[0], 8), dtype=np.uint8)
        first, count = int(lay.msg_i[m, wire.M_FIRST]), int(lay.msg_i[m, wire.M_COUNT])
        wire.pack_rows(lay.sig_i, lay.sig_f, first, count, values, data)
        counters = ks % spec.protection.counter_modulo(None)
        spec.protection.seal_rows(frame_id, data[:, :length], counters)
        n = ks.shape[0]
        parts.append((t, np.full(n, frame_id, dtype=np.int64), data, np.full(n, length), np.ones(n)))
        syncs = sealer.seal(name, t, ks, data[:, :length], spec.cycle_s) if sealer is not None else None
        if syncs is not None:  # a sync goes before the frames of its instant
            parts.append((*syncs, np.full(len(syncs[0]), 8), np.zeros(len(syncs[0]))))
    t = np.concatenate([p[0] for p in parts])
    ids = np.concatenate([p[1] for p in parts])
    order = np.lexsort((ids, np.concatenate([p[4] for p in parts]), t))
    return FrameArrays(
        t0 + t[order], ids[order], np.concatenate([p[2] for p in parts])[order],
        np.concatenate([p[3] for p in parts])[order],
    )  # fmt: skip


def frames_from(
    meas: Measurements,
    layout: Layout,
    T_s: float,
    t0: float = 0.0,
    profile: Profile | None = None,
    sealer: InputSealer | None = None,
) -> Iterator[Frame]:
    """Frames of the emulated ECUs in time order; within one instant by identifier (priority)."""
    f = frame_arrays(meas, layout, T_s, t0, profile, sealer)
    for k in range(f.t.shape[0]):
        yield Frame(float(f.t[k]), int(f.ids[k]), f.data[k, : f.lens[k]].tobytes())


def run_pieces(
    sc: Scenario, T_s: float, cache: bool = False, nominal: VehicleParams | None = None
) -> Iterator[Measurements]:
    """The scenario's measurements in pieces: a run of up to CACHED_S whole (kept on disk
    with `cache`, so that a second start needs neither numba nor scipy), a longer one
    streamed (PlantStream.pieces), with the same values either way. `nominal`: the vehicle
    file of the plant (None: the bundled Corvette; one with a column: the EPS plant)."""
    if sc.duration_s <= CACHED_S:
        yield measurements(sc, T_s, nominal, cache=cache)
        return
    from sbw_can.sim.stream import PlantStream

    yield from PlantStream(sc, T_s, nominal).pieces()


def frames_ahead(
    pieces: Iterator[Measurements],
    layout: Layout,
    T_s: float,
    stop: threading.Event,
    depth: int = 3,
    profile: Profile | None = None,
    sealer: InputSealer | None = None,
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
                if not put(list(frames_from(piece, layout, T_s, profile=profile, sealer=sealer))):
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
    ours = ("DIAG_FaultStatus", "DIAG_Residuals", "SUP_State", "DIAG_FreshnessSync", "SUP_FreshnessSync")
    rest = bus_load(contract, ours)
    all_worst = total_worst + sum(r[4] for r in rest)
    lines.append(
        f"{'with monitor+sup':>18s} {'':>5s} {'':>9s} {'':>9s} "
        f"{100 * (total_nom + sum(r[3] for r in rest)):>10.2f} {100 * all_worst:>8.2f}"
    )
    return "\n".join(lines)


# A candump -l line of an 8-byte classic frame on a 5-character channel, in bytes:
# "(1700000000.123456) vcan0 0C0#0011223344556677\n".
LOG_LINE_BYTES = 47


def log_bytes(layout: Layout, duration_s: float, profile: Profile | None = None) -> int:
    """Size of the emulator's candump log of a run (channel names up to 5 characters)."""
    if profile is None:
        per_s = sum(1.0 / layout.cycle_s(name) for name in INPUTS)
    else:
        per_s = sum(1.0 / spec.cycle_s for spec in profile.messages.values())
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
    profile: Profile | None = None,
    sealer: InputSealer | None = None,
) -> int:
    """The emulator's frames as a candump -l log at `path`, from a run's measurements or
    its pieces in order (written as they come); returns the frames written."""
    pieces = (meas,) if isinstance(meas, Measurements) else meas
    n = 0
    with open(path, "wb") as out:
        for p in pieces:
            f = frame_arrays(p, layout, T_s, t0, profile, sealer)
            n += write_frames(out, f.t, f.ids, f.data, channel, f.lens)
    return n
