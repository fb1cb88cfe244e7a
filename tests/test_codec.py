"""E2E Profile 1 codec: protection on send, statuses on receive."""

import textwrap

import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check

from sbw_can.bus.codec import E2EStatus, Receiver, Transmitter


def test_frames_pass_profile1_check_and_carry_the_counter(contract, layout, ids):
    tx = Transmitter(layout)
    for n in range(40):
        arb, data = tx.encode("SBW_Actuator", {"SteerAngle": 1.25, "MotorCurrent": -3.5})
        assert arb == ids.actuator and len(data) == 8
        assert e2e_p01_check(bytearray(data), arb, data_id_mode=E2E_P01_DATAID_BOTH)
        assert data[1] & 0x0F == n % 15  # alive counter 0..14
        # the Data ID protects against masquerading: another ID (here the next) does not check
        assert not e2e_p01_check(bytearray(data), ids.actuator + 1, data_id_mode=E2E_P01_DATAID_BOTH)
    decoded = contract.message("SBW_Actuator").decode(data)
    assert decoded["SteerAngle"] == pytest.approx(1.25) and decoded["MotorCurrent"] == pytest.approx(-3.5)


def test_every_bit_flip_is_caught(layout, ids):
    _, data = Transmitter(layout).encode("ESC_Yaw", {"YawRate": 12.3, "LatAccel": 2.0})
    for byte in range(8):
        for bit in range(8):
            bad = bytearray(data)
            bad[byte] ^= 1 << bit
            assert not e2e_p01_check(bad, ids.yaw, data_id_mode=E2E_P01_DATAID_BOTH), (byte, bit)


def frames(layout, name, n, **signals):
    tx = Transmitter(layout)
    return [tx.encode(name, signals)[1] for _ in range(n)]


def test_receiver_statuses(layout, ids):
    rx = Receiver(layout, ("SBW_Actuator",))
    actuator = ids.actuator
    f = frames(layout, "SBW_Actuator", 9, SteerAngle=2.0, MotorCurrent=1.0)  # counters 0..8
    assert rx.check(0.000, actuator, f[0]).status is E2EStatus.OK
    assert rx.check(0.005, actuator, f[1]).status is E2EStatus.OK
    assert rx.check(0.006, actuator, f[1]).status is E2EStatus.REPEATED
    assert rx.fresh("SBW_Actuator", 0.007) is E2EStatus.OK  # a repeat does not invalidate
    assert rx.check(0.010, actuator, f[2]).status is E2EStatus.OK
    assert rx.check(0.015, actuator, f[4]).status is E2EStatus.WRONG_SEQUENCE  # one frame lost is a gap too
    assert rx.check(0.016, actuator, f[5]).status is E2EStatus.OK  # re-synchronised on 4
    assert rx.check(0.017, actuator, f[7]).status is E2EStatus.WRONG_SEQUENCE
    assert rx.fresh("SBW_Actuator", 0.016) is E2EStatus.WRONG_SEQUENCE
    bad = bytearray(f[0])
    bad[3] ^= 0x10
    assert rx.check(0.020, actuator, bytes(bad)).status is E2EStatus.WRONG_CRC
    assert rx.check(0.025, actuator, f[0][:7]).status is E2EStatus.WRONG_DLC
    assert rx.fresh("SBW_Actuator", 0.026) is E2EStatus.WRONG_DLC
    # the wrong sequence re-synchronised the receiver on counter 7, so counter 8 is in sequence
    assert rx.check(0.030, actuator, f[8]).status is E2EStatus.OK
    assert rx.fresh("SBW_Actuator", 0.031) is E2EStatus.OK
    assert rx.value("SBW_Actuator", "SteerAngle") == pytest.approx(2.0)
    # 10 cycle times (50 ms) without a good frame: NO_NEW_DATA
    assert rx.fresh("SBW_Actuator", 0.030 + 0.050) is E2EStatus.OK
    assert rx.fresh("SBW_Actuator", 0.030 + 0.0501) is E2EStatus.NO_NEW_DATA
    counts = rx.counts
    assert (
        counts["OK"],
        counts["REPEATED"],
        counts["WRONG_SEQUENCE"],
        counts["WRONG_CRC"],
        counts["WRONG_DLC"],
    ) == (5, 1, 2, 1, 1)


def test_foreign_frames_are_counted_never_raised(layout, ids):
    rx = Receiver(layout, ("SBW_Actuator",))
    assert rx.check(0.0, 0x7FF, b"\x00" * 8).name is None
    assert rx.check(0.0, ids.actuator, b"\x00" * 8, is_extended=True).name is None  # extended: not it
    assert rx.check(0.0, ids.diag, b"\x00" * 8).name is None  # not for this receiver
    assert rx.check(0.0, ids.actuator, b"", is_remote=True).status is None
    assert rx.check(0.0, 0, b"", is_error=True).status is None
    assert rx.counts["unknown_id"] == 2 and rx.counts["other_contract_id"] == 1
    assert rx.fresh("SBW_Actuator", 0.0) is E2EStatus.NO_NEW_DATA


def test_constructors_compile_so_the_first_frame_waits_on_no_compiler(tmp_path, layout):
    """On an empty numba cache (a first start), a Receiver and a Transmitter compile their
    kernels when built: the first check, fresh and encode start no compilation. Before, the
    supervisor's first DIAG_FaultStatus frame compiled them for seconds inside its start-up
    window. Building them counts nothing."""
    import os
    import subprocess
    import sys

    code = textwrap.dedent("""
        from numba.core import event
        from sbw_can.bus.codec import Receiver, Transmitter
        from sbw_can.bus.contract import load_contract
        layout = load_contract().layout
        rx, tx = Receiver(layout, ("DIAG_FaultStatus",)), Transmitter(layout)
        compiled = []
        class Count(event.Listener):
            def on_start(self, ev): compiled.append(ev.data["dispatcher"].py_func.__name__)
            def on_end(self, ev): pass
        event.register("numba:compile", Count())
        names = layout.signal_names[layout.index("DIAG_FaultStatus")]
        arb, data = tx.encode("DIAG_FaultStatus", dict.fromkeys(names, 0))
        rx.check(0.0, arb, data)
        rx.fresh("DIAG_FaultStatus", 0.001)
        print(len(compiled), sorted(set(compiled)))
    """)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split()[0] == "0", out.stdout
    rx = Receiver(layout, ("DIAG_FaultStatus",))
    Transmitter(layout)
    assert not rx.counts
