"""Firmware model of the steer-by-wire diagnostic core: calibration in, one fixed step.

Nothing here imports can, cantools, sockets or scipy: `sbw_can` imports this
package, never the reverse. The enums load without numba; the core (and numba) loads
on first use of a name from it, so a program that only reads diagnoses starts fast.
"""

from firmware_model.enums import Diagnosis, Status

__all__ = ["Calibration", "Diagnosis", "State", "Status", "Trace", "reset", "run", "step"]
# name -> the module that defines it, loaded on first use (the core loads numba)
_HOMES = {"Calibration": "calibration", "State": "core", "Trace": "batch", "reset": "core", "run": "batch"}
_HOMES |= {"step": "core", "core": None}


def __getattr__(name: str):
    if name in _HOMES:
        import importlib

        core = importlib.import_module(f"firmware_model.{_HOMES[name] or name}")
        return core if _HOMES[name] is None else getattr(core, name)
    raise AttributeError(f"module 'firmware_model' has no attribute {name!r}")
