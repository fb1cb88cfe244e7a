"""What the monitor engine reads of a vehicle's bus, as arrays: a profile's streams and quantities.

A *stream* is one input message: it has its own slot lattice at its own cycle
(`sbw_can.diag.sampling`), its receiver state held by slot. A *quantity* is one of the
method's inputs (steer angle, actuator effort, yaw rate, speed, handwheel angle, and on
an EPS car the driver's column torque, the model's second known input): a
signal, or two summed (coarse + fine), of one stream, an optional quality signal of the
same message, and its factor to SI. One message may carry several quantities (our
SBW_Actuator carries the steer angle and the motor current).

The steps follow the lattice of the *clock* stream, stream 0: the one whose cycle is the
profile's step T_s (the actuator's message first, then the steer angle's, the yaw
rate's, the speed's). Every other quantity is, at a step, its stream's frame of the
latest slot at or before the step's time, so at most one of its cycles old (12.5 ms at
80 Hz); a step whose stream has not brought that slot's frame gets no value (STALE), as
on our own bus.

An actuator given as a torque (N m at the road wheels, as eq. (1)'s motor term) enters
the core as the current that gives it: torque / (r_s r_p r_g eta k_m) of the vehicle file.

`InputSpec` is the part of a profile the engine needs, by name (plain data): the bundled
profile's is kept in the disk cache, so that a daemon starts without parsing a DBC.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import tomllib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sbw_can._cache import cache_dir, source_hash, store
from sbw_can.bus import wire
from sbw_can.bus.wire import Layout

if TYPE_CHECKING:
    from sbw_can.bus.profile import Profile

# The quantities, in the engine's order (qmap rows); the profile's names
QY_STEER, QY_ACT, QY_YAW, QY_SPD, QY_HW, QY_DRV = range(6)
QUANTITY_NAMES = ("steer_angle", "actuator", "yaw_rate", "speed", "handwheel", "driver_torque")
N_QY = len(QUANTITY_NAMES)
# the core's inputs: a step that misses a mapped one (stale, not valid) is INPUT_INVALID
# (the handwheel only scales thresholds; the driver's torque is one where it is mapped)
CORE_QY = (QY_STEER, QY_ACT, QY_YAW, QY_SPD, QY_DRV)
# qmap columns: stream (-1: not on this bus), the ring value slots of the signal and of the
# second signal summed with it (-1: none), of the quality signal (-1: none)
QM_STREAM, QM_V0, QM_V1, QM_QUAL, N_QM = range(5)
MAX_VALID = 4  # valid values of a quality signal
STALE_CYCLES = 4.0  # a good sample older than four of its cycles is STALE (sampling.py)


class NotDiagnosableError(ValueError):
    """A profile the monitor cannot diagnose with; `reason` says why, without the name."""

    def __init__(self, profile: str, reason: str) -> None:
        super().__init__(f"profile {profile!r}: {reason}")
        self.reason = reason


@dataclass(frozen=True)
class QuantitySpec:
    """One quantity by name: its message, signal(s) summed, quality signal and the
    quality's valid values (physical, as decoded), and the factor to SI."""

    quantity: str
    message: str
    signals: tuple[str, ...]
    quality: str | None
    valid: tuple[float, ...]
    scale: float


@dataclass(frozen=True)
class InputSpec:
    """What the engine reads of a profile, by name."""

    profile: str
    step_s: float
    clock: str
    quantities: tuple[QuantitySpec, ...]

    def get(self, quantity: str) -> QuantitySpec | None:
        return next((q for q in self.quantities if q.quantity == quantity), None)


@dataclass(frozen=True)
class EngineInputs:
    """A profile's streams and quantities as the compiled engine reads them on a layout."""

    streams: tuple[str, ...]  # message names; stream 0 the clock
    stream_msg: np.ndarray  # (S,) int64: the stream's message index in the layout
    periods_s: np.ndarray  # (S,) float64: its cycle (the layout's)
    stale_s: np.ndarray  # (S,) float64: STALE limit (inf: the handwheel's alone, never stale)
    cols: np.ndarray  # (S, C) int64: rx_f columns a stream's ring holds (-1: none)
    qmap: np.ndarray  # (N_QY, N_QM) int64
    qvalid: np.ndarray  # (N_QY, MAX_VALID) float64: quality values that mean valid (NaN pads)
    qscale: np.ndarray  # (N_QY,) float64: physical (DBC units) to SI; the actuator to A
    resync_s: float  # the longest timeout of a stream the core reads


def _clock(profile: Profile) -> str:
    """The message whose frames the steps follow: its cycle is the profile's T_s."""
    for q in ("actuator", "steer_angle", "yaw_rate", "speed"):
        m = profile.quantities.get(q)
        if m is not None and math.isclose(profile.messages[m.message].cycle_s, profile.step_s):
            return m.message
    cycles = ", ".join(f"{n} {s.cycle_s:g} s" for n, s in profile.messages.items())
    raise NotDiagnosableError(
        profile.name,
        f"step_s = {profile.step_s:g} s is no input message's cycle; the steps follow one ({cycles})",
    )


def input_spec(
    profile: Profile, torque_per_amp_N_m_A: float | None = None, driver_coupled: bool | None = None
) -> InputSpec:
    """The engine's view of a profile; an actuator torque enters as the current that gives
    it, by the vehicle file's torque per ampere (required then). NotDiagnosableError when the
    profile has no actuator effort (both observers are driven by it), its step is no input
    message's cycle, or (`driver_coupled` given: the vehicle file's r_c > 0) the driver's
    column torque is mapped on a vehicle without a column, or not mapped on one with it."""
    mapped = "driver_torque" in profile.quantities
    if driver_coupled is not None and mapped != driver_coupled:
        raise NotDiagnosableError(
            profile.name,
            "the vehicle file couples the driver's column torque (r_c > 0) but the profile maps no "
            "[driver_torque]: the model's second input is missing"
            if driver_coupled
            else "the profile maps [driver_torque] but the vehicle file has no steering column (r_c = 0, "
            "steer-by-wire): give the column's ratio r_c in its [steering] table",
        )
    if "actuator" not in profile.quantities:
        raise NotDiagnosableError(
            profile.name,
            "no actuator effort (motor current or torque) on this vehicle's bus: both observers are "
            "driven by it, so the monitor cannot diagnose this vehicle",
        )
    if profile.quantities["actuator"].kind == "torque" and torque_per_amp_N_m_A is None:
        raise NotDiagnosableError(profile.name, "an actuator torque needs the vehicle's torque per ampere")
    out = []
    for name in QUANTITY_NAMES:
        m = profile.quantities.get(name)
        if m is None:
            continue
        valid: tuple[float, ...] = ()
        if m.quality is not None:
            sig = profile.db.get_message_by_name(m.message).get_signal_by_name(m.quality[0])
            # the decoder's own arithmetic, so that a valid raw value compares equal
            valid = tuple(v * float(sig.scale) + float(sig.offset) for v in m.quality[1][:MAX_VALID])
        # only the actuator's torque enters as a current; the driver's stays in N m (C_DRIVER)
        scale = m.to_si / (torque_per_amp_N_m_A if name == "actuator" and m.kind == "torque" else 1.0)
        out.append(QuantitySpec(name, m.message, m.signals, m.quality and m.quality[0], valid, scale))
    return InputSpec(profile.name, profile.step_s, _clock(profile), tuple(out))


@functools.cache
def default_spec() -> InputSpec:
    """The bundled profile's InputSpec, from the disk cache when its files were read before;
    made once per process: reading and hashing its files takes 1.3 ms, and a fleet's or a
    calibration's replays make an engine per log (a local cluster's threads share the GIL)."""
    from sbw_can.bus.profile import _resolve, bundled_profile

    path = bundled_profile()
    text = path.read_bytes()
    raw = tomllib.loads(text.decode())
    stands_on = b"".join(_resolve(path, str(raw.get(k, ""))).read_bytes() for k in ("dbc", "vehicle"))
    code = source_hash("sbw_can.diag.inputs", "sbw_can.bus.profile", extra=text + stands_on)
    entry = cache_dir() / f"inputs-{code}.json"
    try:
        d = json.loads(entry.read_text())
        qs = tuple(QuantitySpec(**{**q, "signals": tuple(q["signals"]), "valid": tuple(q["valid"])})
                   for q in d.pop("quantities"))  # fmt: skip
        return InputSpec(**d, quantities=qs)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    from sbw_can.bus.profile import load_profile

    spec = input_spec(load_profile(path))  # its actuator is a current
    text_out = json.dumps(dataclasses.asdict(spec))
    store(entry, lambda tmp: tmp.write_text(text_out))
    return spec


def engine_inputs(spec: InputSpec, layout: Layout) -> EngineInputs:
    """The spec's quantities on a layout that holds its messages (ValueError if not)."""
    names = [spec.clock]
    for q in spec.quantities:
        if q.message not in names:
            names.append(q.message)
    missing = [n for n in names if n not in layout.names]
    if missing:
        raise ValueError(f"the bus contract has no message {', '.join(missing)} (profile {spec.profile!r})")
    ring_cols: list[list[int]] = [[] for _ in names]

    def slot(s: int, message: str, signal: str) -> int:
        col = wire.RX_VALUES + layout.signal(message, signal)
        if col not in ring_cols[s]:
            ring_cols[s].append(col)
        return ring_cols[s].index(col)

    qmap = np.full((N_QY, N_QM), -1, dtype=np.int64)
    qvalid = np.full((N_QY, MAX_VALID), np.nan)
    qscale = np.full(N_QY, np.nan)
    for q in spec.quantities:
        k = QUANTITY_NAMES.index(q.quantity)
        s = names.index(q.message)
        qmap[k, QM_STREAM] = s
        qmap[k, QM_V0] = slot(s, q.message, q.signals[0])
        if len(q.signals) > 1:
            qmap[k, QM_V1] = slot(s, q.message, q.signals[1])
        if q.quality is not None:
            qmap[k, QM_QUAL] = slot(s, q.message, q.quality)
            qvalid[k, : len(q.valid)] = q.valid
        qscale[k] = q.scale
    cols = np.full((len(names), max(max(len(c) for c in ring_cols), 1)), -1, dtype=np.int64)
    for s, c in enumerate(ring_cols):
        cols[s, : len(c)] = c
    core = tuple(any(qmap[k, QM_STREAM] == s for k in CORE_QY) for s in range(len(names)))
    periods = np.array([layout.cycle_s(n) for n in names])
    stale = np.array([STALE_CYCLES * p if c else math.inf for p, c in zip(periods, core, strict=True)])
    return EngineInputs(
        tuple(names), np.array([layout.index(n) for n in names], dtype=np.int64), periods, stale,
        cols, qmap, qvalid, qscale,
        float(max(wire.TIMEOUT_CYCLES * p for p, c in zip(periods, core, strict=True) if c)),
    )  # fmt: skip
