"""Fuzzing with counts (issue 15, part 3), the short form CI runs: scripts/fuzz.py's
campaigns on 20,000 inputs each (the script runs 10^6), and the loaders of the files a
user writes (vehicle profile, design settings, vehicle parameters) on mutated copies of
the bundled ones: each either loads or refuses with its own error (ProfileError, a
ValueError naming the problem), never another exception.

The loader fuzzing found, and these tests hold fixed: a list or table as a profile's unit
or signal (TypeError), a table where a setting's number is, a number where its list is,
inf as a count (TypeError, OverflowError), and a sample time or grid of 0 that designed
on into a division by zero or silently into nonsense."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sbw_can.bus.contract import load_contract
from sbw_can.bus.profile import ProfileError, load_profile
from sbw_can.sim.design import choice_from_settings
from sbw_can.sim.params import load_settings, load_vehicle

ROOT = Path(__file__).resolve().parents[1]
SHORT = 20_000
# what a mutated value becomes: wrong kinds, wrong ranges, edge numbers
TOKENS = ('"x"', "-1", "0", "1e309", "nan", "-inf", "[]", "[1, 2]", "true", "{}", '"deg"', "-0.0", "1e-300",
          "[nan, nan]", '["a", 3]', "{ a = 1 }", '""')  # fmt: skip


def _fuzz_script():
    spec = importlib.util.spec_from_file_location("fuzz", ROOT / "scripts" / "fuzz.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("campaign", ["parser", "codec", "engine"])
def test_a_short_campaign_finds_no_crash_and_no_divergence(campaign):
    fuzz = _fuzz_script()
    rng = np.random.default_rng(2026)
    run = {
        "parser": lambda: fuzz.parser_campaign(SHORT, rng),
        "codec": lambda: fuzz.codec_campaign(SHORT, rng, load_contract()),
        "engine": lambda: fuzz.engine_campaign(SHORT, rng, load_contract()),
    }[campaign]
    tally = run()
    assert tally.tried == SHORT
    assert (tally.crashes, tally.divergences) == (0, 0), tally.examples
    if campaign == "codec":  # the mix reaches every verdict the receiver can give
        for status in ("OK", "REPEATED", "WRONG_SEQUENCE", "WRONG_CRC", "WRONG_DLC", "not an input"):
            assert tally.extra[status] > 100, status
    if campaign == "parser":
        assert tally.extra["frames"] > 5000 and tally.extra["malformed lines"] > 5000


def mutations():
    """Up to three edits of a file's lines: delete, duplicate, a value replaced, a character
    inserted."""
    edit = st.tuples(
        st.integers(0, 10_000), st.sampled_from(["delete", "duplicate", "value", "char"]),
        st.sampled_from(TOKENS), st.sampled_from(list('[]="#.,x0{}')), st.integers(0, 200),
    )  # fmt: skip
    return st.lists(edit, min_size=1, max_size=3)


def mutated(text: str, edits) -> str:
    lines = text.splitlines()
    for i, op, token, char, pos in edits:
        i %= len(lines)
        if op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[(i * 7 + 3) % len(lines)])
        elif op == "value" and "=" in lines[i]:
            lines[i] = lines[i].split("=", 1)[0] + "= " + token
        else:
            p = pos % (len(lines[i]) + 1)
            lines[i] = lines[i][:p] + char + lines[i][p:]
    return "\n".join(lines) + "\n"


FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(mutations())
def test_a_mutated_profile_loads_or_is_refused_with_a_profile_error(tmp_path, edits):
    text = (ROOT / "profiles" / "sbw.toml").read_text()
    text = text.replace('"../dbc/sbw.dbc"', f'"{ROOT / "dbc" / "sbw.dbc"}"')
    text = text.replace('"../sbw_can/data', f'"{ROOT / "sbw_can" / "data"}')
    path = tmp_path / "profile.toml"
    path.write_text(mutated(text, edits))
    try:
        load_profile(path)
    except ProfileError as exc:
        assert str(exc).strip()


@FUZZ
@given(mutations())
def test_mutated_design_settings_load_or_are_refused_with_a_value_error(tmp_path, edits):
    path = tmp_path / "calibration.toml"
    path.write_text(mutated((ROOT / "sbw_can" / "data" / "calibration.toml").read_text(), edits))
    try:
        settings_ = load_settings(path)
        for variant in settings_.get("variant", {}) if isinstance(settings_.get("variant"), dict) else []:
            choice_from_settings(settings_, variant)
    except ValueError as exc:
        assert "calibration" in str(exc) or str(exc).strip()


@FUZZ
@given(mutations())
def test_a_mutated_vehicle_file_loads_or_is_refused_with_a_value_error(tmp_path, edits):
    path = tmp_path / "vehicle.toml"
    path.write_text(mutated((ROOT / "sbw_can" / "data" / "corvette_c5.toml").read_text(), edits))
    try:
        load_vehicle(path)
    except ValueError as exc:
        assert str(exc).strip()


def test_a_sample_time_of_zero_is_refused_not_designed():
    s = load_settings()
    s["core"]["T_s_s"] = 0.0
    with pytest.raises(ValueError, match="T_s_s"):
        choice_from_settings(s, "shipped")
