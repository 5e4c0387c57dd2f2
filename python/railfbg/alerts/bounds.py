"""The alert schema's names and bounds: every number and string an alert may hold, and the
rejection reasons an edge should not retry (see :mod:`railfbg.alerts.schema`, docs/alerts.md).
"""

from __future__ import annotations

import re

SCHEMA = "railfbg.alert"
VERSION = 3
KINDS = ("crack", "break")
# "early": a large impact's first milliseconds look like ``kind``; a concluding alert follows.
# "final": the full classification (``revises`` = the early alert's id, or None if none was sent).
# "withdrawn": the early alert ``revises`` names was not a defect after all.
STAGES = ("early", "final", "withdrawn")
SIDES = ("left", "right")

# A sample larger than this is refused before it is parsed: an excerpt of MAX_EXCERPT float64 in
# JSON is ~25 kB, so 64 KiB leaves room for a newer version's extra fields without letting a
# broken or hostile sender make the collector parse megabytes.
MAX_PAYLOAD_BYTES = 64 * 1024
MAX_EXCERPT = 1024
MAX_TEXT = 128
# Bounds of the numbers (SI units). Integers must fit SQLite's signed 64-bit INTEGER; a detection
# time outside 2000..2100 is a broken clock, not a defect to file.
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
MIN_DETECTED_NS = 946_684_800 * 10**9  # 2000-01-01T00:00:00Z
MAX_DETECTED_NS = 4_102_444_800 * 10**9  # 2100-01-01T00:00:00Z
MAX_ODOMETER_M = 1e9
MAX_SPEED_MPS = 200.0
MAX_FS_HZ = 1e7
MAX_ACCEL_MPS2 = 1e6
MAX_VERSION = 1000
# ``known_site_m`` is within a track map's matching tolerance (metres, a few); this bound only
# keeps nonsense out.
MAX_KNOWN_SITE_M = 1000.0
# A newer writer's extra fields are kept, within reason: how many, and how deeply nested.
MAX_EXTRA_FIELDS = 32
MAX_EXTRA_DEPTH = 8
# An integer literal longer than this is refused while parsing (int64 has 19 digits): Python
# would otherwise spend quadratic time on, or refuse with a bare ValueError, a 5000-digit number.
_MAX_INT_DIGITS = 20
# Rejections an edge should not retry: the same bytes will be refused again (see docs/alerts.md).
PERMANENT_REASONS = frozenset(
    {"bad_json", "bad_type", "bad_schema", "missing_field", "bad_field", "oversized",
     "key_mismatch", "unknown_vehicle", "invalid"}
)  # fmt: skip

# Key-expression segments must not contain '/', wildcards or zenoh's reserved characters.
_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
# Ids appear in key expressions (history replies), URLs and file names: a safe alphabet.
ID_PATTERN = re.compile(r"^[A-Za-z0-9_.:\-]{1,128}$")
# Free text (model and threshold versions): printable, no control characters.
_PRINTABLE = re.compile(r"^[^\x00-\x1f\x7f]{1,128}$")
