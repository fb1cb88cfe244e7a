"""Long fuzz campaigns with counts (issue 15, part 3): the candump parser, the receiver's
codec and the monitor engine's frame path on random and mutated input, each against an
independent reference. Prints, per campaign, the inputs tried, crashes (an exception out
of the code under test: must be 0) and divergences from the reference (must be 0).

- parser: random and corrupted candump lines (tests/candump_reference.py) through the
  compiled CandumpReader, against candump's line as a regular expression with Python's
  float(): the same frames to the bit, the same malformed and other-bus lines.
- codec: frames of the contract's input messages, encoded with counters that run, repeat
  and skip, then mutated (bit flips, cut or padded, random bytes), among frames of other
  identifiers, through the compiled Receiver; the reference is the autosar-e2e library's
  Profile 1 check, Profile 1's counter rule (delta 0: REPEATED, 1: OK, else
  WRONG_SEQUENCE, re-synchronised) and cantools' decoding of every good frame.
- engine: the same frames, 1 ms apart, through the monitor engine in blocks: every step
  gives one status row (none skipped) with a valid status and diagnosis, and the
  engine's receiver counts equal the reference's.

Usage: python scripts/fuzz.py [--inputs 1000000] [--seed 1] [--only parser|codec|engine]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ holds the parser's reference

CHUNK = 50_000  # lines or frames per round: small beside memory, large beside per-round cost
INPUTS = ("SBW_Actuator", "SBW_DriverCmd", "ESC_Yaw", "ESC_Speed")
COUNTER_MODULO = 15  # E2E Profile 1's counter runs 0..14


class Tally:
    def __init__(self, name: str) -> None:
        self.name, self.tried, self.crashes, self.divergences = name, 0, 0, 0
        self.examples: list[str] = []
        self.extra: Counter[str] = Counter()
        self.t0 = time.perf_counter()

    def diverged(self, what: str) -> None:
        self.divergences += 1
        if len(self.examples) < 5:
            self.examples.append(what)

    def crashed(self, exc: BaseException) -> None:
        self.crashes += 1
        if len(self.examples) < 5:
            self.examples.append("".join(traceback.format_exception_only(exc)).strip())

    def line(self) -> str:
        s = time.perf_counter() - self.t0
        more = ", ".join(f"{k} {v:,}" for k, v in sorted(self.extra.items()))
        head = f"{self.name:>7s}: {self.tried:>10,} inputs, {self.crashes} crashes"
        return f"{head}, {self.divergences} divergences ({s:.0f} s; {more})"


def parser_campaign(n: int, rng: np.random.Generator) -> Tally:
    from tests.candump_reference import parsed, random_line, reference

    tally = Tally("parser")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.log"
        while tally.tried < n:
            k = min(CHUNK, n - tally.tried)
            text = b"\n".join([b"(1.000000) vcan0 0A0#00", *(random_line(rng) for _ in range(k))]) + b"\n"
            path.write_bytes(text)
            tally.tried += k
            try:
                blocks = {"block_bytes": int(rng.choice([256, 4096, 1 << 20])),
                          "block_frames": int(rng.choice([7, 1000, 1 << 15]))}  # fmt: skip
                got, report = parsed(path, **blocks)
            except Exception as exc:  # counted: the campaign's figure
                tally.crashed(exc)
                continue
            frames, malformed, other = reference(text)
            if got != frames:
                bad = next((i for i, (a, b) in enumerate(zip(got, frames, strict=False)) if a != b), len(got))
                tally.diverged(f"frame {bad}: {got[bad : bad + 1]} against {frames[bad : bad + 1]}")
            if (report.malformed_lines, report.other_bus_frames) != (len(malformed), other):
                mine = f"{report.malformed_lines}/{report.other_bus_frames}"
                tally.diverged(f"malformed/other-bus lines {mine} against {len(malformed)}/{other}")
            tally.extra["frames"] += len(frames)
            tally.extra["malformed lines"] += len(malformed)
    return tally


def random_frames(rng: np.random.Generator, contract, k: int, tx) -> list[tuple[int, bytes, bool]]:
    """(id, data, extended) of k frames: the inputs' encodings (values anywhere in their
    signals' ranges) with running, repeated and skipped counters, a third mutated, among a
    tenth of frames of any identifier. `tx`: the Transmitter whose counters run on."""
    layout = contract.layout
    out = []
    last: dict[str, tuple[int, bytes]] = {}
    for _ in range(k):
        u = rng.random()
        if u < 0.1:
            ext = bool(rng.random() < 0.3)
            arb = int(rng.integers(0, 1 << 29 if ext else 1 << 11))
            out.append((arb, rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8).tobytes(), ext))
            continue
        name = INPUTS[int(rng.integers(0, len(INPUTS)))]
        if name in last and rng.random() < 0.05:
            arb, data = last[name]  # the same frame again
        else:
            m = layout.index(name)
            values = {}
            for s in layout.signal_names[m]:
                sig = contract.message(name).get_signal_by_name(s)
                lo = float(sig.minimum) if sig.minimum is not None else 0.0
                hi = float(sig.maximum) if sig.maximum is not None else 1.0
                values[s] = float(rng.uniform(lo, hi))
            if rng.random() < 0.05:
                tx.encode(name, values)  # a frame lost on the way: the counter skips
            arb, data = tx.encode(name, values)
            last[name] = (arb, data)
        if rng.random() < 0.33:
            b = bytearray(data)
            how = rng.random()
            if how < 0.5:
                for _ in range(int(rng.integers(1, 4))):
                    b[int(rng.integers(0, 8))] ^= 1 << int(rng.integers(0, 8))
            elif how < 0.75:
                b = b[: int(rng.integers(0, 8))] if rng.random() < 0.7 else b + b"\0"
            else:
                b = bytearray(rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
            data = bytes(b)
        out.append((arb, data, False))
    return out


class Reference:
    """Profile 1 by the autosar-e2e library and the counter rule, values by cantools."""

    def __init__(self, contract) -> None:
        from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

        self._check, self._protect, self._mode = e2e_p01_check, e2e_p01_protect, E2E_P01_DATAID_BOTH
        self.db = contract.db
        self.wanted = {contract.message(n).frame_id: n for n in INPUTS}
        self.last: dict[str, int] = {}
        self.counts: Counter[str] = Counter()

    def check(self, arb: int, data: bytes, ext: bool) -> tuple[str | None, dict | None]:
        name = None if ext else self.wanted.get(arb)
        if name is None:
            return None, None
        if len(data) != 8:
            status, values = "WRONG_DLC", None
        elif not (self._check(bytearray(data), arb, data_id_mode=self._mode) or self._crc_right(data, arb)):
            status, values = "WRONG_CRC", None
        else:
            values = self.db.decode_message(name, data, decode_choices=False)
            counter = int(values["Counter"])
            last = self.last.get(name)
            if counter >= COUNTER_MODULO:
                status = "WRONG_SEQUENCE"
            elif last is None:
                status = "OK"
            else:
                delta = (counter - last) % COUNTER_MODULO
                status = "REPEATED" if delta == 0 else "OK" if delta == 1 else "WRONG_SEQUENCE"
            if status != "REPEATED" and counter < COUNTER_MODULO:
                self.last[name] = counter
        self.counts[status] += 1
        return status, values if status == "OK" else None

    def _crc_right(self, data: bytes, arb: int) -> bool:
        """The library's check also fails a frame whose counter is 15 (outside 0..14); its
        own protect on the same bytes says whether the CRC itself is right."""
        again = bytearray(data)
        self._protect(again, arb, data_id_mode=self._mode, increment_counter=False)
        return again[0] == data[0]


def codec_campaign(n: int, rng: np.random.Generator, contract) -> Tally:
    from sbw_can.bus.codec import Receiver, Transmitter

    tally = Tally("codec")
    rx, ref, tx = Receiver(contract.layout, INPUTS), Reference(contract), Transmitter(contract.layout)
    t = 0.0
    while tally.tried < n:
        for arb, data, ext in random_frames(rng, contract, min(CHUNK, n - tally.tried), tx):
            tally.tried += 1
            t += 0.001
            try:
                got = rx.check(t, arb, data, is_extended=ext)
            except Exception as exc:
                tally.crashed(exc)
                continue
            status, values = ref.check(arb, data, ext)
            mine = got.status.value if got.status is not None else None
            if mine != status:
                tally.diverged(f"{arb:03X}#{data.hex()}: {mine} against {status}")
            elif values is not None:
                for s, v in (got.signals or {}).items():
                    if not math.isclose(v, float(values[s]), rel_tol=1e-9, abs_tol=1e-9):
                        tally.diverged(f"{arb:03X}#{data.hex()} {s}: {v} against {values[s]}")
            tally.extra[status or "not an input"] += 1
    return tally


def engine_campaign(n: int, rng: np.random.Generator, contract) -> Tally:
    import firmware_model as fm
    from sbw_can.bus.codec import Transmitter
    from sbw_can.bus.frames import Frames, frame_flags
    from sbw_can.diag.engine import MonitorEngine
    from sbw_can.sim.calibration import default_calibration

    tally = Tally("engine")
    eng, ref = MonitorEngine(default_calibration(), contract.layout), Reference(contract)
    tx = Transmitter(contract.layout)
    statuses, diagnoses = {int(s) for s in fm.Status}, {int(d) for d in fm.Diagnosis}
    fr, t = Frames.empty(CHUNK), 1.0
    steps = 0
    while tally.tried < n:
        block = random_frames(rng, contract, min(CHUNK, n - tally.tried), tx)
        for k, (arb, data, ext) in enumerate(block):
            t += 0.001
            fr.put(k, t, arb, frame_flags(ext, False, False, False), data)
            ref.check(arb, data, ext)
        tally.tried += len(block)
        try:
            for count in eng.feed_block(fr, len(block)):
                for j in range(count):
                    row = eng.row(j)
                    if row.step != steps + j:  # one status row a step, none skipped or repeated
                        tally.diverged(f"status row {steps + j} is step {row.step}")
                    if int(row.status) not in statuses or int(row.diagnosis) not in diagnoses:
                        tally.diverged(f"step {row.step}: status {row.status}, diagnosis {row.diagnosis}")
                steps += count
        except Exception as exc:
            tally.crashed(exc)
    frame_statuses = ("OK", "REPEATED", "WRONG_SEQUENCE", "WRONG_CRC", "WRONG_DLC")
    mine = {k: eng.rx.counts[k] for k in frame_statuses}
    theirs = {k: ref.counts[k] for k in frame_statuses}
    if mine != theirs:
        tally.diverged(f"receiver counts {mine} against {theirs}")
    tally.extra["steps"] = steps
    return tally


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--inputs", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", choices=("parser", "codec", "engine"), default=None)
    args = ap.parse_args()
    from sbw_can.bus.contract import load_contract

    contract = load_contract()
    rng = np.random.default_rng(args.seed)
    runs = {
        "parser": lambda: parser_campaign(args.inputs, rng),
        "codec": lambda: codec_campaign(args.inputs, rng, contract),
        "engine": lambda: engine_campaign(args.inputs, rng, contract),
    }
    failed = False
    for name, run in runs.items():
        if args.only in (None, name):
            tally = run()
            print(tally.line(), flush=True)
            for ex in tally.examples:
                print(f"         {ex}")
            failed |= bool(tally.crashes or tally.divergences)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
