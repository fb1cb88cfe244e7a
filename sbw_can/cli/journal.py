"""Log lines for journald: a syslog priority at the start of each line (sd-daemon(3)), when
stderr is the journal's stream (systemd names it in JOURNAL_STREAM as device:inode)."""

from __future__ import annotations

import logging
import os
from typing import TextIO

# Python's levels as syslog priorities: crit 2, err 3, warning 4, info 6, debug 7
PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


def to_journal(stream: TextIO) -> bool:
    """Whether `stream` is the one systemd connected to the journal: JOURNAL_STREAM's
    device and inode are the stream's (a redirect in the unit or by hand makes it not)."""
    dev, _, ino = os.environ.get("JOURNAL_STREAM", "").partition(":")
    if not (dev.isdigit() and ino.isdigit()):
        return False
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (int(dev), int(ino))


class JournalFormatter(logging.Formatter):
    """Every line of a record (a traceback's too) led by the record's priority, so that
    journald gives a multi-line error its level on every line."""

    def format(self, record: logging.LogRecord) -> str:
        level = max((lv for lv in PRIORITY if lv <= record.levelno), default=logging.DEBUG)
        prefix = f"<{PRIORITY[level]}>"
        return "\n".join(prefix + line for line in super().format(record).splitlines())
