"""A cached kernel whose compiled-in constant lives in another file is recompiled when that
file changes (numba alone keys its cache by the kernel's own file and would load stale code)."""

import subprocess
import sys
import textwrap


def run(tmp_path) -> str:
    code = "import kern; print(kern.f())"
    return subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True
    ).stdout.strip()


def write(tmp_path, with_guard: bool, value: int) -> None:
    (tmp_path / "const.py").write_text(f"K = {value}\n")
    guard = "flush_stale(globals(), [Path(__file__).parent / 'const.py'])" if with_guard else ""
    (tmp_path / "kern.py").write_text(
        textwrap.dedent(f"""
        from pathlib import Path
        from numba import njit
        from firmware_model.kernel_cache import flush_stale
        from const import K

        @njit(cache=True)
        def f():
            return K

        {guard}
        """)
    )


def test_numba_alone_loads_stale_code(tmp_path):
    """The hazard itself: only const.py changes, and the cached kernel still returns 1."""
    write(tmp_path, with_guard=False, value=1)
    assert run(tmp_path) == "1"
    (tmp_path / "const.py").write_text("K = 2\n")
    assert run(tmp_path) == "1"


def test_flush_stale_recompiles_when_a_dependency_changes(tmp_path):
    write(tmp_path, with_guard=True, value=1)
    assert run(tmp_path) == "1"
    assert run(tmp_path) == "1"  # from the cache
    (tmp_path / "const.py").write_text("K = 2\n")
    assert run(tmp_path) == "2"
