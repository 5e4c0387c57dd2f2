"""``railfbg keys``: make and rotate the per-vehicle HMAC secrets and the wayside's key file.

Two files hold a vehicle's secret (docs/alerts.md, "Keys"):

- the **edge secret file** (``[alerts] secret_file`` of ``railfbg run``): the secret as hex on
  one line, read by :func:`railfbg.alerts.signing.load_secret`;
- the **wayside key file** (``railfbg collect --keys``): JSON ``{"<fleet>/<vehicle>": "<hex>"}``,
  where during a rotation the value is a list ``["<new hex>", "<old hex>"]``: the collector
  accepts alerts signed with either and acks each with the secret that signed it, so a car keeps
  delivering until its new secret file is installed; ``retire`` then drops the old one.

Both are written atomically (a temporary file renamed over the old) with mode 0600, and a
secret is never printed: ``list`` shows a fingerprint (the first 8 hex digits of its SHA-256).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import secrets
from pathlib import Path

from railfbg.alerts.schema import check_segment
from railfbg.alerts.signing import load_key_ring

SECRET_BYTES = 32
# A rotation keeps the new secret and at most this many old ones.
MAX_SECRETS = 3


def fingerprint(secret: bytes) -> str:
    """What ``list`` shows of a secret: enough to compare two files, nothing to sign with."""
    return hashlib.sha256(secret).hexdigest()[:8]


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, readable by the owner only (0600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _ring(path: Path) -> dict[str, list[bytes]]:
    return load_key_ring(path) if path.exists() else {}


def _save_ring(path: Path, ring: dict[str, list[bytes]]) -> None:
    doc = {
        name: secrets_[0].hex() if len(secrets_) == 1 else [s.hex() for s in secrets_]
        for name, secrets_ in sorted(ring.items())
    }
    write_private(path, json.dumps(doc, indent=1) + "\n")


def _name(fleet: str, vehicle: str) -> str:
    return f"{check_segment(fleet, 'fleet')}/{check_segment(vehicle, 'vehicle')}"


def add(keys: Path, fleet: str, vehicle: str, secret_out: Path) -> str:
    """A new vehicle: a fresh secret in ``secret_out`` and in the key file; its fingerprint.

    ValueError if the vehicle has a key already (rotate it instead) or ``secret_out`` exists.
    """
    name = _name(fleet, vehicle)
    ring = _ring(keys)
    if name in ring:
        raise ValueError(f"{keys}: {name} has a key already (use `railfbg keys rotate`)")
    if secret_out.exists():
        raise ValueError(f"{secret_out} exists: not overwriting a secret file")
    secret = secrets.token_bytes(SECRET_BYTES)
    write_private(secret_out, secret.hex() + "\n")
    ring[name] = [secret]
    _save_ring(keys, ring)
    return fingerprint(secret)


def rotate(keys: Path, fleet: str, vehicle: str, secret_out: Path) -> str:
    """A new secret for a known vehicle; the old ones stay accepted until :func:`retire`.

    ``secret_out`` (the car's new secret file) is overwritten: install it on the car, then
    retire the old secret at the wayside.
    """
    name = _name(fleet, vehicle)
    ring = _ring(keys)
    if name not in ring:
        raise ValueError(f"{keys}: no key for {name} (use `railfbg keys add`)")
    secret = secrets.token_bytes(SECRET_BYTES)
    write_private(secret_out, secret.hex() + "\n")
    ring[name] = [secret, *ring[name]][:MAX_SECRETS]
    _save_ring(keys, ring)
    return fingerprint(secret)


def retire(keys: Path, fleet: str, vehicle: str) -> int:
    """Stop accepting a vehicle's old secrets; return how many were dropped."""
    name = _name(fleet, vehicle)
    ring = _ring(keys)
    if name not in ring:
        raise ValueError(f"{keys}: no key for {name}")
    dropped = len(ring[name]) - 1
    ring[name] = ring[name][:1]
    _save_ring(keys, ring)
    return dropped


def remove(keys: Path, fleet: str, vehicle: str) -> None:
    """Forget a vehicle: its alerts are refused (``unknown_vehicle``) from now on."""
    name = _name(fleet, vehicle)
    ring = _ring(keys)
    if ring.pop(name, None) is None:
        raise ValueError(f"{keys}: no key for {name}")
    _save_ring(keys, ring)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``keys`` to the ``railfbg`` parser."""
    p = sub.add_parser(
        "keys",
        help="make and rotate per-vehicle HMAC secrets and the collector's key file",
        description=(
            "Per-vehicle secrets for signed alerts and acks. `add` makes a car's secret file "
            "(for `railfbg run`, [alerts] secret_file) and its entry in the wayside key file "
            "(for `railfbg collect --keys`); `rotate` makes a new one while the old stays "
            "accepted; `retire` drops the old; `remove` forgets a car; `list` shows "
            "fingerprints; `token` makes a dashboard marking token. Files are written 0600."
        ),
    )
    ops = p.add_subparsers(dest="op", metavar="OP", required=True)
    for op, text in (
        ("add", "a new vehicle: its secret file and its entry in the key file"),
        ("rotate", "a new secret for a vehicle; the old one stays accepted until retire"),
        ("retire", "stop accepting a vehicle's old secrets"),
        ("remove", "forget a vehicle"),
        ("list", "vehicles and the fingerprints of their secrets"),
    ):
        q = ops.add_parser(op, help=text, description=text)
        q.add_argument("--keys", type=Path, required=True, help="the wayside key file (JSON)")
        if op != "list":
            q.add_argument("--fleet", required=True)
            q.add_argument("--vehicle", required=True)
        if op in ("add", "rotate"):
            q.add_argument(
                "--secret-out", type=Path, required=True, help="the car's secret file to write"
            )
        q.set_defaults(handler=cmd_keys)
    q = ops.add_parser("token", help="a random dashboard marking token (--http-token-file)")
    q.add_argument("--out", type=Path, required=True, help="token file to write (0600)")
    q.set_defaults(handler=cmd_keys)


def cmd_keys(args: argparse.Namespace) -> int:
    """Run one ``railfbg keys`` operation."""
    from railfbg.errors import CommandError

    try:
        if args.op == "token":
            if args.out.exists():
                raise ValueError(f"{args.out} exists: not overwriting a token file")
            write_private(args.out, secrets.token_urlsafe(32) + "\n")
            print(f"{args.out}: dashboard token written (0600)")
        elif args.op == "list":
            for name, ring in sorted(load_key_ring(args.keys).items()):
                fps = ", ".join(fingerprint(s) for s in ring)
                print(f"{name}  {fps}" + ("  (rotating: old accepted)" if len(ring) > 1 else ""))
        elif args.op == "add":
            fp = add(args.keys, args.fleet, args.vehicle, args.secret_out)
            print(f"{args.fleet}/{args.vehicle}: key {fp} in {args.keys} and {args.secret_out}")
        elif args.op == "rotate":
            fp = rotate(args.keys, args.fleet, args.vehicle, args.secret_out)
            print(
                f"{args.fleet}/{args.vehicle}: new key {fp} in {args.secret_out}; the old stays "
                "accepted until `railfbg keys retire` (restart or reload the collector)"
            )
        elif args.op == "retire":
            n = retire(args.keys, args.fleet, args.vehicle)
            print(f"{args.fleet}/{args.vehicle}: {n} old key(s) retired")
        elif args.op == "remove":
            remove(args.keys, args.fleet, args.vehicle)
            print(f"{args.fleet}/{args.vehicle}: removed from {args.keys}")
    except (ValueError, OSError) as exc:
        raise CommandError(str(exc)) from None
    return 0
