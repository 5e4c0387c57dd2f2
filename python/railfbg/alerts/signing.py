"""Message authentication: HMAC-SHA256 over key expression and payload, one secret per vehicle.

zenoh's user/password and TLS decide who may join the network; they do not stop one member (a
compromised car, a misconfigured test bench) from publishing as another vehicle or forging an
acknowledgement that would make a car delete an alert it still holds. So each vehicle shares a
secret with the wayside: the edge signs every alert, the collector signs every ack with the same
vehicle's secret, and each side refuses what does not verify. The MAC travels in the zenoh
attachment so the JSON payload stays the plain schema.
"""

from __future__ import annotations

import hashlib
import hmac
import json
from pathlib import Path

TAG = b"railfbg-hmac-sha256:"


def sign(secret: bytes, key_expr: str, payload: bytes) -> bytes:
    """Attachment bytes authenticating ``payload`` published on ``key_expr``.

    The key expression is inside the MAC so a signed alert replayed on another vehicle's key is
    refused.
    """
    mac = hmac.new(secret, key_expr.encode() + b"\n" + payload, hashlib.sha256).hexdigest()
    return TAG + mac.encode()


def verify(secret: bytes, key_expr: str, payload: bytes, attachment: bytes | None) -> bool:
    """True if ``attachment`` is a valid signature of ``payload`` on ``key_expr``."""
    if attachment is None or not attachment.startswith(TAG):
        return False
    return hmac.compare_digest(attachment, sign(secret, key_expr, payload))


def load_key_ring(path: str | Path) -> dict[str, list[bytes]]:
    """Read a wayside key file: JSON ``{"<fleet>/<vehicle>": "<hex>" | ["<hex>", ...]}``.

    A list is a rotation (``railfbg keys rotate``): the first secret is the current one, the
    others are still accepted. ValueError names the file and the entry.
    """
    p = Path(path)
    try:
        raw = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ValueError(f"{p}: cannot read key file: {exc}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{p}: key file must be a JSON object of fleet/vehicle -> hex secret")
    ring: dict[str, list[bytes]] = {}
    for name, value in raw.items():
        values = value if isinstance(value, list) else [value]
        if name.count("/") != 1 or not values or not all(isinstance(v, str) for v in values):
            raise ValueError(f'{p}: entry {name!r} must be "<fleet>/<vehicle>": "<hex>"')
        ring[name] = []
        for v in values:
            try:
                secret = bytes.fromhex(v)
            except ValueError:
                raise ValueError(f"{p}: secret for {name!r} is not hex") from None
            if len(secret) < 16:
                raise ValueError(f"{p}: secret for {name!r} is shorter than 16 bytes")
            ring[name].append(secret)
    return ring


def load_keys(path: str | Path) -> dict[str, bytes]:
    """The current secret of each vehicle in a wayside key file (see :func:`load_key_ring`)."""
    return {name: ring[0] for name, ring in load_key_ring(path).items()}


def load_secret(path: str | Path) -> bytes:
    """Read an edge secret file: the vehicle's secret as hex on one line."""
    p = Path(path)
    try:
        secret = bytes.fromhex(p.read_text().strip())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{p}: cannot read a hex secret: {exc}") from None
    if len(secret) < 16:
        raise ValueError(f"{p}: secret is shorter than 16 bytes")
    return secret
