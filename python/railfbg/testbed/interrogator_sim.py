"""The simulated interrogator: a simulated trip played as UDP datagrams at 1 MS/s, in real time.

``play(trip, to="udp://127.0.0.1:5600") -> PlayReport`` simulates both wheels of a
:class:`~railfbg.testbed.trip.Trip` section by section (in a worker process when the trip has more
than one section, so the simulator never holds up the pacing), interpolates the simulator's
output linearly to the interrogator rate block by block, turns it into photodiode counts with the
Rust forward model (``InterrogatorModel.synthesizer``) and sends one frame per datagram
(docs/formats.md: consecutive sequence numbers from 0, ``t0_ns`` of each frame's first sample).
Memory stays bounded: one block of counts (``block_samples``) and a few simulator sections.

Sets and axes: set 0 is the left axle box, set 1 the right; the simulator's vertical wheel
acceleration goes on z, ``longitudinal_fraction`` of it on x and ``lateral_fraction`` of it on y
(the simulator is vertical only). Pacing: a datagram is due when its last sample has been
"acquired" (trip start + its end sample / rate on the monotonic clock); the player sleeps while it
is more than 2 ms ahead and sends what is due in a burst, and reports the rate achieved and how far
it lagged. ``max_pace=True`` sends as fast as it can (tests, benchmarks).

Faults, each with its own probability per datagram and a seeded RNG (same seed, same faults):
loss (never sent), duplication (sent twice in a row) and reordering (held back and sent after the
next 1-3 datagrams). The report counts what the receiver will see: a datagram counts as
reordered when it is sent after one with a higher sequence number.

CAN speed and distance frames go out at ``can_rate_hz`` on a python-can bus (``virtual:vcan0``,
``socketcan:can0``...), encoded by ``railfbg.vehicle`` from its DBC, timed by the trip clock.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
import multiprocessing
import os
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np
import numpy.typing as npt

from railfbg.ingest.capture import encode_frame
from railfbg.sim.interrogator import InterrogatorModel
from railfbg.testbed.trip import (
    SectionPlan,
    Trip,
    section_plans,
    simulate_section,
    stitch,
)

#: Largest UDP payload (IPv4).
MAX_DATAGRAM = 65_507
FloatArray = npt.NDArray[np.float64]


@dataclass
class PlayReport:
    """What a :func:`play` run sent and injected (counts are datagrams unless named otherwise)."""

    t0_ns: int
    """Timestamp of sample 0, ns since the Unix epoch (UTC)."""
    sample_rate_hz: int
    samples_per_datagram: int
    samples: int = 0
    """Interrogator samples generated."""
    datagrams: int = 0
    """Frames generated (sequence numbers 0 .. datagrams-1)."""
    sent: int = 0
    """Datagrams put on the wire, duplicates included."""
    bytes_sent: int = 0
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    lost_sequences: list[int] = field(default_factory=list)
    duplicated_sequences: list[int] = field(default_factory=list)
    reordered_sequences: list[int] = field(default_factory=list)
    can_frames: int = 0
    wall_s: float = 0.0
    achieved_rate_hz: float = 0.0
    """Samples generated per wall-clock second."""
    max_lag_s: float = 0.0
    """Largest delay of a datagram behind its due time (real-time mode)."""
    max_lag_at_s: float = 0.0
    """Trip time of the datagram that lagged most, s."""
    late_datagrams: int = 0
    """Datagrams sent more than 10 ms after they were due (real-time mode)."""
    startup_s: float = 0.0
    """Wall time before the first datagram: the simulator's first section (not in ``wall_s``)."""
    sim_wait_s: float = 0.0
    """Time spent waiting for the trip simulator after the start (within ``wall_s``)."""
    sections: int = 0
    stopped: bool = False
    """True when the stop event ended the run early."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def parse_udp(to: str) -> tuple[str, int]:
    """``udp://host:port`` -> (host, port)."""
    u = urlparse(to)
    if u.scheme != "udp" or not u.hostname or u.port is None:
        raise ValueError(f"destination must look like udp://127.0.0.1:5600, not {to!r}")
    return u.hostname, u.port


def parse_can(spec: str) -> tuple[str, str]:
    """``interface:channel`` (``virtual:vcan0``, ``socketcan:can0``) -> (interface, channel)."""
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise ValueError(f"CAN bus must look like virtual:vcan0 or socketcan:can0, not {spec!r}")
    return interface, channel


# --- the trip's vertical acceleration at the interrogator rate -----------------------------------


def _lower_priority() -> None:
    """In the simulator worker: yield the CPU to the player (and the receiver) when they
    compete, so that running ahead never delays a datagram."""
    if hasattr(os, "nice"):
        os.nice(5)


class TripSignal:
    """Both wheels' vertical acceleration at the simulator rate, section after section.

    With ``workers >= 1`` sections are simulated ``ahead`` sections in advance in a spawned worker
    process at a lower priority (the numba solver holds the GIL, so a thread would stall the
    player); with 0 they are simulated inline when needed.
    """

    def __init__(self, trip: Trip, workers: int = 0, ahead: int = 4) -> None:
        self.trip = trip
        self.plans = section_plans(trip)
        self._next = 0
        self._tails: dict[str, FloatArray | None] = {"left": None, "right": None}
        self._pool: cf.ProcessPoolExecutor | None = None
        self._pending: deque[tuple[SectionPlan, cf.Future[FloatArray], cf.Future[FloatArray]]]
        self._pending = deque()
        self._ahead = max(1, ahead)
        self.wait_s = 0.0
        if workers > 0 and len(self.plans) > 1:
            ctx = multiprocessing.get_context("spawn")
            self._pool = cf.ProcessPoolExecutor(
                max_workers=workers, mp_context=ctx, initializer=_lower_priority
            )
            self._fill()

    def _fill(self) -> None:
        assert self._pool is not None
        while len(self._pending) < self._ahead and self._next < len(self.plans):
            plan = self.plans[self._next]
            self._next += 1
            fl = self._pool.submit(simulate_section, self.trip, "left", plan)
            fr = self._pool.submit(simulate_section, self.trip, "right", plan)
            self._pending.append((plan, fl, fr))

    def sections(self) -> Iterator[tuple[int, FloatArray, FloatArray]]:
        """(first simulator sample, left, right) for each section, stitched, in order."""
        try:
            while True:
                started = time.perf_counter()
                if self._pool is not None:
                    self._fill()
                    if not self._pending:
                        return
                    plan, fl, fr = self._pending.popleft()
                    raw_l, raw_r = fl.result(), fr.result()
                    self._fill()
                else:
                    if self._next >= len(self.plans):
                        return
                    plan = self.plans[self._next]
                    self._next += 1
                    raw_l = simulate_section(self.trip, "left", plan)
                    raw_r = simulate_section(self.trip, "right", plan)
                self.wait_s += time.perf_counter() - started
                left, self._tails["left"] = stitch(self._tails["left"], plan, raw_l)
                right, self._tails["right"] = stitch(self._tails["right"], plan, raw_r)
                yield plan.begin, left, right
        finally:
            self.close()

    def close(self) -> None:
        if self._pool is not None:
            for _, fl, fr in self._pending:
                fl.cancel()
                fr.cancel()
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class Resampler:
    """Linear interpolation of the simulator's samples to interrogator samples, block by block,
    holding only the simulator samples that later blocks still need."""

    def __init__(self, signal: TripSignal, sample_rate_hz: int) -> None:
        self.trip = signal.trip
        self.signal = signal
        self.fs = sample_rate_hz
        self._sections = signal.sections()
        self._base = 0
        self._buf = np.zeros((0, 2))
        n_sim = self.trip.n_sim_samples()
        # The last interrogator sample at or before the last simulator sample.
        last_t = (n_sim - 1) / self.trip.sim_rate
        self.n_samples = math.floor(last_t * self.fs + 1e-6) + 1 if n_sim > 1 else 0
        self._ratio = self.trip.sim_rate / self.fs

    def prime(self) -> None:
        """Wait for the first section (the simulator's start-up is not a lag of the stream)."""
        if self.n_samples:
            self._need(0)

    def _need(self, last: int) -> None:
        while self._base + self._buf.shape[0] <= last:
            try:
                begin, left, right = next(self._sections)
            except StopIteration:
                raise RuntimeError(
                    f"the trip simulation ended at simulator sample {self._base + len(self._buf)}"
                    f", before sample {last}"
                ) from None
            if begin != self._base + self._buf.shape[0]:
                raise RuntimeError(f"trip section starts at sample {begin}, expected contiguity")
            self._buf = np.concatenate([self._buf, np.stack([left, right], axis=1)])

    def vertical(self, i0: int, i1: int) -> FloatArray:
        """Vertical acceleration float64[i1 - i0, 2] (left, right) at interrogator samples
        ``[i0, i1)``, m/s^2."""
        u = np.arange(i0, i1, dtype=np.float64) * self._ratio
        k = np.floor(u).astype(np.int64)
        last = min(int(k[-1]) + 1, self.trip.n_sim_samples() - 1)
        self._need(last)
        frac = (u - k)[:, None]
        k -= self._base
        k1 = np.minimum(k + 1, self._buf.shape[0] - 1)
        out: FloatArray = self._buf[k] * (1.0 - frac) + self._buf[k1] * frac
        # Drop what no later block needs.
        keep_from = int(k[-1])
        if keep_from > 0:
            self._buf = self._buf[keep_from:]
            self._base += keep_from
        return out


# --- faults -------------------------------------------------------------------------------------


class FaultInjector:
    """Seeded loss, duplication and reordering of a datagram stream (see the module docstring)."""

    def __init__(self, loss: float, reorder: float, duplicate: float, seed: int) -> None:
        for name, p in (("loss", loss), ("reorder", reorder), ("duplicate", duplicate)):
            if not 0.0 <= p <= 0.5:
                raise ValueError(f"{name} must be a probability in [0, 0.5], got {p!r}")
        self.loss, self.reorder, self.duplicate = loss, reorder, duplicate
        self._rng = np.random.default_rng(seed)
        self._held: list[list[Any]] = []  # [release after n fresh datagrams, seq, payload, copies]

    def route(self, seq: int, payload: bytes) -> tuple[bool, list[tuple[int, bytes, int]]]:
        """Decide the fate of datagram ``seq``: (lost, [(seq, payload, copies) to send now])."""
        u_loss, u_dup, u_re, u_k = self._rng.random(4)
        out: list[tuple[int, bytes, int]] = []
        if u_loss < self.loss:
            return True, self._release(out)
        copies = 2 if u_dup < self.duplicate else 1
        if u_re < self.reorder:
            self._held.append([1 + int(u_k * 3), seq, payload, copies])
            return False, out
        out.append((seq, payload, copies))
        return False, self._release(out)

    def _release(self, out: list[tuple[int, bytes, int]]) -> list[tuple[int, bytes, int]]:
        """After a fresh datagram: held ones whose count is up follow it."""
        if out:
            for h in self._held:
                h[0] -= 1
        due = [h for h in self._held if h[0] <= 0]
        self._held = [h for h in self._held if h[0] > 0]
        out.extend((h[1], h[2], h[3]) for h in due)
        return out

    def flush(self) -> list[tuple[int, bytes, int]]:
        out = [(h[1], h[2], h[3]) for h in self._held]
        self._held = []
        return out


# --- CAN ----------------------------------------------------------------------------------------


class CanSender:
    """Speed frames (every tick) and distance frames (once a second) on a python-can bus, encoded
    by ``railfbg.vehicle`` from its packaged J1939 DBC (CCVS1 speed, VDHR distance)."""

    def __init__(self, spec: str, rate_hz: float) -> None:
        import can

        from railfbg.vehicle import encode_distance, encode_speed

        interface, channel = parse_can(spec)
        self._encode_speed = encode_speed
        self._encode_distance = encode_distance
        self._distance_every = max(1, round(rate_hz))
        # On a virtual bus the frames keep the timestamp set here (the trip clock on the
        # interrogator's time base), so a receiver using bus time lines speed and odometry up
        # with the datagrams' sample times exactly, even when the player runs late.
        extra: dict[str, Any] = {"preserve_timestamps": True} if interface == "virtual" else {}
        try:
            self.bus = can.Bus(interface=interface, channel=channel, **extra)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise ValueError(f"CAN bus {spec!r}: {exc}") from exc
        self.frames = 0

    def send(
        self, tick: int, t_s: float, speed_mps: float, distance_m: float, t0_ns: int | None = None
    ) -> None:
        """Frames of ``tick`` at trip time ``t_s`` (s). Timestamps (s since the epoch) are the
        trip clock ``t0_ns + t_s`` when ``t0_ns`` is given, else the wall clock now."""
        now = time.time() if t0_ns is None else t0_ns / 1e9 + t_s
        msgs = [self._encode_speed(speed_mps, now)]
        if tick % self._distance_every == 0:
            msgs.append(self._encode_distance(distance_m, now))
        for msg in msgs:
            self.bus.send(msg)
            self.frames += 1

    def close(self) -> None:
        self.bus.shutdown()


# --- the player ---------------------------------------------------------------------------------


def _workers_default(trip: Trip) -> int:
    return 1 if len(section_plans(trip)) > 1 else 0


def play(
    trip: Trip,
    to: str = "udp://127.0.0.1:5600",
    *,
    can: str | None = None,
    can_rate_hz: float = 20.0,
    loss: float = 0.0,
    reorder: float = 0.0,
    duplicate: float = 0.0,
    fault_seed: int | None = None,
    samples_per_datagram: int = 250,
    block_samples: int = 10_000,
    max_pace: bool = False,
    calibration_out: str | Path | None = None,
    truth_out: str | Path | None = None,
    model: InterrogatorModel | None = None,
    t0_ns: int | None = None,
    workers: int | None = None,
    stop: threading.Event | None = None,
    progress: Callable[[PlayReport, float], None] | None = None,
    on_datagram: Callable[[int, float], None] | None = None,
) -> PlayReport:
    """Play ``trip`` to ``to`` (``udp://host:port``); see the module docstring.

    ``fault_seed`` defaults to the trip's seed; ``workers`` (simulator processes) to 1 for a trip
    of several sections, else 0; ``progress(report, fraction)`` is called about once a second;
    ``on_datagram(sequence, wall_s)`` when a datagram first goes on the wire (``time.time()``;
    not for a lost one): a receiver's latency can be measured from the datagram that carried a
    sample, which on a loaded machine goes out later than its timestamp says.
    """
    trip.validate()
    model = model or InterrogatorModel(seed=trip.interrogator_seed)
    if model.n_sets != 2:
        raise ValueError(f"the trip has two axle boxes; the model has {model.n_sets} sets")
    fs = int(model.sample_rate_hz)
    cal = model.calibration()
    layout = cal.layout()
    spd = int(samples_per_datagram)
    size = 40 + 8 * len(layout["gratings"]) + 2 * spd * model.n_channels + 4
    if spd < 1 or size > MAX_DATAGRAM:
        raise ValueError(
            f"samples_per_datagram={samples_per_datagram}: a frame must hold 1 or more samples "
            f"and fit a UDP datagram ({MAX_DATAGRAM} bytes; this is {size})"
        )
    if not 1.0 <= can_rate_hz <= 1000.0:
        raise ValueError(f"can_rate_hz must be in [1, 1000], got {can_rate_hz!r}")
    block = max(spd, block_samples // spd * spd)
    host, port = parse_udp(to)
    faults = FaultInjector(
        loss, reorder, duplicate, trip.seed if fault_seed is None else fault_seed
    )
    if calibration_out is not None:
        cal.save(Path(calibration_out))
    signal = TripSignal(trip, workers=_workers_default(trip) if workers is None else workers)
    sender: CanSender | None = None
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        resampler = Resampler(signal, fs)
        # The clock (t0 and pacing) starts once the first section is there: the simulator's
        # start-up is reported apart and is not a lag of the stream.
        t_prime = time.monotonic()
        resampler.prime()
        startup = time.monotonic() - t_prime
        t0 = time.time_ns() if t0_ns is None else int(t0_ns)
        if truth_out is not None:
            Path(truth_out).write_text(json.dumps(trip.truth(t0, fs), indent=1) + "\n")
        report = PlayReport(
            t0_ns=t0, sample_rate_hz=fs, samples_per_datagram=spd, startup_s=startup
        )
        synth = model.synthesizer(seed=trip.seed)
        sender = CanSender(can, can_rate_hz) if can else None
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        _run(
            trip, resampler, synth, layout, faults, sock, (host, port), sender, can_rate_hz,
            report, block, max_pace, stop, progress, on_datagram,
        )  # fmt: skip
    finally:
        sock.close()
        signal.close()
        if sender is not None:
            sender.close()
    if sender is not None:
        report.can_frames = sender.frames
    report.sections = len(signal.plans)
    return report


def _run(
    trip: Trip,
    resampler: Resampler,
    synth: Any,
    layout: dict[str, Any],
    faults: FaultInjector,
    sock: socket.socket,
    addr: tuple[str, int],
    can_sender: CanSender | None,
    can_rate_hz: float,
    report: PlayReport,
    block: int,
    max_pace: bool,
    stop: threading.Event | None,
    progress: Callable[[PlayReport, float], None] | None,
    on_datagram: Callable[[int, float], None] | None = None,
) -> None:
    fs = report.sample_rate_hz
    spd = report.samples_per_datagram
    n_total = resampler.n_samples
    t0 = report.t0_ns
    max_sent = -1
    next_can = 0
    accel = np.zeros((block, 6))
    counts = np.zeros((block, synth.n_channels), dtype=np.uint16)
    lat, lon = trip.lateral_fraction, trip.longitudinal_fraction
    started = time.monotonic()
    waited_before = resampler.signal.wait_s
    last_progress = started

    def emit(seq: int, payload: bytes, copies: int) -> None:
        nonlocal max_sent
        for c in range(copies):
            sock.sendto(payload, addr)
            if c == 0 and on_datagram is not None:
                on_datagram(seq, time.time())
            report.sent += 1
            report.bytes_sent += len(payload)
            if c:
                report.duplicated += 1
                report.duplicated_sequences.append(seq)
        if seq < max_sent:
            report.reordered += 1
            report.reordered_sequences.append(seq)
        max_sent = max(max_sent, seq)

    seq = 0
    for i0 in range(0, n_total, block):
        if stop is not None and stop.is_set():
            report.stopped = True
            break
        i1 = min(i0 + block, n_total)
        n = i1 - i0
        v = resampler.vertical(i0, i1)
        a = accel[:n]
        a[:, 2], a[:, 5] = v[:, 0], v[:, 1]
        a[:, 0], a[:, 3] = lon * v[:, 0], lon * v[:, 1]
        a[:, 1], a[:, 4] = lat * v[:, 0], lat * v[:, 1]
        t_blk = np.arange(i0, i1, dtype=np.float64) / fs
        temp = trip.temperature_k + trip.temperature_drift_k_per_s * t_blk
        c = counts[:n]
        synth.counts(np.ascontiguousarray(a), np.ascontiguousarray(temp), out=c)
        for s0 in range(0, n, spd):
            s1 = min(s0 + spd, n)
            first = i0 + s0
            if not max_pace:
                due = started + (i0 + s1) / fs
                ahead = due - time.monotonic()
                if ahead > 2e-3:
                    time.sleep(ahead)
                lag = time.monotonic() - due
                if lag > report.max_lag_s:
                    report.max_lag_s = lag
                    report.max_lag_at_s = (i0 + s1) / fs
                if lag > 0.01:
                    report.late_datagrams += 1
            payload = encode_frame(layout, seq, t0 + first * 1_000_000_000 // fs, c[s0:s1])
            lost, out = faults.route(seq, payload)
            if lost:
                report.lost += 1
                report.lost_sequences.append(seq)
            for item in out:
                emit(*item)
            seq += 1
            # CAN frames due by the end of this datagram, on the trip clock.
            t_end = (i0 + s1) / fs
            while can_sender is not None and next_can / can_rate_hz <= t_end:
                t_can = next_can / can_rate_hz
                can_sender.send(next_can, t_can, trip.speed, trip.speed * t_can, t0)
                next_can += 1
        report.samples += n
        report.datagrams = seq
        now = time.monotonic()
        if progress is not None and now - last_progress >= 1.0:
            last_progress = now
            progress(report, report.samples / max(n_total, 1))
    for item in faults.flush():
        emit(*item)
    report.datagrams = seq
    report.wall_s = time.monotonic() - started
    report.sim_wait_s = resampler.signal.wait_s - waited_before
    report.achieved_rate_hz = report.samples / report.wall_s if report.wall_s > 0 else 0.0
