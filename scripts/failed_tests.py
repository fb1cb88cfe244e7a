"""The pytest node ids of the failed and erred tests in a JUnit XML file, one per line
(.ci/run reruns them in a fresh guest boot). Exit 1 when the file is missing or unreadable."""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET


def failed(path: str) -> list[str]:
    """`tests/test_x.py::test_y` for each testcase with a <failure> or <error>."""
    ids = []
    for case in ET.parse(path).getroot().iter("testcase"):
        if case.find("failure") is not None or case.find("error") is not None:
            module = case.get("classname", "").replace(".", "/")
            ids.append(f"{module}.py::{case.get('name')}")
    return ids


if __name__ == "__main__":
    try:
        print("\n".join(failed(sys.argv[1])))
    except (OSError, ET.ParseError, IndexError):
        sys.exit(1)
