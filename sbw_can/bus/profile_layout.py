"""A vehicle profile's bus compiled: what the monitor, the supervisor and the emulator see of it.

The profile's input messages with their protections and cycles (the profile's where the
DBC has none), and our output messages in dbc/sbw.dbc's layout on the
IDs the profile names, in one `sbw_can.bus.wire.Layout`. For today's contract it is the
bundled DBC's compiled layout, array for array.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

from sbw_can.bus import wire
from sbw_can.bus.contract import load_contract
from sbw_can.bus.protection import Protection
from sbw_can.bus.wire import Layout

if TYPE_CHECKING:
    from sbw_can.bus.profile import Profile

# Our own frames, in dbc/sbw.dbc's layout: E2E Profile 1 but for the sync frames, whose
# freshness and MAC are their protection (sbw_can.bus.secoc)
E2E_OUTPUTS = ("DIAG_FaultStatus", "SUP_State", "DIAG_Residuals")
SYNC_OUTPUTS = ("DIAG_FreshnessSync", "SUP_FreshnessSync")


def profile_layout(profile: Profile) -> Layout:
    """The profile's input messages with their protections, and our output messages
    (dbc/sbw.dbc's layout) on the IDs the profile names, in one layout: the
    monitor's and the supervisor's for this vehicle."""
    out_ids = profile.outputs
    msgs = [m for m in profile.db.messages if m.name in profile.messages or out_ids.get(m.name) == m.frame_id]
    for name, frame_id in out_ids.items():
        if not any(m.name == name for m in msgs):
            msg = copy.deepcopy(load_contract().message(name))
            msg.frame_id = frame_id
            msgs.append(msg)
    prot = {n: s.protection for n, s in profile.messages.items()}
    prot.update((n, Protection("e2e-p01", "Counter", "CRC")) for n in E2E_OUTPUTS)
    prot.update((n, Protection("none")) for n in SYNC_OUTPUTS)
    lay = wire.compile_messages(msgs, prot)
    for n, spec in profile.messages.items():  # the profile's cycle where the DBC has none
        lay.msg_f[lay.index(n)] = (spec.cycle_s, wire.TIMEOUT_CYCLES * spec.cycle_s)
    # one status frame per step: the supervisor's silence limit counts in them
    for name in ("DIAG_FaultStatus", "DIAG_Residuals"):
        lay.msg_f[lay.index(name)] = (profile.step_s, wire.TIMEOUT_CYCLES * profile.step_s)
    return lay
