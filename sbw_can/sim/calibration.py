"""The calibration the programs run with: designed once, then loaded from a disk cache.

Designing takes scipy and about half a second here (much longer on a slow target);
the result depends only on the vehicle file, the design settings and the design code,
so it is cached under a hash of those (`$SBW_CAN_CACHE_DIR`, else
`$XDG_CACHE_HOME/sbw-can`, else `~/.cache/sbw-can`). An unwritable cache is skipped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from importlib import resources
from pathlib import Path

from firmware_model.core import Calibration

log = logging.getLogger("sbw_can.sim.calibration")
_MEMO: dict[str | None, Calibration] = {}


def cache_dir() -> Path:
    if os.environ.get("SBW_CAN_CACHE_DIR"):
        return Path(os.environ["SBW_CAN_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sbw-can"


def source_hash(*modules: str, data: tuple[str, ...] = ()) -> str:
    """sha256 of package files: modules of sbw_can/firmware_model and files of sbw_can/data."""
    h = hashlib.sha256()
    for mod in modules:
        pkg, name = mod.rsplit(".", 1)
        h.update(resources.files(pkg).joinpath(f"{name}.py").read_bytes())
    for name in data:
        h.update(resources.files("sbw_can").joinpath("data", name).read_bytes())
    return h.hexdigest()[:20]


def _key(variant: str | None) -> str:
    files = source_hash(
        "sbw_can.sim.design",
        "sbw_can.sim.model",
        "sbw_can.sim.params",
        "firmware_model.core",
        data=("corvette_c5.toml", "calibration.toml"),
    )
    return f"calibration-{variant or 'default'}-{files}.json"


def _from_json(raw: dict) -> Calibration:
    fields = {}
    for f in dataclasses.fields(Calibration):
        v = raw[f.name]
        if f.name in ("obs1", "obs2"):
            v = tuple(tuple(float(x) for x in row) for row in v)
        elif isinstance(v, list):
            v = tuple(v)
        fields[f.name] = v
    return Calibration(**fields)


def default_calibration(variant: str | None = None) -> Calibration:
    """The calibration of the bundled vehicle and settings (variant: calibration.toml's)."""
    if variant in _MEMO:
        return _MEMO[variant]
    path = cache_dir() / _key(variant)
    cal = None
    try:
        cal = _from_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    if cal is None:
        from sbw_can.sim.design import choice_from_settings, design
        from sbw_can.sim.params import load_settings, load_vehicle

        cal = design(load_vehicle(), choice_from_settings(load_settings(), variant))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps(dataclasses.asdict(cal)))
            tmp.replace(path)
        except OSError as exc:
            log.debug("calibration cache not written: %s", exc)
    _MEMO[variant] = cal
    return cal
