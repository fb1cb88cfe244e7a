"""Firmware model of the steer-by-wire diagnostic core: calibration in, one fixed step.

Nothing here imports can, cantools, sockets or scipy: `sbw_can` imports this
package, never the reverse.
"""

from firmware_model.core import Calibration, Diagnosis, State, Status, Trace, reset, run, step

__all__ = ["Calibration", "Diagnosis", "State", "Status", "Trace", "reset", "run", "step"]
