"""pytest plugin (`-p sbw_can._pytest_tmp` in pyproject.toml): temporary files on a local
file system.

pytest's default capture keeps test output in unlinked temporary files. In the
`vcan-vm` guest that runs the SocketCAN tests, /tmp is the host's, over 9p, which cannot
truncate an unlinked file, and pytest fails before it collects anything. Loaded before
capturing starts, this points `tempfile` at the guest's tmpfs in that case only.
"""

from __future__ import annotations

import os
import tempfile


def _fs_type(path: str) -> str:
    """File system type of the mount that holds `path` (Linux /proc/mounts), '' if unknown."""
    try:
        with open("/proc/mounts") as f:
            mounts = [line.split()[1:3] for line in f]
    except OSError:
        return ""
    path = os.path.realpath(path)
    best, kind = "", ""
    for point, fstype in mounts:
        if (path == point or path.startswith(point.rstrip("/") + "/")) and len(point) > len(best):
            best, kind = point, fstype
    return kind


if _fs_type(tempfile.gettempdir()) == "9p" and os.path.isdir("/dev/shm") and _fs_type("/dev/shm") == "tmpfs":
    tempfile.tempdir = "/dev/shm"
