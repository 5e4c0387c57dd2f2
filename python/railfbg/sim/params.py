"""Vehicle and track parameters, and the named presets.

All values are SI (kg, N/m, N s/m, m, Pa). The vehicle is the paper's single-wheel model of a
three-piece freight bogie, per wheel:

- ``wheel_mass``: wheel + 1/2 axle + 1/2 side frame (the side frame sits on the axle through the
  bearing adapter with no suspension, so it moves with the wheel);
- ``k1, c1``: the spring nest and friction wedges between side frame and bolster (the paper calls
  this the "primary" suspension; on a three-piece bogie it is the only suspension);
- ``bolster_mass``: 1/4 bolster;
- ``k2, c2``: the centre plate between bolster and car body (the paper's "secondary" suspension:
  its 1.75e9 N/m is a stiff bowl contact, not a spring nest);
- ``carbody_mass``: 1/8 car body with its payload.

Pad and ballast follow Table 1's stiffening laws, read as *tangent* stiffness in MN/m with the
compression x in metres: ``k(x) = k0 + k2 * x**2`` (N/m), so the force is
``F(x) = k0 x + k2 x**3 / 3``. See docs/simulator.md for why this reading is the only one that
gives a physical stiffness at the static load.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

GRAVITY = 9.81


def jenkins_hertz_constant(wheel_radius: float) -> float:
    """Hertz constant C_H (N/m^1.5) of a new conical tread on a rail, from Jenkins et al. (1974).

    delta = G * F^(2/3) with G = 4.57e-8 * R^-0.149 (m/N^(2/3), R in m), so C_H = G^-1.5.
    A 0.4826 m wheel gives about 8.7e10 N/m^1.5.
    """
    if wheel_radius <= 0:
        raise ValueError(f"wheel_radius must be > 0 m, got {wheel_radius!r}")
    g = 4.57e-8 * wheel_radius**-0.149
    return float(g**-1.5)


@dataclass(frozen=True)
class VehicleParams:
    """Per-wheel lumped vehicle (masses kg, stiffness N/m, damping N s/m, radius m)."""

    carbody_mass: float
    bolster_mass: float
    wheel_mass: float
    k1: float
    c1: float
    k2: float
    c2: float
    hertz_constant: float
    wheel_radius: float

    @property
    def wheel_load(self) -> float:
        """Static wheel load (N): all three masses under gravity."""
        return (self.carbody_mass + self.bolster_mass + self.wheel_mass) * GRAVITY


@dataclass(frozen=True)
class TrackParams:
    """Rail (Euler-Bernoulli beam) and the discrete sleeper supports under it.

    ``pad_k0``/``pad_k2`` and ``ballast_k0``/``ballast_k2`` are the constant (N/m) and quadratic
    (N/m^3) terms of the tangent stiffness laws; set the ``*_k2`` to 0 for linear supports.
    """

    young_modulus: float = 2.1e11
    second_moment: float = 30.55e-6
    area: float = 7.69e-3
    density: float = 7850.0
    sleeper_spacing: float = 0.65
    sleeper_mass: float = 40.0
    pad_k0: float = 52e6
    pad_k2: float = 6.24e8 * 1e6
    pad_c: float = 3.0e6
    ballast_k0: float = 22.75e6
    ballast_k2: float = 2.60e8 * 1e6
    ballast_c: float = 6.0e5

    @property
    def mass_per_length(self) -> float:
        """Rail mass per metre (kg/m)."""
        return self.density * self.area

    @property
    def bending_stiffness(self) -> float:
        """EI (N m^2)."""
        return self.young_modulus * self.second_moment


@dataclass(frozen=True)
class Preset:
    """A named, documented parameter set."""

    name: str
    vehicle: VehicleParams
    track: TrackParams = field(default_factory=TrackParams)
    note: str = ""


# Table 1 verbatim (including its Hertz constant and its damping values).
_PAPER_VEHICLE = VehicleParams(
    carbody_mass=16.5e3,
    bolster_mass=184.0,
    wheel_mass=1072.0,
    k1=4.52e6,
    c1=5.5e4,
    k2=1.75e9,
    c2=8.85e3,
    hertz_constant=3.5e8,
    wheel_radius=0.4826,
)

# Freight track: Table 1's UIC 60 rail and stiffening pad/ballast laws, but pad and ballast
# damping at the values measured on ballasted track (Zhai's 7.5e4 / 5.88e4 N s/m): Table 1's
# 3e6 N s/m pad damper would lock the pad solid above ~10 Hz.
_FREIGHT_TRACK = TrackParams(pad_c=7.5e4, ballast_c=6.0e4)

_FREIGHT_LOADED = VehicleParams(
    # 286k lb (129.7 t) gross car: 8.6 t of bogies, the rest car body and lading over 8 wheels.
    carbody_mass=15.1e3,
    bolster_mass=184.0,
    wheel_mass=1072.0,
    k1=4.52e6,
    c1=5.5e4,
    k2=1.75e9,
    c2=8.85e3,
    hertz_constant=jenkins_hertz_constant(0.4826),
    wheel_radius=0.4826,
)

_FREIGHT_EMPTY = replace(
    _FREIGHT_LOADED,
    # 29 t tare: (29 - 8.6) t / 8 of car body per wheel.
    carbody_mass=2.55e3,
    # Two-stage nests: only the outer (empty-car) coils carry an empty body.
    k1=2.2e6,
    # Friction-wedge damping scales with the spring force the wedges ride on.
    c1=2.0e4,
)

PRESETS: dict[str, Preset] = {
    "paper": Preset(
        "paper",
        _PAPER_VEHICLE,
        TrackParams(),
        "Table 1 of the paper verbatim (C_H = 3.5e8 N/m^1.5 gives ~6 mm static indentation).",
    ),
    "freight_loaded": Preset(
        "freight_loaded",
        _FREIGHT_LOADED,
        _FREIGHT_TRACK,
        "286k lb loaded car, Jenkins Hertz constant, measured pad/ballast damping.",
    ),
    "freight_empty": Preset(
        "freight_empty",
        _FREIGHT_EMPTY,
        _FREIGHT_TRACK,
        "Same car empty (29 t tare), outer coils only, lighter wedge damping.",
    ),
}

DEFAULT_PRESET = "freight_loaded"


@dataclass(frozen=True)
class RailSection:
    """A rail's cross-section: ``area`` (m^2) and ``second_moment`` about the horizontal axis
    (m^4); its mass per metre follows from the steel's density."""

    area: float
    second_moment: float

    def overrides(self) -> dict[str, float]:
        """Scenario ``overrides`` that put this section in the track."""
        return {"track.area": self.area, "track.second_moment": self.second_moment}


# Published section properties (EN 13674-1 for the UIC/EN profiles; AREMA for the RE and the
# ARA-A sections, converted from in^2 and in^4).
RAIL_SECTIONS: dict[str, RailSection] = {
    "UIC60": RailSection(7.670e-3, 30.55e-6),  # 60E1, 60.2 kg/m
    "136RE": RailSection(8.613e-3, 39.50e-6),  # 67.6 kg/m: 13.35 in^2, 94.9 in^4
    "UIC54": RailSection(6.977e-3, 23.46e-6),  # 54E1, 54.8 kg/m
    "115RE": RailSection(7.258e-3, 27.30e-6),  # 56.9 kg/m: 11.25 in^2, 65.6 in^4
    "90ARA": RailSection(5.697e-3, 16.11e-6),  # 90 lb ARA-A, 44.6 kg/m: 8.83 in^2, 38.7 in^4
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; a ValueError lists the known names otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        known = ", ".join(sorted(PRESETS))
        raise ValueError(f"preset: unknown preset {name!r} (known: {known})") from None


def check_positive(where: str, **values: float) -> None:
    """Raise ValueError naming ``where.field`` and the value for any value not finite and > 0."""
    for key, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{where}.{key} must be a finite number > 0, got {value!r}")
