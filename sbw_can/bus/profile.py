"""Vehicle profiles: where on a vehicle's bus the monitor finds what it reads.

A profile (one TOML file, docs/profiles.md) names the DBC file(s) and the channel, and for
each quantity of the method (road-wheel steer angle, yaw rate, vehicle speed, actuator
effort, and the optional handwheel angle) the message and signal (or the signals summed,
as coarse + fine), its unit, its sign and an optional quality signal with its valid
values; per message its protection (sbw_can.bus.protection) and, where the DBC has no
`GenMsgCycleTime`, its cycle; the vehicle parameter file and the step T_s. `load_profile`
checks all of it against the DBC and reports every problem at once (ProfileError).

Values are converted to SI at this edge: a mapped signal's physical value (DBC units)
times `to_si` is the quantity in rad, rad/s, m/s, A or N m, sign included; a steer angle
taken from the handwheel divides by the steering ratio.
"""

from __future__ import annotations

import hashlib
import math
import os
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sbw_can.bus.protection import Protection, protection_of
from sbw_can.bus.secured_inputs import InputAuth, input_auth

if TYPE_CHECKING:
    import cantools.database

    from sbw_can.bus.wire import Layout

DEG = math.pi / 180.0
# Units a quantity may come in: name -> factor to SI. Spellings a DBC may use map onto them.
UNITS = {
    "angle": {"deg": DEG, "rad": 1.0},
    "rate": {"deg/s": DEG, "rad/s": 1.0},
    "speed": {"km/h": 1 / 3.6, "m/s": 1.0, "mph": 0.44704},
    "current": {"A": 1.0},
    "torque": {"N·m": 1.0},
    "accel": {"m/s^2": 1.0, "g": 9.80665},
}
SPELLINGS = {
    "deg": "deg", "°": "deg", "degree": "deg", "degrees": "deg", "rad": "rad",
    "deg/s": "deg/s", "°/s": "deg/s", "deg/sec": "deg/s", "rad/s": "rad/s", "rad/sec": "rad/s",
    "km/h": "km/h", "kph": "km/h", "kmh": "km/h", "m/s": "m/s", "mph": "mph",
    "a": "A", "amp": "A", "amps": "A",
    "n·m": "N·m", "nm": "N·m", "n.m": "N·m", "n m": "N·m", "n*m": "N·m",
    "m/s^2": "m/s^2", "m/s2": "m/s^2", "m/s²": "m/s^2", "g": "g",
}  # fmt: skip


@dataclass(frozen=True)
class QuantitySpec:
    """What a quantity is, for the profile's checks."""

    kinds: tuple[str, ...]  # the UNITS families it may come in
    required: bool
    what: str


QUANTITIES = {
    "steer_angle": QuantitySpec(("angle",), True, "road-wheel steer angle"),
    "yaw_rate": QuantitySpec(("rate",), True, "yaw rate"),
    "speed": QuantitySpec(("speed",), True, "vehicle speed"),
    "actuator": QuantitySpec(("current", "torque"), False, "actuator effort (motor current or torque)"),
    "handwheel": QuantitySpec(("angle",), False, "handwheel angle (driver command)"),
    "driver_torque": QuantitySpec(("torque",), False, "driver's column torque (EPS)"),
    "lat_accel": QuantitySpec(("accel",), False, "lateral acceleration (not read: the emulator sends it)"),
}
TOP_KEYS = {"name", "dbc", "channel", "vehicle", "step_s", "messages", "output", "auth", *QUANTITIES}
QUANTITY_KEYS = {"message", "signal", "unit", "sign", "quality", "from", "steering_ratio"}
MESSAGE_KEYS = {"protection", "counter", "checksum", "data_id", "data_id_mode", "data_id_list", "cycle_ms"}
# Our own messages (dbc/sbw.dbc) by the [output] key that places each, with its default ID
OUTPUT_IDS = {
    "status_id": ("DIAG_FaultStatus", 0x090),
    "supervisor_id": ("SUP_State", 0x080),
    "residuals_id": ("DIAG_Residuals", 0x094),
    "status_sync_id": ("DIAG_FreshnessSync", 0x091),
    "supervisor_sync_id": ("SUP_FreshnessSync", 0x081),
}
OUTPUT_KEYS = set(OUTPUT_IDS)


class ProfileError(ValueError):
    """A profile that cannot be used; the message lists every problem found."""


@dataclass(frozen=True)
class Mapped:
    """One quantity as found on the bus. Its value in SI is to_si x the sum of the
    signals' physical values (DBC units)."""

    quantity: str
    message: str
    frame_id: int
    signals: tuple[str, ...]
    unit: str  # as the profile states it (one of UNITS)
    kind: str  # the UNITS family: angle, rate, speed, current, torque
    to_si: float  # sign, unit and (steer angle from the handwheel) 1 / steering ratio
    lsb_si: float  # the finest signal's resolution, in SI
    quality: tuple[str, tuple[int, ...]] | None  # signal, the values that mean valid
    from_handwheel: bool = False


@dataclass(frozen=True)
class MessageSpec:
    name: str
    frame_id: int
    length: int
    cycle_s: float
    protection: Protection


@dataclass(frozen=True)
class Profile:
    name: str
    path: Path
    dbc_paths: tuple[Path, ...]
    db: cantools.database.can.Database
    channel: str | None
    vehicle_path: Path
    step_s: float
    quantities: dict[str, Mapped]
    messages: dict[str, MessageSpec]  # the messages the quantities come in
    outputs: dict[str, int]  # our messages' IDs on this bus, by name (OUTPUT_IDS)
    fingerprint: str  # sha256 of the profile, its DBCs and its vehicle file: what a calibration was made for
    auth: InputAuth | None = None  # the secured inputs ([auth], sbw_can.bus.secured_inputs)

    def layout(self) -> Layout:
        """The vehicle's bus compiled: its input messages and our outputs (profile_layout)."""
        from sbw_can.bus.profile_layout import profile_layout

        return profile_layout(self)

    @property
    def is_default(self) -> bool:
        """Whether this is today's contract, the bundled profile (same bytes, same DBC, same
        vehicle): the one the monitor engine diagnoses with."""
        return self.fingerprint == load_profile().fingerprint

    @property
    def speed_signal(self) -> tuple[str, str, float]:
        """Where the vehicle's speed is, for the supervisor: message, signal, factor to m/s."""
        v = self.quantities["speed"]
        return v.message, v.signals[0], v.to_si

    @property
    def missing(self) -> tuple[str, ...]:
        """The optional quantities the vehicle does not have on its bus (not the driver's
        torque: a steer-by-wire car has no column; the vehicle file says which it is)."""
        return tuple(q for q in QUANTITIES if q not in self.quantities and q != "driver_torque")

    def summary(self) -> dict[str, Any]:
        """The resolved profile, for `sbw-can profile` and --json outputs."""
        return {
            "name": self.name,
            "dbc": [str(p) for p in self.dbc_paths],
            "channel": self.channel,
            "vehicle": str(self.vehicle_path),
            "step_s": self.step_s,
            "quantities": {
                q: {
                    "message": m.message,
                    "id": f"0x{m.frame_id:03X}",
                    "signals": list(m.signals),
                    "unit": m.unit,
                    "to_si": m.to_si,
                    "lsb_si": m.lsb_si,
                    "quality": None
                    if m.quality is None
                    else {"signal": m.quality[0], "valid": list(m.quality[1])},
                    "from_handwheel": m.from_handwheel,
                }
                for q, m in self.quantities.items()
            },
            "missing": list(self.missing),
            "messages": {
                n: {"id": f"0x{s.frame_id:03X}", "cycle_s": s.cycle_s, "protection": s.protection.name}
                for n, s in self.messages.items()
            },
            "outputs": {n: f"0x{i:03X}" for n, i in self.outputs.items()},
            "auth": None if self.auth is None else self.auth.summary(),
            "fingerprint": self.fingerprint,
        }


def bundled_profile() -> Path:
    """The default profile: today's contract, dbc/sbw.dbc (profiles/sbw.toml)."""
    return Path(str(resources.files("sbw_can").joinpath("data", "sbw.toml")))


def _resolve(base: Path, name: str) -> Path:
    """A file a profile names: absolute, or relative to the profile's directory (taken
    with its symlinks resolved), else a bundled data file of that name."""
    p = Path(os.path.expanduser(name))
    if p.is_absolute():
        return p
    here = Path(os.path.normpath(base.resolve().parent / p))
    if here.exists():
        return here
    bundled = Path(str(resources.files("sbw_can").joinpath("data", p.name)))
    return bundled if bundled.exists() else here


def _unit(text: str) -> str | None:
    """A DBC's unit string as one of UNITS' names (None: not a unit of ours)."""
    return SPELLINGS.get(text.strip().lower())


def load_profile(path: Path | str | None = None) -> Profile:
    """Read and check a profile (default: the bundled sbw profile). ProfileError lists
    every problem: unknown keys, a DBC that does not load, unknown messages or signals,
    units that do not fit the quantity or the DBC, missing quantities, protections whose
    fields the DBC does not carry where they must be, missing cycles."""
    path = Path(path) if path is not None else bundled_profile()
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ProfileError(f"profile {path}: cannot read it: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"profile {path}: not TOML: {exc}") from exc
    problems: list[str] = []
    out = _Builder(path, raw, problems).build()
    if problems:
        lines = "\n".join(f"  - {p}" for p in problems)
        raise ProfileError(f"profile {path}: {len(problems)} problem(s):\n{lines}")
    assert out is not None
    return out


class _Builder:
    """One pass over a profile's tables, noting every problem instead of stopping."""

    def __init__(self, path: Path, raw: dict[str, Any], problems: list[str]) -> None:
        self.path, self.raw, self.problems = path, raw, problems

    def bad(self, text: str) -> None:
        self.problems.append(text)

    def unknown_keys(self, table: dict[str, Any], allowed: set[str], where: str) -> None:
        for k in sorted(set(table) - allowed):
            self.bad(f"{where}: unknown key {k!r} (known: {', '.join(sorted(allowed))})")

    def build(self) -> Profile | None:
        raw = self.raw
        self.unknown_keys(raw, TOP_KEYS, "top level")
        db, dbc_paths = self.load_dbc(raw.get("dbc"))
        step_s = raw.get("step_s", 0.005)
        if not isinstance(step_s, int | float) or not 0 < step_s <= 0.1:
            self.bad(f"step_s = {step_s!r}: a step in seconds, 0 < step_s <= 0.1")
            step_s = 0.005
        vehicle = _resolve(self.path, str(raw.get("vehicle", "corvette_c5.toml")))
        if not vehicle.exists():
            self.bad(f"vehicle = {raw.get('vehicle')!r}: no such parameter file ({vehicle})")
        channel = raw.get("channel")
        if channel is not None and not isinstance(channel, str):
            self.bad(f"channel = {channel!r}: a bus name such as 'can0'")
        quantities: dict[str, Mapped] = {}
        if db is not None:
            # the handwheel first: a steer angle may be taken from it
            for q in ("handwheel", *(q for q in QUANTITIES if q != "handwheel")):
                m = self.quantity(db, q, raw, quantities)
                if m is not None:
                    quantities[q] = m
            quantities = {q: quantities[q] for q in QUANTITIES if q in quantities}
        messages = self.messages(db, quantities) if db is not None else {}
        outputs = self.output(db)
        auth = input_auth(db, raw.get("auth"), messages, self.problems) if db is not None else None
        if self.problems or db is None:
            return None
        h = hashlib.sha256(self.path.read_bytes())
        for p in (*dbc_paths, vehicle):  # what a calibration made for this profile stands on
            h.update(p.read_bytes())
        return Profile(
            str(raw.get("name", self.path.stem)), self.path, dbc_paths, db, channel, vehicle,
            float(step_s), quantities, messages, outputs, h.hexdigest(), auth,
        )  # fmt: skip

    def load_dbc(self, entry: Any) -> tuple[Any, tuple[Path, ...]]:
        import cantools.database

        names = [entry] if isinstance(entry, str) else entry
        if not names or not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            self.bad("dbc: the DBC file, or a list of them, is required")
            return None, ()
        paths = tuple(_resolve(self.path, n) for n in names)
        db = cantools.database.can.Database(strict=False)
        ok = True
        for p in paths:
            try:
                db.add_dbc_file(str(p))
            except FileNotFoundError:
                self.bad(f"dbc {p}: no such file")
                ok = False
            except Exception as exc:  # cantools raises many kinds on a bad file
                self.bad(f"dbc {p}: does not load: {exc}")
                ok = False
        seen: dict[int, str] = {}
        for msg in db.messages:
            if msg.frame_id in seen and seen[msg.frame_id] != msg.name:
                self.bad(f"dbc: frame ID 0x{msg.frame_id:X} is both {seen[msg.frame_id]} and {msg.name}")
            seen[msg.frame_id] = msg.name
        return (db if ok else None), paths

    def quantity(self, db: Any, q: str, raw: dict[str, Any], done: dict[str, Mapped]) -> Mapped | None:
        spec, table = QUANTITIES[q], raw.get(q)
        where = f"[{q}]"
        if table is None:
            if spec.required:
                self.bad(f"{where}: missing: the {spec.what} is required")
            return None
        if not isinstance(table, dict):
            self.bad(f"{where}: a table is expected")
            return None
        self.unknown_keys(table, QUANTITY_KEYS, where)
        if table.get("from") is not None:
            return self.from_handwheel(q, table, raw, done.get("handwheel"))
        msg_name, signals = table.get("message"), table.get("signal")
        signals = [signals] if isinstance(signals, str) else signals
        try:
            msg = db.get_message_by_name(msg_name)
        except (KeyError, TypeError):
            self.bad(f"{where}: message {msg_name!r} is not in the DBC")
            return None
        if not isinstance(signals, list) or not signals or not all(isinstance(s, str) for s in signals):
            self.bad(f"{where}: signal: a signal name, or a list of them to sum")
            return None
        sigs = []
        for s in signals:
            try:
                sigs.append(msg.get_signal_by_name(s))
            except KeyError:
                self.bad(f"{where}: {msg_name} has no signal {s!r}")
        unit = table.get("unit")
        kind = next((k for k in spec.kinds if unit in UNITS[k]), None) if isinstance(unit, str) else None
        if kind is None:
            allowed = ", ".join(u for k in spec.kinds for u in UNITS[k])
            self.bad(f"{where}: unit {unit!r}: the {spec.what} comes in one of {allowed}")
        sign = table.get("sign", 1)
        if sign not in (1, -1):
            self.bad(f"{where}: sign = {sign!r}: +1 or -1 (ISO 8855: left turns and yaw positive)")
            sign = 1
        for s in sigs:
            dbc_unit = (s.unit or "").strip()
            if dbc_unit and kind is not None and _unit(dbc_unit) != unit:
                self.bad(
                    f"{where}: unit mismatch: the profile says {unit!r}, the DBC's {s.name} {dbc_unit!r}"
                )
        quality = self.quality(msg, table.get("quality"), where)
        if len(sigs) != len(signals) or kind is None:
            return None
        to_si = sign * UNITS[kind][unit]
        lsb = min(abs(float(s.scale)) for s in sigs) * abs(to_si)
        return Mapped(q, msg.name, msg.frame_id, tuple(signals), unit, kind, to_si, lsb, quality)

    def from_handwheel(
        self, q: str, table: dict[str, Any], raw: dict[str, Any], hw: Mapped | None
    ) -> Mapped | None:
        where = f"[{q}]"
        if q != "steer_angle" or table.get("from") != "handwheel":
            self.bad(f"{where}: from = {table.get('from')!r}: only the steer angle may come from 'handwheel'")
            return None
        extra = set(table) - {"from", "steering_ratio"}
        if extra:
            self.bad(f"{where}: with from = 'handwheel' only steering_ratio is given, not {sorted(extra)}")
        ratio = table.get("steering_ratio")
        if not isinstance(ratio, int | float) or not 1 <= ratio <= 50:
            self.bad(f"{where}: steering_ratio = {ratio!r}: handwheel over road-wheel angle, 1..50")
            return None
        if not isinstance(raw.get("handwheel"), dict):
            self.bad(f"{where}: from = 'handwheel' needs a [handwheel] table")
            return None
        if hw is None:
            return None  # the [handwheel] table's own problems are noted under it
        return Mapped(
            q, hw.message, hw.frame_id, hw.signals, hw.unit, hw.kind, hw.to_si / ratio, hw.lsb_si / ratio,
            hw.quality, from_handwheel=True,
        )  # fmt: skip

    def quality(self, msg: Any, entry: Any, where: str) -> tuple[str, tuple[int, ...]] | None:
        if entry is None:
            return None
        if not isinstance(entry, dict) or set(entry) != {"signal", "valid"}:
            self.bad(f"{where}: quality = {{ signal = NAME, valid = [values] }}")
            return None
        try:
            msg.get_signal_by_name(entry["signal"])
        except KeyError:
            self.bad(f"{where}: quality signal {entry['signal']!r} is not in {msg.name}")
            return None
        valid = entry["valid"]
        if not isinstance(valid, list) or not valid or not all(isinstance(v, int) for v in valid):
            self.bad(f"{where}: quality valid = {valid!r}: a list of the raw values that mean valid")
            return None
        return entry["signal"], tuple(valid)

    def messages(self, db: Any, quantities: dict[str, Mapped]) -> dict[str, MessageSpec]:
        tables = self.raw.get("messages", {})
        if not isinstance(tables, dict):
            self.bad("[messages]: a table of message names is expected")
            tables = {}
        used = sorted({m.message for m in quantities.values()})
        for name in sorted(set(tables) - set(used)):
            self.bad(f"[messages.{name}]: no quantity is read from it")
        out = {}
        for name in used:
            msg = db.get_message_by_name(name)
            where = f"[messages.{name}]"
            t = tables.get(name, {})
            self.unknown_keys(t, MESSAGE_KEYS, where)
            prot = self.protection(msg, t, where)
            cycle_ms = t.get("cycle_ms", msg.cycle_time)
            if not isinstance(cycle_ms, int | float) or not cycle_ms > 0:
                self.bad(f"{where}: no cycle: the DBC has no GenMsgCycleTime for it; give cycle_ms")
                cycle_ms = math.nan
            if prot is not None:
                out[name] = MessageSpec(name, msg.frame_id, msg.length, cycle_ms / 1000.0, prot)
        return out

    def protection(self, msg: Any, t: dict[str, Any], where: str) -> Protection | None:
        prot, problems = protection_of(msg, t, where)
        self.problems.extend(problems)
        return prot

    def output(self, db: Any) -> dict[str, int]:
        """Our messages' IDs (name -> ID): the defaults, moved by [output] keys."""
        t = self.raw.get("output", {})
        self.unknown_keys(t, OUTPUT_KEYS, "[output]")
        ids: dict[str, int] = {}
        for key, (name, default) in OUTPUT_IDS.items():
            v = t.get(key, default)
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v < 0x800:
                self.bad(f"[output] {key} = {v!r}: an 11-bit frame ID")
                v = default
            try:
                other = db.get_message_by_frame_id(v).name if db is not None else name
            except KeyError:
                other = name
            if other != name:
                self.bad(f"[output] {key} 0x{v:03X} is the vehicle's {other}: name a free ID")
            ids[name] = v
        for v in sorted(set(ids.values())):
            same = [n for n, i in ids.items() if i == v]
            if len(same) > 1:
                self.bad(f"[output]: {' and '.join(same)} are on one ID 0x{v:03X}")
        return ids
