"""The vehicle a command runs for: --profile, --calibration, and what the engine is built from."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from sbw_can.cli import check_variant


def add_profile(p: argparse.ArgumentParser, more: str = "") -> None:
    p.add_argument(
        "--profile",
        type=Path,
        default=None,
        help="vehicle profile (default: today's contract, profiles/sbw.toml)" + (f"; {more}" if more else ""),
    )


def spec_of(profile):
    """The engine's InputSpec of a profile, its actuator torque (if so) by the vehicle
    file's torque per ampere. ValueError when the monitor cannot diagnose with it."""
    from sbw_can.diag.inputs import input_spec
    from sbw_can.sim.params import load_vehicle

    p = load_vehicle(profile.vehicle_path)
    return input_spec(profile, p.torque_per_amp_N_m_A, p.r_c > 0)


def not_diagnosed_reason(profile) -> str | None:
    """Why the monitor cannot diagnose a vehicle of this profile (None: it can)."""
    from sbw_can.diag.inputs import NotDiagnosableError

    try:
        spec_of(profile)
    except NotDiagnosableError as exc:
        return exc.reason
    return None


def profile_of(args: argparse.Namespace, diagnosing: bool = True):
    """The profile of --profile (None: not given, today's contract); `diagnosing`: a
    ValueError unless the monitor can diagnose with it."""
    if getattr(args, "profile", None) is None:
        return None
    from sbw_can.bus.profile import load_profile

    if getattr(args, "dbc", None) is not None:
        raise ValueError("--dbc and --profile: give one (a profile names its DBC)")
    profile = load_profile(args.profile)
    if diagnosing and (why := not_diagnosed_reason(profile)) is not None:
        raise ValueError(f"--profile {args.profile}: {why}")
    return profile


def bus_layout(args: argparse.Namespace, profile):
    """The compiled bus of this run: the profile's, or today's contract (--dbc or the bundled
    DBC, from the layout cache: it equals the default profile's, array for array)."""
    if profile is None or profile.is_default:
        from sbw_can.bus.contract import load_layout

        return load_layout(getattr(args, "dbc", None))
    return profile.layout()


def engine_setup(args: argparse.Namespace, profile=None):
    """(calibration, layout, InputSpec or None) of this run: the vehicle profile's
    (--profile, or `profile` given; today's contract without: --dbc or the bundled DBC),
    with --calibration checked against it and in use. ValueError for a profile the
    monitor cannot diagnose."""
    from sbw_can.sim.calibration import default_calibration

    if profile is None:
        profile = profile_of(args)
    use_calibration(args, profile)
    check_variant(args.variant)
    if profile is None or profile.is_default:
        return default_calibration(args.variant), bus_layout(args, profile), None

    if getattr(args, "calibration", None) is None:
        print(
            f"sbw-can {args.command}: warning: no --calibration for {profile.name!r}: the shipped "
            "thresholds are set on our own plant and bus, expect false diagnoses; calibrate on fault-free "
            "logs of this vehicle (sbw-can calibrate LOG... --profile P)",
            file=sys.stderr,
        )
    cal = default_calibration(args.variant, profile.vehicle_path, profile.step_s)
    return cal, bus_layout(args, profile), spec_of(profile)


def add_calibration(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--calibration",
        type=Path,
        default=None,
        metavar="FILE.toml",
        help="a calibration file (sbw-can calibrate, thresholds --write) instead of $SBW_CAN_SETTINGS "
        "or the bundled one; refused when made for another vehicle profile",
    )


def use_calibration(args: argparse.Namespace, profile=None) -> None:
    """Run with the calibration file of --calibration (as $SBW_CAN_SETTINGS would name it),
    after checking it reads and was made for the profile in use (`profile`, loaded already;
    None: today's contract) by its [calibrated] record."""
    import tomllib

    from sbw_can.sim.calibration import SETTINGS_ENV

    path = getattr(args, "calibration", None)
    if path is None:
        return
    try:
        made = tomllib.loads(path.read_text()).get("calibrated")
    except OSError as exc:
        raise ValueError(f"--calibration {path}: cannot read it: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"--calibration {path}: not TOML: {exc}") from exc
    if made is not None:
        from sbw_can.bus.profile import load_profile

        profile = profile or load_profile()
        if made.get("profile_fingerprint") != profile.fingerprint:
            raise ValueError(
                f"--calibration {path} was made for the profile {made.get('profile')!r}, this run's is "
                f"{profile.name!r} ({profile.path}): calibrate for it (sbw-can calibrate LOG... --profile P)"
            )
        fitted = made.get("variant")
        wanted = getattr(args, "variant", None)
        if wanted is not None and fitted is not None and wanted != fitted:
            raise ValueError(
                f"--calibration {path} was fitted for the variant {fitted!r}; --variant {wanted} would "
                f"run thresholds not fitted on this vehicle (calibrate again with --variant {wanted})"
            )
    os.environ[SETTINGS_ENV] = str(path)
