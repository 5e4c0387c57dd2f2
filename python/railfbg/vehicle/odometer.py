"""``Odometer``: speed, position and status from a stream of CAN frames (no threads, no clock).

Speed: the last accepted speed frame, "fresh" while it is at most ``stale_s`` old. A frame is
rejected (status "implausible", speed None) for a J1939 not-available / error / reserved code, a
negative value, a value above ``max_speed_mps``, or a change from the last accepted value larger
than ``max_accel_mps2`` times the time between them (plus two resolution steps). The bound grows
with the time since the last accepted frame, so after a real jump the reader recovers on its own;
and RESEED_FRAMES frames in a row that agree with each other but not with the reference replace
it (the reference was the bad one: a garbage first frame).

Position (m, 0 at the first accepted speed frame; distance travelled, not signed by direction):
trapezoid integration of the accepted speeds, across gaps too (both ends known; the gap is
counted). With a distance message (and ``odometry="auto"``) the integrated position is kept
within one distance step (5 m for VDHR) of what the distance signal says: the first distance
frame anchors it, later ones pull it back into the band if it drifts out (counted as
corrections). A distance counter going backwards is a wrap if it was near the end of its range,
otherwise a reset (trip reset, ECU swap): the anchor moves and the position carries on. A distance
step faster than ``max_speed_mps`` is implausible and re-anchors too.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field
from typing import Protocol

import can

from railfbg.vehicle.codec import DISTANCE, MOTION, SPEED, Reading, Undecodable, VehicleCodec
from railfbg.vehicle.config import VehicleConfig

FRESH, STALE, IMPLAUSIBLE = "fresh", "stale", "implausible"

#: Consecutive speed frames that agree with each other but not with the reference that replace
#: the reference (a bad first frame, a sensor re-initialised at another value).
RESEED_FRAMES = 3


@dataclass(frozen=True)
class VehicleCounters:
    """What the reader has seen since it started (counts of frames unless stated).

    ``implausible`` and ``undecodable`` map a reason ("speed: not available", "CCVS1: short
    frame") to its count; ``last_problem`` describes the latest of either. ``stale_stretches``
    counts gaps between speed frames longer than ``stale_s``, ``stale_total_s`` their length (s).
    ``speed_reseeds`` counts references replaced by a run of consistent frames.

    ``senders`` counts, per parameter ("speed", "distance", "motion") and J1939 source address
    ("0x00"; "-" for a non-J1939 message), the frames seen, those with a valid value and those
    used; ``chosen_senders`` is the sender each parameter is read from, ``sender_switches``
    how often a silent sender was replaced by another.
    """

    frames: int = 0
    ignored: int = 0
    speed_frames: int = 0
    speed_accepted: int = 0
    distance_frames: int = 0
    motion_frames: int = 0
    implausible: dict[str, int] = field(default_factory=dict)
    undecodable: dict[str, int] = field(default_factory=dict)
    out_of_order: int = 0
    stale_stretches: int = 0
    stale_total_s: float = 0.0
    gaps_bridged: int = 0
    speed_reseeds: int = 0
    distance_resets: int = 0
    distance_wraps: int = 0
    odometry_corrections: int = 0
    bus_errors: int = 0
    senders: dict[str, dict[str, dict[str, int]]] = field(default_factory=dict)
    chosen_senders: dict[str, str] = field(default_factory=dict)
    sender_switches: int = 0
    last_problem: str | None = None


@dataclass(frozen=True)
class VehicleState:
    """The vehicle at time ``t`` (s).

    ``speed_mps`` (m/s) is None unless ``status`` is "fresh"; ``position_m`` (m) is the odometry
    estimate (held, not extrapolated, while not fresh). ``age_s`` is the time since the last speed
    frame (None before the first). ``distance_m`` is the last distance signal value (m, the
    vehicle's own odometer). ``moving``/``reverse`` come from the motion message (None when not
    sent). ``position_source`` is "distance" once a distance frame anchors the position, "speed"
    while it is integrated speed only, "none" before either.
    """

    t: float
    speed_mps: float | None
    position_m: float
    status: str
    counters: VehicleCounters
    age_s: float | None = None
    distance_m: float | None = None
    moving: bool | None = None
    reverse: bool | None = None
    position_source: str = "none"


class SpeedSource(Protocol):
    """What the detector and the edge runtime need from a vehicle bus (``Odometer`` for logs
    and tests, ``VehicleBus`` live)."""

    def state(self, t: float | None = None) -> VehicleState:
        """The vehicle at ``t`` (s)."""
        ...

    def position_at(self, t: float) -> float | None:
        """Odometry position (m) at ``t`` (s) in the recent past, None if unknown."""
        ...


class Odometer:
    """Feed it frames in time order (:meth:`feed`), ask :meth:`state` and :meth:`position_at`.

    Not thread-safe (``VehicleBus`` wraps it in a lock). Memory is bounded: the position history
    keeps ``history_s`` seconds, at most 200 points a second.
    """

    def __init__(self, config: VehicleConfig | None = None, codec: VehicleCodec | None = None):
        self.codec = codec if codec is not None else VehicleCodec(config)
        self.config = self.codec.config
        cfg = self.config
        self._stale = cfg.stale_s
        self._vmax = cfg.max_speed_mps
        self._amax = cfg.max_accel_mps2
        self._res = _resolution(self.codec, SPEED)
        has_distance = self.codec.has(DISTANCE)
        self._dq = _resolution(self.codec, DISTANCE) if has_distance else 0.0
        self._drange = _valid_max(self.codec) if has_distance else 0.0
        # one sender per parameter: configured, or the first with a valid value
        self._fixed = {k: cfg.source_for(k) for k in (SPEED, DISTANCE, MOTION)}
        self._chosen: dict[str, int] = {}
        self._chosen_valid_t: dict[str, float] = {}
        self._senders: dict[str, dict[int | None, list[int]]] = {}
        self._switches = 0
        self._switch_s = cfg.sender_timeout_s
        self._use_distance = cfg.odometry == "auto"
        cap = int(cfg.history_s * 200) + 16
        self._ht: deque[float] = deque(maxlen=cap)
        self._hp: deque[float] = deque(maxlen=cap)
        # counters (plain ints for speed; snapshotted by counters())
        self._frames = self._ignored = 0
        self._speed_frames = self._accepted = self._dist_frames = self._motion_frames = 0
        self._implausible: dict[str, int] = {}
        self._undecodable: dict[str, int] = {}
        self._out_of_order = self._stale_n = self._bridged = 0
        self._stale_total = 0.0
        self._resets = self._wraps = self._corrections = self._reseeds = 0
        self.bus_errors = 0
        self.last_problem: str | None = None
        # speed and position
        self._last_t: float | None = None  # latest frame time of any configured kind
        self._sp_t: float | None = None  # latest speed frame (accepted or not)
        self._rejected = False  # was that frame rejected?
        self._ref_t: float | None = None  # latest accepted speed
        self._ref_v = 0.0
        self._pos = 0.0
        self._pos_t: float | None = None
        self._cand_n = 0  # implausible-but-consistent streak
        self._cand_first = self._cand_last = (0.0, 0.0)
        self._source = "none"
        # distance
        self._d_prev: float | None = None
        self._d_t = 0.0
        self._d_offset = 0.0
        self._distance_m: float | None = None
        self._moving: bool | None = None
        self._reverse: bool | None = None

    # -- input --------------------------------------------------------------------------------

    def feed(
        self, msg: can.Message, t: float | None = None
    ) -> Reading | Undecodable | tuple[Reading, ...] | None:
        """Take one frame (``t`` overrides its timestamp, s) and return what it decoded to.
        Unrelated identifiers (None) are counted as ignored; malformed frames of configured ones
        as undecodable with their reason."""
        self._frames += 1
        out = self.codec.decode(msg, t)
        if out is None:
            self._ignored += 1
        elif isinstance(out, Reading):
            self.feed_reading(out)
        elif isinstance(out, Undecodable):
            key = f"{self.codec.message(out.kind).name}: {out.reason}"
            self._undecodable[key] = self._undecodable.get(key, 0) + 1
            self.last_problem = f"t={out.t:.6f} s: {out.detail}"
        else:
            for r in out:
                self.feed_reading(r)
        return out

    def feed_reading(self, r: Reading) -> None:
        """Take one decoded reading (what :meth:`feed` does after decoding); readings of a
        sender other than the parameter's chosen one are counted and dropped."""
        if not self._from_chosen(r):
            return
        if self._last_t is None or r.t > self._last_t:
            self._last_t = r.t
        if r.kind == SPEED:
            self._speed(r)
        elif r.kind == DISTANCE:
            self._distance(r)
        elif r.kind == MOTION:
            self._motion_frames += 1
            self._moving, self._reverse = r.moving, r.reverse

    def _from_chosen(self, r: Reading) -> bool:
        """Count ``r`` under its sender and say whether it comes from the chosen one: the
        configured address, else the first sender with a valid value, replaced only when it
        has had no valid value for ``sender_timeout_s`` and another one has (until then,
        invalid readings of any sender pass)."""
        kind, src = r.kind, r.source
        stats = self._senders.setdefault(kind, {}).setdefault(src, [0, 0, 0])
        stats[0] += 1
        valid = r.problem is None and (
            r.value is not None or (kind == MOTION and (r.moving, r.reverse) != (None, None))
        )
        if valid:
            stats[1] += 1
        if src is None:  # not J1939: one sender by construction
            stats[2] += 1
            return True
        fixed = self._fixed[kind]
        if fixed is not None:
            ok = src == fixed
        else:
            chosen = self._chosen.get(kind)
            if chosen != src and valid:
                if chosen is None:
                    self._chosen[kind] = src
                elif r.t - self._chosen_valid_t[kind] > self._switch_s:
                    self._switches += 1
                    self.last_problem = (
                        f"t={r.t:.6f} s: {kind} sender 0x{chosen:02X} had no valid value for "
                        f"{r.t - self._chosen_valid_t[kind]:.1f} s; now reading 0x{src:02X}"
                    )
                    self._chosen[kind] = src
            # Until one sender has delivered a value, invalid readings pass: they carry no
            # value to mix, and say truthfully that nothing usable has come yet.
            ok = self._chosen.get(kind, src) == src
        if ok:
            stats[2] += 1
            if valid:
                self._chosen_valid_t[kind] = r.t
        return ok

    def _flag(self, key: str, t: float, detail: str) -> None:
        self._implausible[key] = self._implausible.get(key, 0) + 1
        self.last_problem = f"t={t:.6f} s: {key} ({detail})"

    def _speed(self, r: Reading) -> None:
        self._speed_frames += 1
        t = r.t
        if self._sp_t is not None:
            if t < self._sp_t:
                self._out_of_order += 1
                return
            gap = t - self._sp_t
            if gap > self._stale:
                self._stale_n += 1
                self._stale_total += gap
        self._sp_t = t
        v = r.value
        reason = r.problem
        reseed = False
        if v is not None and reason is None:
            if v < 0.0:
                reason = "negative"
            elif v > self._vmax:
                reason = "above max"
            elif self._ref_t is not None and not self._plausible(v, t, self._ref_v, self._ref_t):
                reseed = self._streak(v, t)
                if not reseed:
                    reason = "acceleration"
        if reason is not None or v is None:
            self._rejected = True
            self._flag(f"speed: {reason}", t, f"raw {r.raw}, value {v!r} m/s")
            return
        self._rejected = False
        self._accepted += 1
        if reseed:
            # The reference was the odd one out: restart from the streak's first frame, holding
            # its speed back to where the position was last set (the time between is unknown).
            t1, v1 = self._cand_first
            self._reseeds += 1
            self.last_problem = (
                f"t={t:.6f} s: speed reference {self._ref_v:.3f} m/s replaced by "
                f"{RESEED_FRAMES} consistent frames at {v:.3f} m/s"
            )
            if self._pos_t is not None and t1 > self._pos_t:
                self._pos += v1 * (t1 - self._pos_t)
                self._pos_t = t1
            self._ref_t, self._ref_v = t1, v1
        self._cand_n = 0
        if self._ref_t is not None and self._pos_t is not None:
            t_ref, v_ref = self._ref_t, self._ref_v
            if t - t_ref > self._stale:
                self._bridged += 1
            start = max(self._pos_t, t_ref)
            if t > start:
                # Linear speed between the two accepted samples, integrated from where the
                # position was last set (the previous sample, or a distance correction after it).
                v_start = v_ref + (v - v_ref) * (start - t_ref) / (t - t_ref)
                self._pos += 0.5 * (v_start + v) * (t - start)
        if self._source == "none":
            self._source = "speed"
        self._ref_t, self._ref_v = t, v
        self._pos_t = t
        self._record(t, self._pos)

    def _plausible(self, v: float, t: float, v_ref: float, t_ref: float) -> bool:
        return abs(v - v_ref) <= self._amax * (t - t_ref) + 2.0 * self._res

    def _streak(self, v: float, t: float) -> bool:
        """Track frames that disagree with the reference but agree with each other; True when
        there are RESEED_FRAMES of them in a row (the reference was the bad one)."""
        if self._cand_n and self._plausible(v, t, self._cand_last[1], self._cand_last[0]):
            self._cand_n += 1
        else:
            self._cand_n = 1
            self._cand_first = (t, v)
        self._cand_last = (t, v)
        return self._cand_n >= RESEED_FRAMES

    def _record(self, t: float, pos: float) -> None:
        ht, hp = self._ht, self._hp
        if ht and t < ht[-1]:
            return
        ht.append(t)
        hp.append(pos)
        horizon = t - self.config.history_s
        while len(ht) > 2 and ht[1] < horizon:
            ht.popleft()
            hp.popleft()

    def _fresh(self, t: float) -> bool:
        return (
            not self._rejected
            and self._sp_t is not None
            and self._ref_t is not None
            and t - self._sp_t <= self._stale
        )

    def _estimate(self, t: float) -> float:
        """Position at ``t``: the last one, extrapolated with the speed while it is fresh."""
        if self._pos_t is not None and self._fresh(t) and t > self._pos_t:
            return self._pos + self._ref_v * (t - self._pos_t)
        return self._pos

    def _distance(self, r: Reading) -> None:
        self._dist_frames += 1
        t, d = r.t, r.value
        if r.problem is not None or d is None:
            self._flag(f"distance: {r.problem}", t, f"raw {r.raw}")
            return
        if self._d_prev is not None and t < self._d_t:
            self._out_of_order += 1
            return
        self._distance_m = d
        if not self._use_distance:
            return
        est = self._estimate(t)
        if self._d_prev is None:
            self._anchor(t, d, est)
            return
        q = self._dq
        delta = d - self._d_prev
        dt = t - self._d_t
        if delta < 0.0:
            if self._d_prev > self._drange - self._vmax * max(dt, 1.0) - 2.0 * q:
                # Rolled over the end of its range: carry the span into the anchor.
                self._wraps += 1
                self._d_offset += self._drange + q
            else:
                self._resets += 1
                self.last_problem = (
                    f"t={t:.6f} s: distance went back from {self._d_prev:.0f} m to {d:.0f} m "
                    "(reset)"
                )
                self._anchor(t, d, est)
                return
        elif delta > self._vmax * dt + 2.0 * q:
            self._flag("distance: jump", t, f"{delta:.0f} m in {dt:.3f} s")
            self._anchor(t, d, est)
            return
        self._d_prev, self._d_t = d, t
        target = d + self._d_offset
        if self._fresh(t):
            new = min(max(est, target - q), target + q)
        else:
            # No speed to interpolate with: the distance is all there is (never backwards
            # within the band, though).
            new = min(max(est, target), target + q)
        if new != est:
            self._corrections += 1
            if self._fresh(t):
                self._pos += new - est
            else:
                self._pos, self._pos_t = new, t
            self._record(t, new)
        self._source = "distance"

    def _anchor(self, t: float, d: float, est: float) -> None:
        self._d_prev, self._d_t = d, t
        self._d_offset = est - d
        self._source = "distance"
        if self._pos_t is None:
            self._pos_t = t
            self._record(t, est)

    # -- output -------------------------------------------------------------------------------

    def counters(self) -> VehicleCounters:
        """A snapshot of the counters."""
        return VehicleCounters(
            frames=self._frames,
            ignored=self._ignored,
            speed_frames=self._speed_frames,
            speed_accepted=self._accepted,
            distance_frames=self._dist_frames,
            motion_frames=self._motion_frames,
            implausible=dict(self._implausible),
            undecodable=dict(self._undecodable),
            out_of_order=self._out_of_order,
            stale_stretches=self._stale_n,
            stale_total_s=self._stale_total,
            gaps_bridged=self._bridged,
            speed_reseeds=self._reseeds,
            distance_resets=self._resets,
            distance_wraps=self._wraps,
            odometry_corrections=self._corrections,
            bus_errors=self.bus_errors,
            senders={
                kind: {
                    _sa_name(sa): {"frames": n[0], "valid": n[1], "used": n[2]}
                    for sa, n in sorted(by.items(), key=lambda kv: -1 if kv[0] is None else kv[0])
                }
                for kind, by in self._senders.items()
            },
            chosen_senders={k: _sa_name(v) for k, v in self._chosen.items()}
            | {k: _sa_name(v) for k, v in self._fixed.items() if v is not None},
            sender_switches=self._switches,
            last_problem=self.last_problem,
        )

    @property
    def last_time(self) -> float | None:
        """Timestamp (s) of the latest configured frame, None before the first."""
        return self._last_t

    def status(self, t: float) -> str:
        """ "fresh", "stale" or "implausible" at ``t`` (s)."""
        if self._sp_t is None or t - self._sp_t > self._stale:
            return STALE
        if self._rejected or self._ref_t is None:
            return IMPLAUSIBLE
        return FRESH

    def sample(self, t: float) -> tuple[str, float | None, float]:
        """(status, speed_mps or None, position_m) at ``t`` (s): :meth:`state` without the
        counter snapshot, for per-frame use."""
        status = self.status(t)
        return status, self._ref_v if status == FRESH else None, self._estimate(t)

    def state(self, t: float | None = None) -> VehicleState:
        """The vehicle at ``t`` (s; None = the latest frame's time)."""
        if t is None:
            t = self._last_t if self._last_t is not None else 0.0
        status = self.status(t)
        return VehicleState(
            t=t,
            speed_mps=self._ref_v if status == FRESH else None,
            position_m=self._estimate(t),
            status=status,
            counters=self.counters(),
            age_s=None if self._sp_t is None else t - self._sp_t,
            distance_m=self._distance_m,
            moving=self._moving,
            reverse=self._reverse,
            position_source=self._source,
        )

    def position_at(self, t: float) -> float | None:
        """Odometry position (m) at ``t`` (s), linear between the recorded points of the last
        ``history_s`` seconds; past the last point extrapolated while the speed is fresh. None
        before the history or after a stale stretch with no position since."""
        ht, hp = self._ht, self._hp
        if not ht or t < ht[0]:
            return None
        if t >= ht[-1]:
            if t == ht[-1]:
                return hp[-1]
            if self._fresh(t) or t - ht[-1] <= self._stale:
                return self._estimate(t)
            return None
        i = bisect.bisect_right(ht, t)
        t0, t1 = ht[i - 1], ht[i]
        p0, p1 = hp[i - 1], hp[i]
        if t1 == t0:
            return p1
        return p0 + (p1 - p0) * (t - t0) / (t1 - t0)


def _sa_name(sa: int | None) -> str:
    return "-" if sa is None else f"0x{sa:02X}"


def _resolution(codec: VehicleCodec, kind: str) -> float:
    """One raw step of the ``kind`` signal in SI units (m/s or m)."""
    return codec.field(kind).resolution


def _valid_max(codec: VehicleCodec) -> float:
    """The largest valid distance (m): below the J1939 reserved codes for a J1939 signal."""
    f = codec.field(DISTANCE)
    top = ((0xFB << (f.length - 8)) - 1) if f.j1939 and f.length % 8 == 0 else f.mask
    return f.si(top)
