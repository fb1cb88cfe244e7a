"""Faults at the bus level on a recorded log (`sbw-can inject`): how a user tests the
monitor on their own vehicle.

The mapped signal of one quantity (sbw_can.bus.profile) is re-encoded in the vehicle's
own frames from an onset on: a bias, or a ramp (drift) growing from the onset. Only that
signal's bits change, and the message's checksum or CRC is recomputed for them
(sbw_can.bus.protection); its counter and every other byte stay as recorded, and every
other line of the log is copied byte for byte. A fault is given in the monitor's terms
(road-wheel degrees, deg/s, A or N m) and converted through the profile's mapping, so a
1 deg steer-angle bias on a car whose angle is the handwheel's is ratio x 1 deg there.

A message the profile secures ([auth], sbw_can.bus.secured_inputs) is re-authenticated
with its key: its frames' full freshness values are followed through the log (its sync
frames, then each frame verified as recorded) and the changed frame's MAC computed at the
value it had. Without the key the changed frames keep the recorded MAC, which no longer
holds: the monitor counts them AUTH_FAILED, as it would a node that forged them.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np

from sbw_can.bus.keys import Key, RxFreshness
from sbw_can.bus.profile import DEG, Mapped, Profile
from sbw_can.bus.secoc import Verdict, Verified, Verifier, mac_rows

# fault name: (quantity, unit of the magnitude, factor to SI, a ramp)
FAULTS = {
    "steer-angle-bias": ("steer_angle", "deg", DEG, False),
    "steer-angle-drift": ("steer_angle", "deg/s", DEG, True),
    "yaw-rate-bias": ("yaw_rate", "deg/s", DEG, False),
    "yaw-rate-drift": ("yaw_rate", "deg/s per s", DEG, True),
    "current-sensor-bias": ("actuator", "A (N m on a torque actuator)", 1.0, False),
    "current-sensor-drift": ("actuator", "A/s (N m/s on a torque actuator)", 1.0, True),
}
# "(1700000000.123456) can0 123#0011..." and what may follow the data (candump -l flags)
LINE = re.compile(
    rb"^\((?P<t>[0-9]+\.[0-9]+)\) (?P<chan>\S+) "
    rb"(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(?P<data>[0-9A-Fa-f]*)(?P<rest>\s*)$"
)


@dataclass
class InjectReport:
    """What `inject` did: frames of the message changed, left before the onset, clipped
    at the signal's range (the fault could not be written whole), and lines passed over."""

    fault: str
    quantity: str
    message: str
    frame_id: int
    onset_s: float
    t0_s: float | None = None
    changed: int = 0
    before_onset: int = 0
    clipped: int = 0
    bad_length: int = 0
    lines: int = 0
    not_frames: int = 0
    secured: str = "no"  # "re-authenticated", "MAC broken" (no key), or "no"
    unverified: int = 0  # secured frames changed whose recorded MAC did not verify (MAC broken)

    def summary(self) -> dict[str, Any]:
        return {
            "fault": self.fault, "quantity": self.quantity, "message": self.message,
            "id": f"0x{self.frame_id:03X}", "onset_s": self.onset_s, "log_start_s": self.t0_s,
            "frames_changed": self.changed, "frames_before_onset": self.before_onset,
            "frames_clipped": self.clipped, "frames_wrong_length": self.bad_length,
            "lines": self.lines, "lines_not_frames": self.not_frames, "secured": self.secured,
            "frames_unverified": self.unverified,
        }  # fmt: skip


def _raw(data: bytes, positions: list[int], signed: bool) -> int:
    v = 0
    for k, p in enumerate(positions):
        v |= ((data[p >> 3] >> (p & 7)) & 1) << k
    if signed and v >> (len(positions) - 1):
        v -= 1 << len(positions)
    return v


def _put(data: bytearray, positions: list[int], value: int) -> None:
    for k, p in enumerate(positions):
        bit = (value >> k) & 1
        data[p >> 3] = (data[p >> 3] & ~(1 << (p & 7))) | (bit << (p & 7))


@dataclass(frozen=True)
class Field:
    """One signal of the mapped sum: its bits and the raw values it may take."""

    positions: list[int]
    signed: bool
    scale: float
    offset: float
    lo: int
    hi: int

    @classmethod
    def of(cls, sig: Any) -> Field:
        """The signal's bits, and its raw range: the bits' within the physical range the
        codec saturates at (sbw_can.bus.wire.physical_range)."""
        from sbw_can.bus.wire import bit_positions, physical_range  # numba's import only when needed

        scale, offset = float(sig.scale), float(sig.offset)
        raws = sorted((v - offset) / scale for v in physical_range(sig))  # within the bits' range
        lo, hi = math.ceil(raws[0] - 1e-9), math.floor(raws[1] + 1e-9)
        return cls(bit_positions(sig.start, sig.length, sig.byte_order), sig.is_signed, scale, offset, lo, hi)

    def value(self, data: bytes) -> float:
        return _raw(data, self.positions, self.signed) * self.scale + self.offset

    def raw_for(self, phys: float) -> tuple[int, bool]:
        """The raw value nearest `phys` within range, and whether it was clipped."""
        r = round((phys - self.offset) / self.scale)
        return min(max(r, self.lo), self.hi), not self.lo <= r <= self.hi


def split_sum(target: float, c: Field, f: Field) -> tuple[int, int, bool]:
    """Coarse + fine raw values whose sum is nearest `target` (the fine part smallest
    among equals), as a sensor reporting coarse steps and a fraction would; clipped or
    not (the sum off by more than half the fine step)."""
    best = None
    centre = round((target - f.offset - c.offset) / c.scale)
    for rc in range(centre - 2, centre + 3):
        if not c.lo <= rc <= c.hi:
            continue
        rf, _ = f.raw_for(target - (rc * c.scale + c.offset))
        err = abs(rc * c.scale + c.offset + rf * f.scale + f.offset - target)
        key = (round(err, 12), abs(rf))
        if best is None or key < best[0]:
            best = (key, rc, rf)
    if best is None:
        rc, _ = c.raw_for(target)
        rf, _ = f.raw_for(target - (rc * c.scale + c.offset))
        return rc, rf, True
    (err, _), rc, rf = best
    return rc, rf, err > abs(f.scale) / 2 + 1e-9


class Injector:
    """Rewrites frames of the mapped message: `apply(t, data)` returns the new payload."""

    def __init__(
        self, profile: Profile, fault: str, magnitude: float, onset_s: float, key: Key | None = None
    ) -> None:
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; one of {', '.join(FAULTS)}")
        quantity, _, to_si, self.ramp = FAULTS[fault]
        mapped: Mapped | None = profile.quantities.get(quantity)
        if mapped is None:
            raise ValueError(
                f"the profile {profile.name!r} maps no {quantity}: there is nothing to inject into"
            )
        if not math.isfinite(magnitude) or magnitude == 0:
            raise ValueError(f"--magnitude {magnitude!r}: a finite, non-zero fault")
        if not (math.isfinite(onset_s) and onset_s >= 0):
            raise ValueError(f"--onset {onset_s!r}: seconds from the log's first frame, >= 0")
        self.mapped, self.onset_s = mapped, onset_s
        self.delta_phys = magnitude * to_si / mapped.to_si  # in the DBC's units of the signal(s)
        msg = profile.db.get_message_by_name(mapped.message)
        self.length = msg.length
        self.fields = sorted(
            (Field.of(msg.get_signal_by_name(s)) for s in mapped.signals), key=lambda f: -abs(f.scale)
        )
        if len(self.fields) > 2:
            raise ValueError(f"{mapped.quantity}: inject writes a sum of at most two signals (coarse + fine)")
        self.protection = profile.messages[mapped.message].protection
        secured = {s.message: s for s in profile.auth.inputs} if profile.auth is not None else {}
        self.secured = secured.get(mapped.message)
        self.sync_id = self.secured.sync_id if self.secured is not None else -1
        self.tracker = None  # follows the message's freshness through the log, with the key
        if self.secured is not None and key is not None:
            s = self.secured
            fresh = RxFreshness(None)
            self.tracker = Verifier(key, s.frame_id, s.sync_id, fresh, s.layout, s.protection.check)

    def observe(self, frame_id: int, data: bytes) -> Verified | None:
        """A secured message's frame or sync frame as recorded: its freshness followed."""
        return self.tracker.check(frame_id, data) if self.tracker is not None else None

    def apply(self, t_since_onset: float, data: bytes) -> tuple[bytes, bool, bool]:
        """The frame with the fault added at this time since the onset; clipped or not,
        authenticated or not (a secured message: re-MACed where its recorded MAC held)."""
        seen = self.observe(self.mapped.frame_id, data)
        add = self.delta_phys * (t_since_onset if self.ramp else 1.0)
        target = sum(f.value(data) for f in self.fields) + add
        out = bytearray(data)
        if len(self.fields) == 1:
            raw, clipped = self.fields[0].raw_for(target)
            _put(out, self.fields[0].positions, raw)
        else:
            raw_c, raw_f, clipped = split_sum(target, *self.fields)
            _put(out, self.fields[0].positions, raw_c)
            _put(out, self.fields[1].positions, raw_f)
        verified = seen is not None and seen.verdict is Verdict.OK
        if verified:
            row = np.frombuffer(bytes(out), dtype=np.uint8).copy()[None, :]
            s = self.secured
            mac_rows(self.tracker.cmac, s.frame_id, s.layout, row, np.array([seen.fv], dtype=np.uint64))
            out = bytearray(row[0].tobytes())
        self.protection.seal(self.mapped.frame_id, out)
        return bytes(out), clipped, verified or self.secured is None


def inject_lines(
    lines: Iterable[bytes], injector: Injector, channel: str | None, report: InjectReport
) -> Iterator[bytes]:
    """The log's lines with the fault written into the mapped message's frames."""
    frame_id = injector.mapped.frame_id
    if injector.secured is not None:
        report.secured = "re-authenticated" if injector.tracker is not None else "MAC broken"
    for line in lines:
        report.lines += 1
        m = LINE.match(line)
        if m is None:
            report.not_frames += 1
            yield line
            continue
        t = float(m["t"])
        if report.t0_s is None:
            report.t0_s = t
        ident = int(m["id"], 16)
        if (
            ident not in (frame_id, injector.sync_id)
            or len(m["id"]) != 3
            or (channel is not None and m["chan"].decode() != channel)
        ):
            yield line
            continue
        hexdata = m["data"]
        since = t - report.t0_s - injector.onset_s
        if ident != frame_id or since < 0 or len(hexdata) != 2 * injector.length:
            if ident == frame_id:
                report.before_onset += since < 0
                report.bad_length += since >= 0  # a frame the DBC does not describe: left as it came
            if len(hexdata) % 2 == 0:
                injector.observe(ident, bytes.fromhex(hexdata.decode()))
            yield line
            continue
        new, clipped, authentic = injector.apply(since, bytes.fromhex(hexdata.decode()))
        report.changed += 1
        report.clipped += clipped
        report.unverified += not authentic
        text = new.hex().upper() if hexdata.upper() == hexdata else new.hex()
        yield line[: m.start("data")] + text.encode() + line[m.end("data") :]


def inject(
    src: BinaryIO,
    out: BinaryIO,
    profile: Profile,
    fault: str,
    magnitude: float,
    onset_s: float,
    key: Key | None = None,
) -> InjectReport:
    """Copy candump log `src` to `out` with the fault injected; the report of what changed.
    `key`: the profile's [auth] key, to re-authenticate a secured message's changed frames."""
    injector = Injector(profile, fault, magnitude, onset_s, key)
    mapped = injector.mapped
    report = InjectReport(fault, mapped.quantity, mapped.message, mapped.frame_id, onset_s)
    for line in inject_lines(src, injector, profile.channel, report):
        out.write(line)
    return report
