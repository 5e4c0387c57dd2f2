"""Rail surface profile of defects and track features, their labels, and the wheel envelope.

The profile is a depth ``d(x)`` (m, positive = surface below nominal) on a fine grid. A wheel of
radius r cannot follow a profile sharper than its own curvature (a crack edge, a joint gap), so
the input to the contact is the path of the wheel centre, the envelope

    Z(x) = min_s [ d(s) + r - sqrt(r^2 - (s - x)^2) ],   |s - x| < r,

and the contact point ``s*(x)`` is where that minimum is reached (Zhai's "wheel-radius filter").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railfbg.sim.banded import jit
from railfbg.sim.scenario import ITEM_KINDS, TrackItem

FloatArray = NDArray[np.float64]

# Depth given to an open gap: deeper than a wheel sinks into a 150 mm gap (g^2 / 8r = 5.8 mm).
GAP_DEPTH = 0.01
# A break's height step settles back over this length of the far rail (m): the rail bends it out.
STEP_RECOVERY = 1.5

LABELS: tuple[str, ...] = ("none", *ITEM_KINDS)


def item_extent(item: TrackItem) -> float:
    """Length of track (m) the item occupies, from ``item.position``."""
    k = item.kind
    if k == "break":
        return item.param("gap")
    if k == "wheel_flat":
        return (item.param("count") - 1) * item.param("circumference") + item.param("length")
    if k == "battered_joint":
        return 2 * item.param("length") + item.param("gap")
    if k in ("dipped_joint", "bolted_joint"):
        return item.param("length") + item.param("gap")
    return item.param("length")


def item_depth(item: TrackItem, x: FloatArray) -> FloatArray:
    """Depth (m) the item adds to the rail surface at positions ``x`` (m)."""
    p = item.position
    s = x - p
    d = np.zeros_like(x)
    k = item.kind
    if k == "crack":
        # An open surface-breaking crack or spall: sharp-edged, the wheel bridges it.
        d[(s >= 0) & (s <= item.param("length"))] = item.param("depth")
    elif k in ("squat", "switch"):
        length = item.param("length")
        inside = (s >= 0) & (s <= length)
        d[inside] = 0.5 * item.param("depth") * (1 - np.cos(2 * np.pi * s[inside] / length))
    elif k == "corrugation":
        length, lam = item.param("length"), item.param("wavelength")
        inside = (s >= 0) & (s <= length)
        d[inside] = 0.5 * item.param("depth") * (1 - np.cos(2 * np.pi * s[inside] / lam))
    elif k == "battered_joint":
        length, gap, depth = item.param("length"), item.param("gap"), item.param("depth")
        ramp_in = (s >= 0) & (s < length)
        d[ramp_in] = depth * s[ramp_in] / length
        d[(s >= length) & (s <= length + gap)] = GAP_DEPTH
        far = s - length - gap
        ramp_out = (far > 0) & (far <= length)
        d[ramp_out] = depth * (1 - far[ramp_out] / length)
    elif k in ("dipped_joint", "bolted_joint"):
        length, gap, angle = item.param("length"), item.param("gap"), item.param("angle")
        half = length / 2
        near = (s >= 0) & (s < half)
        d[near] = angle * s[near]
        d[(s >= half) & (s <= half + gap)] = GAP_DEPTH
        far = s - half - gap
        rise = (far > 0) & (far <= half)
        d[rise] = angle * (half - far[rise])
        if k == "bolted_joint":
            # The far rail end sits `step` lower; the joint bars take it out over the far half.
            d[rise] += item.param("step") * (1 - far[rise] / half)
    elif k == "frog":
        # Rigid crossing: the wheel runs down the wing rail (2/3 of the length) to the nose,
        # then is lifted back by the nose (1/3): an asymmetric dip with a kink at the transfer.
        length, depth = item.param("length"), item.param("depth")
        down = (s >= 0) & (s < 2 * length / 3)
        d[down] = depth * s[down] / (2 * length / 3)
        up = (s >= 2 * length / 3) & (s <= length)
        d[up] = depth * (length - s[up]) / (length / 3)
    elif k == "wheel_flat":
        # A worn (rounded) flat of chord `length`: the haversine dip the wheel centre makes,
        # once a turn.
        length, depth, turn = item.param("length"), item.param("depth"), item.param("circumference")
        for n in range(int(item.param("count"))):
            sn = s - n * turn
            inside = (sn >= 0) & (sn <= length)
            d[inside] += 0.5 * depth * (1 - np.cos(2 * np.pi * sn[inside] / length))
    elif k == "break":
        # The rail is cut (the mesh carries it) or, held in line, has a gap in its running
        # surface; either way the far end may stand `step` lower, settling over STEP_RECOVERY.
        gap, step = item.param("gap"), item.param("step")
        far = s - gap
        after = far >= 0
        d[after] += step * np.clip(1.0 - far[after] / STEP_RECOVERY, 0.0, 1.0)
        if item.held:
            d[(s > 0) & (s < gap)] = GAP_DEPTH
    return d


@dataclass(frozen=True)
class Profile:
    """Rail surface and wheel-centre path on a grid (m)."""

    x: FloatArray
    depth: FloatArray  # raw surface depth d(x)
    centre: FloatArray  # wheel-centre path Z(x) (envelope), m down
    contact: FloatArray  # contact point s*(x), m

    def at(self, xq: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Wheel-centre offset (m) and contact position (m) for wheel-centre positions ``xq``."""
        z = np.interp(xq, self.x, self.centre)
        off = np.interp(xq, self.x, self.contact - self.x)
        return z, xq + off

    def depth_at(self, xq: float) -> float:
        return float(np.interp(xq, self.x, self.depth))


@jit
def _envelope(d: Any, dx: float, radius: float, reach: int) -> Any:  # pragma: no cover
    n = d.shape[0]
    z = np.empty(n)
    arg = np.empty(n, dtype=np.int64)
    lift = np.empty(2 * reach + 1)
    for j in range(-reach, reach + 1):
        s = j * dx
        lift[j + reach] = radius - np.sqrt(max(radius * radius - s * s, 0.0))
    # Block minima let the scan skip blocks that cannot beat the running best (the circle's
    # lift at the block's nearest point plus the block's lowest surface): on a rough but
    # smooth profile only a few samples around i are ever looked at. Blocks are scanned in
    # the same left-to-right order and a skipped block could not have changed the best, so
    # the result is the exhaustive scan's, ties included.
    bs = 8
    nb = (n + bs - 1) // bs
    bmin = np.empty(nb)
    for b in range(nb):
        lo = b * bs
        hi = min(n, lo + bs)
        mn = d[lo]
        for j in range(lo + 1, hi):
            mn = min(mn, d[j])
        bmin[b] = mn
    # A point j can only hold the wheel up over i if d[j] + lift(j - i) < d[i], so within a
    # superblock the reach needed is the lift's inverse at (highest d in it) - (lowest d
    # within the global reach of it): on a random profile whose long waves span centimetres
    # (which set the global reach) the local span is a millimetre or two, and the scan shrinks
    # 4-5x. Points left out could never be strictly better, so the result is unchanged.
    sb = 256
    ns = (n + sb - 1) // sb
    smin = np.empty(ns)
    smax = np.empty(ns)
    for q in range(ns):
        lo = q * sb
        hi = min(n, lo + sb)
        mn = d[lo]
        mx = d[lo]
        for j in range(lo + 1, hi):
            mn = min(mn, d[j])
            mx = max(mx, d[j])
        smin[q] = mn
        smax[q] = mx
    nbr = (reach + sb - 1) // sb
    sreach = np.empty(ns, dtype=np.int64)
    for q in range(ns):
        mn = smin[q]
        for q2 in range(max(0, q - nbr), min(ns, q + nbr + 1)):
            mn = min(mn, smin[q2])
        span = smax[q] - mn
        r_q = math.sqrt(2.0 * radius * span + span * span) / dx + 2.0
        sreach[q] = min(reach, math.ceil(r_q))
    for i in range(n):
        best = d[i]
        bj = i
        ri = sreach[i // sb]
        j0 = max(0, i - ri)
        j1 = min(n, i + ri + 1)
        b = j0 // bs
        while b * bs < j1:
            lo = max(b * bs, j0)
            hi = min(b * bs + bs, j1)
            if hi <= i:
                near = hi - 1
            elif lo > i:
                near = lo
            else:
                near = i
            if bmin[b] + lift[near - i + reach] < best:
                for j in range(lo, hi):
                    c = d[j] + lift[j - i + reach]
                    if c < best:
                        best = c
                        bj = j
            b += 1
        z[i] = best
        arg[i] = bj
    return z, arg


def wheel_envelope(
    x: FloatArray, depth: FloatArray, radius: float
) -> tuple[FloatArray, FloatArray]:
    """Wheel-centre path Z(x) (m) and contact points s*(x) (m) of a wheel of ``radius`` m."""
    dx = float(x[1] - x[0])
    span = float(np.max(depth) - np.min(depth))
    # A surface point further than this can never hold the wheel up.
    reach_m = min(radius, float(np.sqrt(2 * radius * span + span * span)) + 2 * dx)
    reach = max(1, int(np.ceil(reach_m / dx)))
    z, arg = _envelope(np.ascontiguousarray(depth), dx, radius, reach)
    return z, x[arg]


def build_profile(
    items: tuple[TrackItem, ...],
    x_lo: float,
    x_hi: float,
    step: float,
    radius: float,
    background: FloatArray | None = None,
) -> Profile:
    """Profile of all ``items`` on ``[x_lo, x_hi]`` (grid ``step`` m) plus an optional
    ``background`` depth (random irregularity) sampled on the same grid."""
    n = int(np.ceil((x_hi - x_lo) / step)) + 1
    x = (x_lo + step * np.arange(n)).astype(np.float64)
    depth = np.zeros(n)
    for item in items:
        depth += item_depth(item, x)
    if background is not None:
        depth += background
    # Inside a cut rail's gap there is no rail: the mesh, not the profile, carries it.
    for item in items:
        if item.kind == "break" and not item.held:
            gap = (x > item.position) & (x < item.position + item.param("gap"))
            depth[gap] = depth[~gap][np.searchsorted(np.flatnonzero(~gap), np.flatnonzero(gap)) - 1]
    centre, contact = wheel_envelope(x, depth, radius)
    return Profile(x=x, depth=depth, centre=centre, contact=contact)


def labels_at(items: tuple[TrackItem, ...], x: FloatArray) -> NDArray[np.int16]:
    """Index into :data:`LABELS` of what lies under positions ``x`` (defects win over features)."""
    out = np.zeros(x.shape, dtype=np.int16)
    ordered = sorted(items, key=lambda it: 0 if it.category == "defect" else 1, reverse=True)
    for item in ordered:
        inside = (x >= item.position) & (x <= item.position + item_extent(item))
        out[inside] = LABELS.index(item.kind)
    return out
