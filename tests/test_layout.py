"""The package's rooms and the one direction of their imports, read from the source.

The monitor side (`diag`) and the vehicle side (`sim`) share nothing but the bus
(`bus`) and the core (`firmware_model`), as the monitor and the vehicle ECUs share
nothing but a DBC; the core imports nothing of the service.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# room -> rooms it must never import (at module level or inside a function)
FORBIDDEN = {
    "firmware_model": ("sbw_can",),
    "sbw_can.bus": ("sbw_can.diag", "sbw_can.sim", "sbw_can.cli", "sbw_can.demo"),
    "sbw_can.diag": ("sbw_can.sim", "sbw_can.cli", "sbw_can.demo"),
    "sbw_can.sim": ("sbw_can.diag", "sbw_can.cli", "sbw_can.demo"),
}
MAX_LINES = 450


def modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in ("firmware_model", "sbw_can"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            out.append((".".join(p for p in rel.parts if p != "__init__"), path))
    return out


def imported(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


@pytest.mark.parametrize("name,path", modules(), ids=[m for m, _ in modules()])
def test_no_import_against_the_direction_of_the_rooms(name, path):
    for room, banned in FORBIDDEN.items():
        if name == room or name.startswith(room + "."):
            wrong = sorted(i for i in imported(path) for b in banned if i == b or i.startswith(b + "."))
            assert not wrong, f"{name} imports {wrong}"


@pytest.mark.parametrize("name,path", modules(), ids=[m for m, _ in modules()])
def test_modules_fit_in_mind(name, path):
    assert len(path.read_text().splitlines()) <= MAX_LINES, name


def test_every_room_is_a_package_that_installs():
    """pyproject.toml lists the packages by hand: each room with an __init__.py is there."""
    text = (ROOT / "pyproject.toml").read_text()
    rooms = [p.parent.relative_to(ROOT) for p in (ROOT / "sbw_can").rglob("__init__.py")]
    for room in rooms:
        assert f'"{".".join(room.parts)}"' in text, room
