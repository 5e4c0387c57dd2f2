"""A simulated trip for the simulated interrogator: track, speed, defects per rail (TOML).

The wheel/rail simulator models one wheel on one rail, so a trip is two passes: the left wheel over
the left rail (its items, irregularity seed ``seed``) and the right wheel over the right rail (its
items, seed ``seed + 1``). Each pass is simulated in sections of ``section_length`` metres: every
section starts ``lead`` metres early from the static equilibrium (the simulator's start) so that
its transient has died out where its samples are used, and the last ``fade`` metres of the
previous section are cross-faded into it. Positions are metres from the start of the trip, the
wheel is at 0 m at trip time 0 and moves at constant ``speed``. Example::

    length = 2000.0          # m
    speed = 15.65            # m/s (56 km/h)
    preset = "freight_loaded"
    seed = 7

    [irregularity]
    psd = "fra"
    track_class = 4

    [[items]]
    kind = "squat"
    position = 412.0
    rail = "left"            # "left", "right" or "both"

    [[items]]
    kind = "break"
    position = 1310.0
    rail = "right"
    gap = 0.04
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.sim.params import DEFAULT_PRESET
from railfbg.sim.scenario import (
    ITEM_KINDS,
    Irregularity,
    Scenario,
    TrackItem,
    check_fields,
    check_number,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

RAILS = ("left", "right")
_ITEM_PARAMS = ("depth", "length", "gap", "angle", "step", "wavelength")


@dataclass(frozen=True)
class TripItem:
    """A defect or track feature at ``position`` (m from the trip start) on ``rail``; the other
    parameters are those of :class:`railfbg.sim.TrackItem` (None: the kind's default)."""

    kind: str
    position: float
    rail: str = "left"
    depth: float | None = None
    length: float | None = None
    gap: float | None = None
    angle: float | None = None
    step: float | None = None
    wavelength: float | None = None

    def track_item(self, shift_m: float = 0.0) -> TrackItem:
        """The simulator's item, ``shift_m`` metres further along."""
        params = {k: getattr(self, k) for k in _ITEM_PARAMS}
        return TrackItem(kind=self.kind, position=self.position + shift_m, **params)

    def on(self, rail: str) -> bool:
        return self.rail in (rail, "both")


@dataclass(frozen=True)
class Trip:
    """One trip of one car over ``length`` metres (SI units; see the module docstring)."""

    length: float = 2000.0
    """Track length, m."""
    speed: float = 15.65
    """Constant speed, m/s."""
    preset: str = DEFAULT_PRESET
    payload: float = 0.0
    """Extra lading of the whole car, kg."""
    irregularity: Irregularity | None = field(default_factory=Irregularity)
    items: tuple[TripItem, ...] = ()
    seed: int = 0
    """Seed of the left rail's irregularity (the right rail's is seed + 1) and of the noise."""
    sim_rate: float = 12_500.0
    """Simulator output rate, Hz; the player interpolates linearly to the interrogator's rate.
    12.5 kHz is the simulator's own step (80 us), so no resampling is done inside it."""
    section_length: float = 100.0
    """Metres simulated per section."""
    lead: float = 10.0
    """Metres each section starts early (its start-up transient is discarded), m. Against one
    simulation of the whole track, 100 m sections with 10 m of lead differ by 1-3 % rms (5 m:
    1-5 %), most of it at an impact just after a section boundary."""
    fade: float = 1.0
    """Cross-fade between consecutive sections, m."""
    lateral_fraction: float = 0.2
    """Lateral (y) acceleration as a fraction of the vertical: the simulator is vertical only."""
    longitudinal_fraction: float = 0.05
    """Longitudinal (x) acceleration as a fraction of the vertical."""
    temperature_k: float = 0.0
    """Sensor temperature change at the start, K."""
    temperature_drift_k_per_s: float = 0.0
    """Sensor temperature drift, K/s (the reference gratings cancel it)."""
    interrogator_seed: int = 0
    """Seed of the simulated interrogator unit's spreads (dark, gain, cross-axis)."""

    @property
    def duration(self) -> float:
        """Trip time, s."""
        return self.length / self.speed

    def n_sim_samples(self) -> int:
        """Simulator samples in the trip (the last one at or before ``length``)."""
        return math.floor(self.duration * self.sim_rate + 1e-9)

    def validate(self) -> None:
        """Raise ValueError naming the field and the value for anything out of range."""
        check_number("length", self.length, 1.0, 5000.0)
        check_number("speed", self.speed, 0.5, 60.0)
        check_number("payload", self.payload, 0.0, 2.0e5)
        check_number("sim_rate", self.sim_rate, 2_000.0, 100_000.0)
        check_number("section_length", self.section_length, 5.0, 1000.0)
        check_number("lead", self.lead, 0.0, 50.0)
        check_number("fade", self.fade, 0.0, 10.0)
        if self.fade > self.lead:
            raise ValueError(f"fade ({self.fade} m) must not exceed lead ({self.lead} m)")
        check_number("lateral_fraction", self.lateral_fraction, 0.0, 1.0)
        check_number("longitudinal_fraction", self.longitudinal_fraction, 0.0, 1.0)
        check_number("temperature_k", self.temperature_k, -100.0, 100.0)
        check_number("temperature_drift_k_per_s", self.temperature_drift_k_per_s, -1.0, 1.0)
        for name in ("seed", "interrogator_seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2**32:
                raise ValueError(f"{name} must be an integer in [0, 2^32), got {v!r}")
        for i, it in enumerate(self.items):
            where = f"items[{i}]"
            if it.kind not in ITEM_KINDS:
                raise ValueError(
                    f"{where}.kind: unknown kind {it.kind!r} (known: {sorted(ITEM_KINDS)})"
                )
            if it.rail not in (*RAILS, "both"):
                raise ValueError(f"{where}.rail must be 'left', 'right' or 'both', got {it.rail!r}")
            check_number(f"{where}.position", it.position, 0.0, self.length)
        # The simulator checks everything else (item parameters, break spacing, irregularity,
        # preset) with its own messages: one scenario per rail over the whole track.
        for rail in RAILS:
            try:
                self.scenario(rail, 0.0, self.duration).validate()
            except ValueError as exc:
                raise ValueError(f"{rail} rail: {exc}") from exc

    def rail_items(self, rail: str) -> list[TripItem]:
        return [it for it in self.items if it.on(rail)]

    def scenario(self, rail: str, start_m: float, duration_s: float) -> Scenario:
        """The simulator's scenario for ``rail`` from ``start_m`` for ``duration_s``, with only the
        items near that span (all of them when the span is the whole trip)."""
        end_m = start_m + self.speed * duration_s
        whole = start_m <= 0.0 and end_m >= self.length - 1e-9
        items = []
        for it in self.rail_items(rail):
            t = it.track_item()
            reach = 4.0 if it.kind == "break" else 6.0
            near = it.position + _extent(t) >= start_m - reach and it.position <= end_m + reach
            if whole or near:
                items.append(t)
        return Scenario(
            speed=self.speed,
            preset=self.preset,
            payload=self.payload,
            track_length=self.length,
            duration=duration_s,
            start_position=start_m,
            output_rate=self.sim_rate,
            seed=self.seed + (0 if rail == "left" else 1),
            items=tuple(items),
            irregularity=self.irregularity,
        )

    def truth(self, t0_ns: int = 0, sample_rate_hz: int = 1_000_000) -> dict[str, Any]:
        """Every item with its rail, position (m), and when the wheel reaches it: seconds from the
        trip start, the interrogator sample index and ns since the epoch (``t0_ns`` = sample 0)."""
        rows = []
        for i, it in enumerate(self.items):
            t = it.position / self.speed
            k = round(t * sample_rate_hz)
            rows.append(
                {
                    "index": i,
                    "kind": it.kind,
                    "category": ITEM_KINDS[it.kind][0],
                    "rail": it.rail,
                    "position_m": it.position,
                    "end_m": it.position + _extent(it.track_item()),
                    "t_s": t,
                    "sample": k,
                    "t_ns": t0_ns + k * 1_000_000_000 // sample_rate_hz,
                    "params": {p: it.track_item().param(p) for p in ITEM_KINDS[it.kind][1]},
                }
            )
        return {
            "format": "railfbg.trip-truth",
            "version": 1,
            "t0_ns": t0_ns,
            "sample_rate_hz": sample_rate_hz,
            "speed_mps": self.speed,
            "length_m": self.length,
            "duration_s": self.duration,
            "trip": self.to_dict(),
            "items": rows,
        }

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["items"] = [{k: v for k, v in it.items() if v is not None} for it in d["items"]]
        if d["irregularity"] is None:
            del d["irregularity"]
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "trip") -> Trip:
        """Build and validate; unknown fields are a ValueError naming them."""
        data = dict(data)
        check_fields(where, data, cls)
        items = []
        raw_items = data.pop("items", [])
        if not isinstance(raw_items, list):
            raise ValueError(f"{where}: items must be an array of tables, got {raw_items!r}")
        for i, raw in enumerate(raw_items):
            if not isinstance(raw, dict) or "kind" not in raw or "position" not in raw:
                raise ValueError(
                    f"{where}: items[{i}] needs at least 'kind' and 'position', got {raw!r}"
                )
            check_fields(f"{where}: items[{i}]", raw, TripItem)
            items.append(TripItem(**raw))
        kwargs: dict[str, Any] = dict(data)
        kwargs["items"] = tuple(items)
        if "irregularity" in data:
            irr = data["irregularity"]
            if irr is False or irr == {}:
                kwargs["irregularity"] = None
            elif isinstance(irr, dict):
                check_fields(f"{where}: irregularity", irr, Irregularity)
                kwargs["irregularity"] = Irregularity(**irr)
            else:
                raise ValueError(f"{where}: irregularity must be a table or false, got {irr!r}")
        trip = cls(**kwargs)
        try:
            trip.validate()
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from exc
        return trip

    @classmethod
    def load(cls, path: str | Path) -> Trip:
        """Read a ``.toml`` or ``.json`` trip file; errors name the file and the field."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ValueError(f"{p}: cannot read the trip file: {exc.strerror}") from exc
        if p.suffix.lower() == ".json":
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{p}: not valid JSON: {exc}") from exc
        else:
            try:
                data = tomllib.loads(text)
            except tomllib.TOMLDecodeError as exc:
                raise ValueError(f"{p}: not valid TOML: {exc}") from exc
        if not isinstance(data, dict):
            raise ValueError(f"{p}: the top level must be a table")
        return cls.from_dict(data, where=str(p))

    def with_(self, **changes: Any) -> Trip:
        return replace(self, **changes)


def _extent(item: TrackItem) -> float:
    from railfbg.sim.profile import item_extent

    return float(item_extent(item))


# --- the vertical acceleration of both wheels, section by section --------------------------------


@dataclass(frozen=True)
class SectionPlan:
    """Section ``index`` of a trip in simulator samples: its samples are ``[begin, end)``; it is
    simulated over ``[sim_begin, sim_end)`` (``lead`` before, ``fade`` after)."""

    index: int
    begin: int
    end: int
    sim_begin: int
    sim_end: int


def section_plans(trip: Trip) -> list[SectionPlan]:
    """The sections of ``trip`` in order.

    The simulator lays its sleepers from the start of the rail it meshes (half a bay in from
    its margin), so each section's simulated start is moved back to a whole number of sleeper
    bays from the trip start (to the nearest sample, under 1 mm): every section then sees the
    sleepers where the whole track has them. Without this the sleeper-passing excitation
    changes phase at every section and the sections disagree by ~15 % rms.
    """
    from railfbg.sim.params import get_preset

    n = trip.n_sim_samples()
    per_m = trip.sim_rate / trip.speed
    bay = get_preset(trip.preset).track.sleeper_spacing
    step = max(1, round(trip.section_length * per_m))
    lead, fade = round(trip.lead * per_m), round(trip.fade * per_m)
    plans = []
    for k, begin in enumerate(range(0, n, step)):
        end = min(begin + step, n)
        sim_begin = max(0, begin - lead)
        bays = math.floor(sim_begin / per_m / bay + 1e-9)
        sim_begin = min(sim_begin, round(bays * bay * per_m))
        plans.append(SectionPlan(k, begin, end, sim_begin, min(n, end + fade)))
    return plans


def simulate_section(trip: Trip, rail: str, plan: SectionPlan) -> npt.NDArray[np.float64]:
    """Vertical wheel (axle-box) acceleration, m/s^2 up-positive, at simulator samples
    ``[plan.sim_begin, plan.sim_end)`` of ``rail`` (a module-level function: it runs in a
    worker process too)."""
    import warnings

    from railfbg.sim.solver import simulate

    start_m = plan.sim_begin * trip.speed / trip.sim_rate
    duration = (plan.sim_end - plan.sim_begin) / trip.sim_rate
    scenario = trip.scenario(rail, start_m, duration)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        result = simulate(scenario)
    acc = np.asarray(result.acceleration["wheel"], dtype=np.float64)
    want = plan.sim_end - plan.sim_begin
    if acc.size < want:  # the simulator's floor() can drop the last sample
        acc = np.concatenate([acc, np.full(want - acc.size, acc[-1] if acc.size else 0.0)])
    return acc[:want]


def stitch(
    previous_tail: npt.NDArray[np.float64] | None,
    plan: SectionPlan,
    section: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The samples ``[plan.begin, plan.end)`` of a section, its start cross-faded with the tail
    the previous section simulated past its end; returns (samples, this section's tail)."""
    own = section[plan.begin - plan.sim_begin : plan.end - plan.sim_begin].copy()
    tail = section[plan.end - plan.sim_begin :]
    if previous_tail is not None and previous_tail.size:
        k = min(previous_tail.size, own.size)
        w = (np.arange(k) + 0.5) / k
        own[:k] = (1.0 - w) * previous_tail[:k] + w * own[:k]
    return own, tail
