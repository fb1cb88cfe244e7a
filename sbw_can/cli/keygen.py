"""`sbw-can keygen`: the links' keys; and the key and state options of the daemons.

A key per link (`diag`: monitor -> supervisor, `sup`: supervisor -> the vehicle), each
16 random bytes in `<dir>/<link>.key`, mode 0600. Both ends of a link hold the same key:
install it with the units' `LoadCredential=` (docs/bus.md, key rotation).
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sbw_can.bus.profile import Profile
    from sbw_can.bus.secoc import Sealer, Verifier
    from sbw_can.bus.secured_inputs import InputGuard, InputSealer
    from sbw_can.bus.wire import Layout


def link_name(text: str) -> str:
    from sbw_can.bus.secured_inputs import KEY_NAME

    if not KEY_NAME.fullmatch(text):
        raise argparse.ArgumentTypeError(f"{text!r}: a key's name is a-z, 0-9, _ and - (diag, sup, vehicle)")
    return text


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser("keygen", help="new keys for the authenticated links (one file per link)")
    p.add_argument("directory", type=Path, help="where to write diag.key and sup.key (created 0700)")
    p.add_argument(
        "--link", type=link_name, action="append",
        help="only this key (diag, sup, or the key a profile's [auth] names; repeatable)",
    )  # fmt: skip
    p.add_argument("--force", action="store_true", help="replace existing keys (key rotation)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sbw_can.bus.keys import LINKS, write_key

    args.directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    for link in args.link or LINKS:
        path = args.directory / f"{link}.key"
        try:
            write_key(path, force=args.force)
        except FileExistsError:
            raise ValueError(f"{path} exists: --force replaces it (both ends need the new key)") from None
        except OSError as exc:
            raise ValueError(f"cannot write {path}: {exc.strerror or exc}") from None
        print(f"{path}: new {link} key (16 bytes, mode 0600)")
    return 0


def add_auth(p: argparse.ArgumentParser) -> None:
    """The daemons' --key-dir and --state-dir."""
    p.add_argument(
        "--key-dir", type=Path, default=None, metavar="DIR",
        help="authenticate the status links with the keys DIR/diag.key, DIR/sup.key (sbw-can keygen), "
        "and a --profile's secured inputs with the key its [auth] names; default "
        "$CREDENTIALS_DIRECTORY (systemd's LoadCredential=); without either, frames go "
        "unauthenticated (a warning says so)",
    )  # fmt: skip
    p.add_argument(
        "--state-dir", type=Path, default=None, metavar="DIR",
        help="where the links' freshness counters persist (default $STATE_DIRECTORY, else "
        "$XDG_STATE_HOME/sbw-can or ~/.local/state/sbw-can)",
    )  # fmt: skip


def _state_dir(arg: Path | None) -> Path:
    from sbw_can.bus.keys import state_dir

    found = state_dir(arg)
    if found is None:
        base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
        found = Path(base) / "sbw-can"
    try:
        found.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"state directory {found}: {exc.strerror or exc}") from None
    return found


def auth_links(
    args: argparse.Namespace, layout: Layout, send: str | None, receive: str | None, log: logging.Logger
) -> tuple[Sealer | None, Verifier | None]:
    """The sealer of the link this daemon sends on and the verifier of the one it
    receives, or (None, None) with a warning when no key is configured. Raises ValueError
    (a missing or exposed key, a damaged state file): never a silent fall back to clear."""
    from sbw_can.bus.keys import key_dir, load_key
    from sbw_can.bus.secoc import sealer_for, verifier_for

    where = key_dir(args.key_dir)
    if where is None:
        log.warning(
            "no --key-dir and no $CREDENTIALS_DIRECTORY: status frames are NOT authenticated, any node "
            "on the bus can forge them (E2E is not authentication; sbw-can keygen, docs/bus.md)"
        )
        return None, None
    state = _state_dir(args.state_dir)
    sealer = sealer_for(layout, send, load_key(where, send), state) if send else None
    verifier = verifier_for(layout, receive, load_key(where, receive), state) if receive else None
    ends = (f"sending on {send}" if send else "", f"verifying {receive}" if receive else "")
    links = " and ".join(x for x in ends if x)
    log.info("authenticated (SecOC profile 1: 8-bit freshness, 24-bit CMAC) %s; keys in %s, state in %s",
             links, where, state)  # fmt: skip
    return sealer, verifier


def input_key(args: argparse.Namespace, profile: Profile | None):
    """The key of the profile's secured inputs, or None when it secures none. ValueError
    when it does and no key is given: the inputs are never read unverified."""
    from sbw_can.bus.keys import key_dir, load_key

    if profile is None or profile.auth is None:
        return None
    where, name = key_dir(getattr(args, "key_dir", None)), profile.auth.key
    if where is None:
        secured = ", ".join(s.message for s in profile.auth.inputs)
        raise ValueError(
            f"the profile {profile.name!r} authenticates {secured} with the key {name!r}: give "
            f"--key-dir DIR holding {name}.key (or the credential {name}.key)"
        )
    return load_key(where, name)


def input_guard(
    args: argparse.Namespace, profile: Profile | None, log: logging.Logger, live: bool
) -> InputGuard | None:
    """The verifier of the profile's secured inputs ([auth]); its floors in the state
    directory live, none in a replay (a log is judged on its own)."""
    from sbw_can.bus.secured_inputs import InputGuard

    key = input_key(args, profile)
    if key is None:
        return None
    state = _state_dir(args.state_dir) if live else None
    log.info("verifying the inputs %s (key %s)", ", ".join(s.message for s in profile.auth.inputs), key.link)
    return InputGuard(profile.auth, key, state)


def input_sealer(args: argparse.Namespace, profile: Profile | None, live: bool) -> InputSealer | None:
    """The emulator's sealer of the profile's secured inputs; live, its freshness persists
    in the state directory (a log written to a file starts at 0: reproducible)."""
    from sbw_can.bus.keys import TxFreshness
    from sbw_can.bus.secured_inputs import InputSealer

    key = input_key(args, profile)
    if key is None:
        return None
    fresh = TxFreshness(_state_dir(args.state_dir) / f"input-{key.link}.tx") if live else None
    return InputSealer(profile.auth, key, fresh)
