"""Scenario: what one pass of one wheel over a stretch of track looks like (TOML or JSON).

Positions are metres along the track from its origin, in the direction of travel; the wheel
centre starts at ``start_position`` and moves at constant ``speed`` (m/s). Example TOML::

    speed = 15.65
    preset = "freight_loaded"
    payload = 0.0            # extra lading of the whole car, kg (spread over 8 wheels)
    track_length = 20.0
    output_rate = 1000.0
    seed = 7

    [irregularity]
    psd = "fra"
    track_class = 4

    [[items]]
    kind = "squat"
    position = 6.3
    depth = 0.5e-3
    length = 0.04

    [[items]]
    kind = "break"
    position = 12.0
    gap = 0.05
"""

from __future__ import annotations

import itertools
import json
import math
import sys
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from railfbg.sim.params import DEFAULT_PRESET, PRESETS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# kind -> (what it is, default parameters). Lengths m, depths m (down), angles rad.
ITEM_KINDS: dict[str, tuple[str, dict[str, float]]] = {
    "crack": ("defect", {"depth": 1.0e-3, "length": 0.02}),
    "squat": ("defect", {"depth": 0.5e-3, "length": 0.04}),
    "break": ("defect", {"gap": 0.05, "step": 0.0}),
    "battered_joint": ("defect", {"gap": 0.008, "depth": 1.5e-3, "length": 0.08}),
    "dipped_joint": ("defect", {"gap": 0.008, "angle": 0.005, "length": 1.0}),
    "bolted_joint": ("feature", {"gap": 0.006, "step": 0.3e-3, "angle": 0.003, "length": 1.0}),
    "frog": ("feature", {"depth": 2.0e-3, "length": 0.45}),
    "switch": ("feature", {"depth": 1.0e-3, "length": 0.6}),
    "corrugation": ("feature", {"depth": 0.1e-3, "length": 2.0, "wavelength": 0.05}),
    # A flat on the wheel: it strikes the rail once a turn, ``count`` times from ``position``.
    "wheel_flat": (
        "feature",
        {"depth": 0.3e-3, "length": 0.05, "circumference": 3.032, "count": 8.0},
    ),
}

# Ranges a value must fall in (a wrong unit, mm for m, lands outside).
_RANGES: dict[str, tuple[float, float]] = {
    "depth": (0.0, 0.05),
    "length": (1e-3, 50.0),
    "gap": (1e-3, 0.15),
    "angle": (0.0, 0.1),
    "step": (-0.01, 0.01),
    "wavelength": (0.01, 5.0),
    "circumference": (1.5, 4.5),
    "count": (1.0, 1000.0),
}


@dataclass(frozen=True)
class TrackItem:
    """A defect or track feature at ``position`` (m, where the wheel first meets it).

    Parameters not given take the defaults of ``ITEM_KINDS[kind]``. ``depth`` (m) is how far
    the surface lies below nominal; ``gap`` (m) a joint or break opening; ``angle`` (rad) a dip
    angle; ``step`` (m) the height by which the far rail end lies below the near one (negative:
    above, the wheel strikes it). A break's rail is cut into two free-ended beams, unless
    ``held`` (the ends held in line, e.g. by a clamp or the fastenings either side: the rail
    stays continuous in bending and only its running surface has the gap). A ``wheel_flat``
    recurs every ``circumference`` m of travel, ``count`` times.
    """

    kind: str
    position: float
    depth: float | None = None
    length: float | None = None
    gap: float | None = None
    angle: float | None = None
    step: float | None = None
    wavelength: float | None = None
    circumference: float | None = None
    count: float | None = None
    held: bool | None = None

    def param(self, name: str) -> float:
        value = getattr(self, name)
        if value is None:
            return ITEM_KINDS[self.kind][1][name]
        return float(value)

    @property
    def category(self) -> str:
        """``"defect"`` or ``"feature"``."""
        return ITEM_KINDS[self.kind][0]


@dataclass(frozen=True)
class Irregularity:
    """Random vertical profile: ``psd`` in {"fra", "ore", "chinese", "tbt3352"},
    ``track_class`` 1-6 (FRA), ``grade`` "low"/"high" (ORE B176) or "left"/"right" (the rail
    of the Chinese trunk-line fit, which is published per rail, not per quality grade; unused by
    "tbt3352", China's high-speed ballastless track spectrum, defined for 2-200 m), generated
    between ``min_wavelength`` and ``max_wavelength`` (m)."""

    psd: str = "fra"
    track_class: int = 4
    grade: str = "low"
    min_wavelength: float = 0.5
    max_wavelength: float = 50.0
    scale: float = 0.25


@dataclass(frozen=True)
class Numerics:
    """Discretisation: time step (s), elements per sleeper bay, the solved window of rail
    behind and ahead of the wheel (in bays), Newmark parameters, Newton tolerance (m, on the
    last correction; the error left is ~1/100 of it), steps between refactorisations."""

    max_step: float = 9.1e-5
    elements_per_bay: int = 3
    window_behind: float = 8.0
    window_ahead: float = 8.0
    margin_bays: int = 8
    beta: float = 0.25
    gamma: float = 0.5
    tolerance: float = 1e-10
    max_iterations: int = 30
    refactor_every: int = 25
    profile_step: float = 1.0e-3


@dataclass(frozen=True)
class Scenario:
    """One pass; see the module docstring. SI units."""

    speed: float = 15.65
    preset: str = DEFAULT_PRESET
    payload: float = 0.0
    track_length: float = 10.0
    duration: float | None = None
    start_position: float = 0.0
    output_rate: float = 1000.0
    seed: int = 0
    items: tuple[TrackItem, ...] = ()
    irregularity: Irregularity | None = None
    numerics: Numerics = field(default_factory=Numerics)
    overrides: dict[str, float] = field(default_factory=dict)
    tags: dict[str, Any] = field(default_factory=dict)
    """Free labels carried with the pass (strings and numbers; the simulation ignores them):
    a randomised corpus records what it drew here, for held-out evaluation."""

    @property
    def sim_duration(self) -> float:
        """Simulated time (s): ``duration`` or the time to cover ``track_length``."""
        if self.duration is not None:
            return float(self.duration)
        return float((self.track_length - self.start_position) / self.speed)

    def validate(self) -> None:
        """Raise ValueError naming the field and the value for anything out of range."""
        check_number("speed", self.speed, 0.1, 150.0)
        if self.preset not in PRESETS:
            raise ValueError(f"preset: unknown preset {self.preset!r} (known: {sorted(PRESETS)})")
        check_number("payload", self.payload, 0.0, 2.0e5)
        check_number("track_length", self.track_length, 0.5, 5000.0)
        check_number("start_position", self.start_position, 0.0, self.track_length)
        if self.duration is not None:
            check_number("duration", self.duration, 1e-3, 600.0)
        check_number("output_rate", self.output_rate, 10.0, 1.0e5)
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        end = self.start_position + self.speed * self.sim_duration
        for i, item in enumerate(self.items):
            where = f"items[{i}]"
            if item.kind not in ITEM_KINDS:
                raise ValueError(
                    f"{where}.kind: unknown kind {item.kind!r} (known: {sorted(ITEM_KINDS)})"
                )
            check_number(f"{where}.position", item.position, 0.0, self.track_length)
            for name in ITEM_KINDS[item.kind][1]:
                lo, hi = _RANGES[name]
                check_number(f"{where}.{name}", item.param(name), lo, hi)
            if item.kind == "break" and not 0.005 <= item.param("gap") <= 0.15:
                raise ValueError(f"{where}.gap must be in [0.005, 0.15] m, got {item.gap!r}")
            if item.held is not None and (item.kind != "break" or not isinstance(item.held, bool)):
                raise ValueError(f"{where}.held: true or false, and only for a break")
        breaks = sorted(it.position for it in self.items if it.kind == "break" and not it.held)
        for b0, b1 in itertools.pairwise(breaks):
            if b1 - b0 < 1.0:
                raise ValueError(f"items: breaks at {b0} m and {b1} m are closer than 1 m")
        if end > self.track_length + 1e-9:
            raise ValueError(
                f"duration: the wheel would reach {end:.3f} m, past track_length "
                f"{self.track_length} m"
            )
        if self.irregularity is not None:
            irr = self.irregularity
            if irr.psd not in ("fra", "ore", "chinese", "tbt3352"):
                raise ValueError(
                    "irregularity.psd must be 'fra', 'ore', 'chinese' or 'tbt3352', got "
                    f"{irr.psd!r}"
                )
            if irr.psd == "tbt3352" and not (
                irr.min_wavelength >= 2.0 - 1e-9 and irr.max_wavelength <= 200.0 + 1e-9
            ):
                # The standard's fit covers 2-200 m; shorter waves are other irregularities
                # (joints, corrugation: items), longer ones are not managed by it.
                raise ValueError(
                    "irregularity.min_wavelength/max_wavelength must lie in 2..200 m for psd "
                    f"'tbt3352' (the spectrum is defined there), got {irr.min_wavelength!r}.."
                    f"{irr.max_wavelength!r}"
                )
            if irr.psd == "fra" and irr.track_class not in range(1, 7):
                raise ValueError(f"irregularity.track_class must be 1..6, got {irr.track_class!r}")
            if irr.psd == "ore" and irr.grade not in ("low", "high"):
                raise ValueError(f"irregularity.grade must be 'low' or 'high', got {irr.grade!r}")
            if irr.psd == "chinese" and irr.grade not in ("left", "right"):
                raise ValueError(
                    f"irregularity.grade must be 'left' or 'right' for psd 'chinese' (the fit is "
                    f"per rail), got {irr.grade!r}"
                )
            if irr.psd == "chinese" and irr.max_wavelength > 50.0 + 1e-9:
                # The right-rail fit's denominator crosses zero near 61 m (a pole, then a
                # negative PSD): the rational fit says nothing physical beyond ~50 m.
                raise ValueError(
                    f"irregularity.max_wavelength must be <= 50 m for psd 'chinese', got "
                    f"{irr.max_wavelength!r}"
                )
            check_number("irregularity.min_wavelength", irr.min_wavelength, 0.05, 10.0)
            check_number("irregularity.max_wavelength", irr.max_wavelength, irr.min_wavelength, 1e3)
            check_number("irregularity.scale", irr.scale, 0.0, 10.0)
        nm = self.numerics
        check_number("numerics.max_step", nm.max_step, 1e-6, 1e-3)
        if not isinstance(nm.elements_per_bay, int) or not 1 <= nm.elements_per_bay <= 64:
            raise ValueError(
                f"numerics.elements_per_bay must be an integer 1..64, got {nm.elements_per_bay!r}"
            )
        for name in ("max_iterations", "refactor_every", "margin_bays"):
            value = getattr(nm, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 10000:
                raise ValueError(f"numerics.{name} must be an integer 1..10000, got {value!r}")
        check_number("numerics.tolerance", nm.tolerance, 1e-16, 1e-6)
        check_number("numerics.beta", nm.beta, 0.2, 0.5)
        check_number("numerics.gamma", nm.gamma, 0.5, 1.0)
        check_number("numerics.profile_step", nm.profile_step, 1e-4, 0.01)
        check_number("numerics.window_behind", nm.window_behind, 2.0, 1e4)
        check_number("numerics.window_ahead", nm.window_ahead, 2.0, 1e4)
        if not isinstance(self.tags, dict) or not all(
            isinstance(k, str) and isinstance(v, (str, int, float, bool))
            for k, v in self.tags.items()
        ):
            raise ValueError(f"tags must map names to strings or numbers, got {self.tags!r}")
        for key in self.overrides:
            if key.split(".", 1)[0] not in ("vehicle", "track") or "." not in key:
                raise ValueError(
                    f"overrides: key {key!r} must be 'vehicle.<field>' or 'track.<field>'"
                )

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON/TOML-able)."""
        d = asdict(self)
        d["items"] = [{k: v for k, v in it.items() if v is not None} for it in d["items"]]
        if d["duration"] is None:
            del d["duration"]
        if d["irregularity"] is None:
            del d["irregularity"]
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scenario:
        """Build from a plain dict; unknown keys are a ValueError naming them."""
        data = dict(data)
        check_fields("scenario", data, cls)
        items = []
        for i, raw in enumerate(data.pop("items", [])):
            if not isinstance(raw, dict) or "kind" not in raw or "position" not in raw:
                raise ValueError(f"items[{i}] needs at least 'kind' and 'position', got {raw!r}")
            check_fields(f"items[{i}]", raw, TrackItem)
            items.append(TrackItem(**raw))
        irr = data.pop("irregularity", None)
        num = data.pop("numerics", None)
        kwargs: dict[str, Any] = dict(data)
        kwargs["items"] = tuple(items)
        if irr is not None:
            check_fields("irregularity", irr, Irregularity)
            kwargs["irregularity"] = Irregularity(**irr)
        if num is not None:
            check_fields("numerics", num, Numerics)
            kwargs["numerics"] = Numerics(**num)
        scenario = cls(**kwargs)
        scenario.validate()
        return scenario

    @classmethod
    def load(cls, path: str | Path) -> Scenario:
        """Read a ``.toml`` or ``.json`` scenario file."""
        p = Path(path)
        text = p.read_text()
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            try:
                data = tomllib.loads(text)
            except tomllib.TOMLDecodeError as exc:
                raise ValueError(f"{p}: not valid TOML: {exc}") from exc
        if not isinstance(data, dict):
            raise ValueError(f"{p}: the top level must be a table")
        return cls.from_dict(data)


def check_fields(where: str, data: dict[str, Any], klass: type) -> None:
    """ValueError naming ``where`` and the unknown keys if ``data`` has any not in ``klass``."""
    names = {f.name for f in fields(klass)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown} (known: {sorted(names)})")


def check_number(name: str, value: object, lo: float, hi: float) -> None:
    """ValueError naming ``name`` unless ``value`` is a finite number in [lo, hi]."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or not lo <= value <= hi
    ):
        raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {value!r}")
