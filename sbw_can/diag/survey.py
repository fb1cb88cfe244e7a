"""What a log holds of a vehicle profile's inputs, message by message and quantity by quantity.

`replay --profile` reports this where the monitor cannot diagnose the vehicle: every
mapped message's frames counted and checked (its length, checksum or CRC, alive counter,
quality flag), every quantity decoded into SI with its range, its white noise (from
second differences, quantisation included) and its DBC resolution's quantisation noise
q / sqrt(12), so that a user sees the profile read their bus right, and what its sensors
would bring into the observers' noise model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sbw_can.bus.frames import Frames
from sbw_can.bus.logs import BLOCK_FRAMES, open_log, white_noise_rms
from sbw_can.bus.profile import Profile


@dataclass
class MessageCount:
    frames: int = 0
    wrong_length: int = 0
    bad_checksum: int = 0
    counter_jumps: int = 0
    last_counter: int | None = None
    modulo: int = 1  # how its alive counter wraps


@dataclass
class QuantityRange:
    valid: int = 0
    not_valid: int = 0  # its quality flag said so
    lo_si: float = np.inf
    hi_si: float = -np.inf
    values: list[float] = field(default_factory=list)  # for the noise (clips are short)


@dataclass
class Survey:
    messages: dict[str, MessageCount] = field(default_factory=dict)
    quantities: dict[str, QuantityRange] = field(default_factory=dict)
    frames: int = 0
    other_frames: int = 0

    def summary(self, profile: Profile) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "other_frames": self.other_frames,
            "messages": {
                n: {
                    "id": f"0x{profile.messages[n].frame_id:03X}",
                    "frames": c.frames,
                    "wrong_length": c.wrong_length,
                    "bad_checksum": c.bad_checksum,
                    "counter_jumps": c.counter_jumps,
                }
                for n, c in self.messages.items()
            },
            "quantities": {
                q: {
                    "decoded": r.valid,
                    "quality_not_valid": r.not_valid,
                    "min_si": r.lo_si if r.valid else None,
                    "max_si": r.hi_si if r.valid else None,
                    # what calibrate would take into the observers' noise model
                    "noise_rms_si": white_noise_rms(np.array(r.values)) if r.valid >= 3 else None,
                    "quantisation_rms_si": profile.quantities[q].lsb_si / math.sqrt(12.0),
                }
                for q, r in self.quantities.items()
            },
            "missing": list(profile.missing),
        }


def survey(path: Path, profile: Profile) -> Survey:
    """Read the log's frames of the profile's channel and decode its mapped messages."""
    by_id = {spec.frame_id: name for name, spec in profile.messages.items()}
    counts = {n: MessageCount(modulo=_modulo(profile, n)) for n in profile.messages}
    out = Survey(counts, {q: QuantityRange() for q in profile.quantities})
    reader = open_log(path, profile.channel)
    fr = Frames.empty(BLOCK_FRAMES)
    while k := reader.read(fr):
        out.frames += k
        for j in range(k):
            name = by_id.get(int(fr.ids[j]))
            if name is None or fr.flags[j]:
                out.other_frames += 1
                continue
            _take(out, profile, name, bytes(fr.data[j, : fr.dlen[j]]))
    return out


def _take(out: Survey, profile: Profile, name: str, data: bytes) -> None:
    spec, count = profile.messages[name], out.messages[name]
    count.frames += 1
    if len(data) != spec.length:
        count.wrong_length += 1
        return
    if not spec.protection.check(spec.frame_id, data):
        count.bad_checksum += 1
        return
    values = profile.db.decode_message(name, data, decode_choices=False, scaling=True)
    prot = spec.protection
    if prot.counter is not None:
        c = int(values[prot.counter])
        if count.last_counter is not None and c != (count.last_counter + 1) % count.modulo:
            count.counter_jumps += 1
        count.last_counter = c
    for q, mapped in profile.quantities.items():
        if mapped.message != name:
            continue
        r = out.quantities[q]
        if mapped.quality is not None and int(values[mapped.quality[0]]) not in mapped.quality[1]:
            r.not_valid += 1
            continue
        v = sum(float(values[s]) for s in mapped.signals) * mapped.to_si
        r.valid += 1
        r.lo_si, r.hi_si = min(r.lo_si, v), max(r.hi_si, v)
        r.values.append(v)


def _modulo(profile: Profile, name: str) -> int:
    prot = profile.messages[name].protection
    sig = profile.db.get_message_by_name(name).get_signal_by_name(prot.counter) if prot.counter else None
    return prot.counter_modulo(sig)
