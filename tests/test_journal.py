"""Log lines for journald (issue 15, part 5): under systemd, whose JOURNAL_STREAM names the
stream stderr is, each line starts with its syslog priority (sd-daemon(3)): `<3>` error,
`<4>` warning, `<6>` info, `<7>` debug; anywhere else the lines stay stamped and levelled."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

SBW = [sys.executable, "-m", "sbw_can"]
LOGS = """
import argparse, logging
from sbw_can.cli import setup_logging
setup_logging(argparse.Namespace(verbose=True))
log = logging.getLogger("sbw_can.test")
log.debug("d"); log.info("i"); log.warning("w"); log.error("e1\\ne2"); log.critical("c")
"""


def _run(tmp_path, journal: str | None) -> list[str]:
    path = tmp_path / "stderr"
    with open(path, "w") as err:
        st = os.fstat(err.fileno())
        value = {"here": f"{st.st_dev}:{st.st_ino}", "elsewhere": f"{st.st_dev}:{st.st_ino + 1}"}.get(
            journal or ""
        )
        env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"} | (
            {"JOURNAL_STREAM": value} if value else {}
        )
        subprocess.run([sys.executable, "-c", LOGS], stderr=err, env=env, check=True, timeout=60)
    return path.read_text().splitlines()


def test_under_the_journal_every_line_carries_its_priority(tmp_path):
    lines = _run(tmp_path, "here")
    assert lines == [
        "<7>sbw_can.test: d",
        "<6>sbw_can.test: i",
        "<4>sbw_can.test: w",
        "<3>sbw_can.test: e1",
        "<3>e2",  # the second line of a record keeps the record's priority
        "<2>sbw_can.test: c",
    ]


def test_elsewhere_the_lines_are_stamped_and_levelled(tmp_path):
    for where in (None, "elsewhere"):  # no JOURNAL_STREAM, or one naming another stream
        lines = _run(tmp_path, where)
        assert lines[0].endswith("sbw_can.test DEBUG d") and not lines[0].startswith("<")
        assert lines[2].endswith("sbw_can.test WARNING w")


def test_the_monitor_logs_its_transitions_with_priorities_for_journald(tmp_path):
    """The daemon as systemd starts it (stderr the journal's stream): its start-up lines
    at info, with no stamp of its own."""
    path = tmp_path / "stderr"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify.sock"))
    sock.settimeout(60.0)
    with open(path, "w") as err:
        st = os.fstat(err.fileno())
        env = {
            **os.environ,
            "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}",
            "NOTIFY_SOCKET": str(tmp_path / "notify.sock"),
        }
        mon = subprocess.Popen([*SBW, "monitor", "-i", "virtual", "-c", "journal-test"], stderr=err, env=env)
        try:
            assert sock.recv(64) == b"READY=1"
        finally:
            mon.terminate()
            mon.wait(timeout=30)
    lines = path.read_text().splitlines()
    assert lines and all(line.startswith(("<6>", "<4>", "<3>")) for line in lines), lines
    assert any(line.startswith("<6>sbw_can.diag.daemon: monitoring ") for line in lines), lines
    assert lines[-1].startswith("<6>sbw_can.diag.daemon: stopped after")
