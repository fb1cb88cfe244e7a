"""The logs a fleet command reads: files, directories (searched recursively) and globs."""

from __future__ import annotations

import glob
from pathlib import Path

# What a directory's logs are called: candump -l (also gzipped) and python-can's formats
LOG_SUFFIXES = (".log", ".candump", ".asc", ".blf", ".trc")


def is_log(path: Path) -> bool:
    name = path.name.lower().removesuffix(".gz")
    return name.endswith(LOG_SUFFIXES)


def expand(inputs: list[str]) -> list[Path]:
    """Every log the inputs name, sorted by path, each once. A directory gives the logs
    below it; a pattern (*, ?, [) its matches; a file itself, whatever its name. Raises
    ValueError for an input that names nothing, listing every such input."""
    found: set[Path] = set()
    missing = []
    for text in inputs:
        p = Path(text)
        if any(c in text for c in "*?["):
            hits = [Path(h) for h in glob.glob(text, recursive=True)]
            matched = [h for h in hits if h.is_file()] + [
                q for h in hits if h.is_dir() for q in h.rglob("*") if q.is_file() and is_log(q)
            ]
        elif p.is_dir():
            matched = [q for q in p.rglob("*") if q.is_file() and is_log(q)]
        elif p.is_file():
            matched = [p]
        else:
            matched = []
        if not matched:
            missing.append(text)
        found.update(q.resolve() for q in matched)
    if missing:
        raise ValueError(f"no log in {', '.join(repr(m) for m in missing)}")
    return sorted(found)
