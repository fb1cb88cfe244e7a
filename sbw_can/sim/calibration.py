"""The calibration the programs run with: designed once, then loaded from a disk cache.

Designing takes scipy and about half a second here (much longer on a slow target);
the result depends only on the vehicle file, the design settings and the design code,
so it is cached under a hash of those (`sbw_can._cache`).

The design settings are the bundled calibration.toml, or the file `$SBW_CAN_SETTINGS`
names (one that `sbw-can thresholds --write` made, for instance): every program that
takes a calibration reads it, the daemons too.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from firmware_model.calibration import Calibration
from sbw_can._cache import cache_dir, source_hash, store

SETTINGS_ENV = "SBW_CAN_SETTINGS"
_MEMO: dict[tuple[str | None, Path | None, Path | None, float | None], Calibration] = {}


def settings_path() -> Path | None:
    """The design settings file named by $SBW_CAN_SETTINGS; None: the bundled calibration.toml."""
    named = os.environ.get(SETTINGS_ENV)
    return Path(named) if named else None


def user_settings_path() -> Path:
    """Where `sbw-can thresholds --write` writes by default: $XDG_CONFIG_HOME/sbw-can/calibration.toml
    (~/.config when unset)."""
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / "sbw-can" / "calibration.toml"


def _key(variant: str | None, settings: bytes) -> str:
    files = source_hash(
        "sbw_can.sim.design",
        "sbw_can.sim.model",
        "sbw_can.sim.params",
        "firmware_model.core",
        "firmware_model.calibration",
        "firmware_model.layout",
        data=("corvette_c5.toml", "calibration.toml"),
        extra=settings,
    )
    return f"calibration-{variant or 'default'}-{files}.json"


def _from_json(raw: dict) -> Calibration:
    fields = {}
    for f in dataclasses.fields(Calibration):
        v = raw[f.name]
        if f.name in ("obs1", "obs2", "obs3", "bicycle", "cusum_ar"):
            v = tuple(tuple(float(x) for x in row) for row in v)
        elif isinstance(v, list):
            v = tuple(v)
        fields[f.name] = v
    return Calibration(**fields)


def default_calibration(
    variant: str | None = None, vehicle: Path | None = None, T_s_s: float | None = None
) -> Calibration:
    """The calibration of a vehicle file (None: the bundled one) and the settings
    (`settings_path`; variant: one of the settings file's), at step T_s_s (None: the
    settings'; a vehicle profile's step otherwise). Raises ValueError when a named
    settings or vehicle file is unreadable."""
    settings = settings_path()
    memo = (variant, settings, vehicle, T_s_s)
    if memo in _MEMO:
        return _MEMO[memo]
    try:
        text = b"" if settings is None else settings.read_bytes()
        if vehicle is not None or T_s_s is not None:  # the bundled case keeps its key
            text += (b"" if vehicle is None else vehicle.read_bytes()) + repr(T_s_s).encode()
    except OSError as exc:
        raise ValueError(f"cannot read {exc.filename}: {exc.strerror or exc}") from exc
    path = cache_dir() / _key(variant, text)
    cal = None
    try:
        cal = _from_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    if cal is None:
        from sbw_can.sim.design import choice_from_settings, design
        from sbw_can.sim.params import load_settings, load_vehicle

        choice = choice_from_settings(load_settings(settings), variant)
        if T_s_s is not None:
            choice = dataclasses.replace(choice, T_s_s=T_s_s)
        cal = design(load_vehicle(vehicle), choice)
        raw = json.dumps(dataclasses.asdict(cal))
        store(path, lambda tmp: tmp.write_text(raw))
    _MEMO[memo] = cal
    return cal
