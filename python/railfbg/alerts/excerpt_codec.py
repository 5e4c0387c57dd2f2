"""The excerpt as schema version 3 sends it (``excerpt.f32z``): samples as base64 of
zlib-deflated little-endian float32.

float32 keeps a 24-bit mantissa, more than the interrogator's 16-bit counts carry; deflate and
base64 make a 512-sample excerpt ~3 kB instead of ~10 kB as a JSON list, and decoding it is a
few C calls instead of parsing 512 JSON numbers.
"""

from __future__ import annotations

import base64
import binascii
import sys
import zlib
from array import array
from collections.abc import Sequence
from typing import Any


def encode_samples(samples: Sequence[float]) -> str:
    """Samples (m/s^2) as ``f32z`` text."""
    arr = array("f", samples)
    if sys.byteorder == "big":  # pragma: no cover - the wire is little-endian
        arr.byteswap()
    return base64.b64encode(zlib.compress(arr.tobytes(), 1)).decode("ascii")


def decode_samples(text: Any, max_samples: int) -> tuple[float, ...]:
    """Inverse of :func:`encode_samples`, at most ``max_samples``; ValueError saying what is
    wrong (not a string, not base64 or zlib, too many samples, truncated)."""
    if not isinstance(text, str) or len(text) > 8 * max_samples + 1024:
        raise ValueError("must be a base64 string of at most the excerpt's size")
    try:
        raw = base64.b64decode(text, validate=True)
        # max_length: a small deflate stream must not inflate to gigabytes.
        d = zlib.decompressobj()
        data = d.decompress(raw, max_samples * 4 + 1)
    except (binascii.Error, ValueError, zlib.error) as exc:
        raise ValueError(f"is not base64 zlib data ({exc})") from None
    if len(data) > max_samples * 4 or d.unconsumed_tail:
        raise ValueError(f"holds more than {max_samples} samples")
    if len(data) % 4 or not d.eof:
        raise ValueError("is truncated (not whole float32 samples)")
    arr = array("f")
    arr.frombytes(data)
    if sys.byteorder == "big":  # pragma: no cover
        arr.byteswap()
    return tuple(arr.tolist())
