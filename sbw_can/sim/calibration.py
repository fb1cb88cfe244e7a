"""The calibration the programs run with: designed once, then loaded from a disk cache.

Designing takes scipy and about half a second here (much longer on a slow target);
the result depends only on the vehicle file, the design settings and the design code,
so it is cached under a hash of those (`sbw_can._cache`).
"""

from __future__ import annotations

import dataclasses
import json

from firmware_model.calibration import Calibration
from sbw_can._cache import cache_dir, source_hash, store

_MEMO: dict[str | None, Calibration] = {}


def _key(variant: str | None) -> str:
    files = source_hash(
        "sbw_can.sim.design",
        "sbw_can.sim.model",
        "sbw_can.sim.params",
        "firmware_model.core",
        "firmware_model.calibration",
        "firmware_model.layout",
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
        text = json.dumps(dataclasses.asdict(cal))
        store(path, lambda tmp: tmp.write_text(text))
    _MEMO[variant] = cal
    return cal
