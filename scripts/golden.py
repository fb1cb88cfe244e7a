"""Outputs a refactor must leave byte for byte unchanged, made through the command line only.

Writes into DIR: emulator logs over faults, speeds and manoeuvres; perturbed copies of
them (frames late, a sender clock 500 ppm off, a backlog, stalls, two sessions end to
end, bad lines); the status logs and JSON summaries `sbw-can replay` makes of each (and
of the recordings in tests/data/ and of any --extra log); `sbw-can simulate --json`
outputs. Then a manifest, DIR/MANIFEST, of each file's sha256. Wall-clock figures
(`seconds`, `frames_per_s`) are dropped from the JSON.

Run it with two installs and compare the manifests:
    python scripts/golden.py --sbw-can OLD/bin/sbw-can /tmp/old
    python scripts/golden.py /tmp/new && diff /tmp/old/MANIFEST /tmp/new/MANIFEST
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import random
import shutil
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

T_S = 0.005
EMULATED = {  # name: emulate arguments
    "none-slalom": ["--fault", "none", "--duration", "8", "--seed", "21"],
    "steer-lane": ["--fault", "steer-angle-bias", "--onset", "4", "--duration", "8", "--speed", "15",
                   "--maneuver", "lane-change", "--seed", "3"],
    "yaw-radius": ["--fault", "yaw-rate-bias", "--onset", "3", "--duration", "6", "--speed", "30",
                   "--maneuver", "constant-radius", "--seed", "5"],
    "current-slalom1": ["--fault", "current-sensor-bias", "--onset", "5", "--duration", "8",
                        "--maneuver", "slalom-1hz", "--seed", "7"],
    "motor-straight": ["--fault", "motor-constant-drop", "--onset", "5", "--duration", "8",
                       "--maneuver", "straight", "--seed", "9"],
    "drift-base": ["--fault", "steer-angle-bias", "--onset", "10", "--duration", "12", "--seed", "4"],
}  # fmt: skip
SIMULATED = [
    ["--fault", "none", "--seed", "1"],
    ["--fault", "steer-angle-bias", "--speed", "15", "--maneuver", "lane-change", "--seed", "2"],
    ["--fault", "yaw-rate-bias", "--speed", "30", "--seed", "3", "--variant", "paper"],
    ["--fault", "current-sensor-bias", "--maneuver", "slalom-1hz", "--seed", "4"],
    ["--fault", "motor-constant-drop", "--maneuver", "constant-radius", "--seed", "5", "--mismatch", "0.2"],
]
VOLATILE = ("seconds", "frames_per_s", "plot")


def _stamp_of(line: str) -> float:
    return float(line[1 : line.index(")")])


def restamp(src: Path, dst: Path, stamp: Callable[[float, int], float]) -> Path:
    """Each instant's frames moved to stamp(t, k), k the instant's index; a frame never
    overtakes the one before it (a queue)."""
    k, prev_t, prev_new, out = -1, None, -math.inf, []
    for line in src.read_text().splitlines(keepends=True):
        t = _stamp_of(line)
        if t != prev_t:
            k, prev_t = k + 1, t
        new = max(stamp(t, k), prev_new + 1e-6)
        prev_new = new
        out.append(f"({new:.6f}){line[line.index(')') + 1 :]}")
    dst.write_text("".join(out))
    return dst


def perturb(logs: Path) -> list[Path]:
    """Copies of the emulator logs as a loaded, drifting, stalled or broken bus gives them."""
    rng = random.Random(5)
    n = int(8.0 / T_S) + 1
    late = {k: rng.uniform(2.5e-3, 19.5e-3) for k in range(n) if rng.random() < 0.05}
    jitter = [rng.uniform(0.0, 0.5e-3) for _ in range(n)]
    stalls = [(1.3013, 0.030), (2.1027, 0.060), (3.7031, 0.025), (4.6042, 0.040)]
    made = [
        restamp(logs / "none-slalom.log", logs / "late.log", lambda t, k: t + late.get(k, jitter[k])),
        restamp(logs / "drift-base.log", logs / "drift-plus.log", lambda t, k: 50.0 + t * 1.0005),
        restamp(logs / "drift-base.log", logs / "drift-minus.log", lambda t, k: 50.0 + t * 0.9995),
        restamp(logs / "steer-lane.log", logs / "backlog.log", lambda t, k: max(t, 2.0 + 0.25 * t)),
        restamp(
            logs / "current-slalom1.log",
            logs / "stall.log",
            lambda t, k: next((s + d for s, d in stalls if s <= t < s + d), t),
        ),
    ]
    text = (logs / "yaw-radius.log").read_text()
    (logs / "twice.log").write_text(text + text)
    lines = (logs / "steer-lane.log").read_text().splitlines(keepends=True)
    lines[10:10] = ["garbage that is no frame\n"]
    lines[20:20] = ["(12.5) vcan0 0A0#123\n", "(0.1) can1 0A0#0011223344556677\n"]
    lines[40:40] = ["(0.0001) vcan0 0A0#0011223344556677\n"]
    lines[900:900] = ["(1.5) vcan0 0C0#FF00000000000000\n", "(1.5) vcan0 0A0#00\n"]
    lines.append("(9999.0) vcan0 0C0#0011223344556677\n")
    (logs / "bad.log").write_text("".join(lines))
    return [*made, logs / "twice.log", logs / "bad.log"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path)
    ap.add_argument("--sbw-can", default=shutil.which("sbw-can") or "sbw-can", help="the program to run")
    ap.add_argument("--extra", type=Path, nargs="*", default=[], help="more logs to replay")
    args = ap.parse_args()
    out: Path = args.dir
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)

    def run(*argv: str) -> str:
        p = subprocess.run([args.sbw_can, *argv], capture_output=True, text=True)
        if p.returncode not in (0, 1):
            sys.exit(f"{' '.join(argv)}: exit {p.returncode}\n{p.stderr}")
        return p.stdout

    def clean_json(text: str) -> str:
        d = json.loads(text)
        for key in VOLATILE:
            d.pop(key, None)
        return json.dumps(d, sort_keys=True, indent=1) + "\n"

    with ThreadPoolExecutor(2) as pool:
        list(pool.map(lambda kv: run("emulate", *kv[1], "--output", str(logs / f"{kv[0]}.log")),
                      EMULATED.items()))  # fmt: skip
        recorded = sorted((Path(__file__).resolve().parents[1] / "tests" / "data").glob("*.log"))
        inputs = [logs / f"{name}.log" for name in EMULATED] + perturb(logs) + recorded + list(args.extra)

        def replay(log: Path) -> None:
            status = out / f"replay-{log.stem}.status.log"
            text = run("replay", str(log), "--output", str(status), "--json")
            (out / f"replay-{log.stem}.json").write_text(clean_json(text))

        def simulate(k: int) -> None:
            (out / f"simulate-{k}.json").write_text(clean_json(run("simulate", *SIMULATED[k], "--json")))

        list(pool.map(replay, inputs))
        list(pool.map(simulate, range(len(SIMULATED))))
    files = sorted(p for p in out.rglob("*") if p.is_file() and p.name != "MANIFEST")
    manifest = "".join(f"{hashlib.sha256(p.read_bytes()).hexdigest()}  {p.relative_to(out)}\n" for p in files)
    (out / "MANIFEST").write_text(manifest)
    print(f"{len(files)} files; manifest {out / 'MANIFEST'}")


if __name__ == "__main__":
    main()
