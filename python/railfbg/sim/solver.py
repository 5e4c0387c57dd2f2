"""simulate(scenario): build the track, start from the static equilibrium, integrate, resample.

The pass starts from the static equilibrium of the whole system with the wheel at its start
position (rail, pads, sleepers and ballast under self-weight and the wheel load; Hertz spring at
its static compression (W/C_H)^(2/3); suspension springs at m g / k), so there is no start-up
transient to cut. The integrator runs at ``output_rate * substeps`` Hz (step <= ``max_step``);
outputs are brought to ``output_rate`` with a zero-phase anti-alias FIR (scipy resample_poly's
filter, in :mod:`railfbg.sim.resample`).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railfbg.sim import irregularity, kernel
from railfbg.sim.mesh import Mesh, build_mesh
from railfbg.sim.params import GRAVITY, TrackParams, VehicleParams, check_positive, get_preset
from railfbg.sim.profile import LABELS, Profile, build_profile, item_extent, labels_at
from railfbg.sim.resample import decimate
from railfbg.sim.result import SimResult
from railfbg.sim.scenario import Scenario

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Model:
    """Everything :func:`simulate` builds before integrating (exposed for tests and sweeps)."""

    scenario: Scenario
    vehicle: VehicleParams
    track: TrackParams
    mesh: Mesh
    profile: Profile
    dt: float
    substeps: int
    x_path: FloatArray
    d_path: FloatArray
    s_path: FloatArray


def resolve_params(scenario: Scenario) -> tuple[VehicleParams, TrackParams]:
    """Preset + payload + overrides, checked."""
    preset = get_preset(scenario.preset)
    vehicle = replace(
        preset.vehicle, carbody_mass=preset.vehicle.carbody_mass + scenario.payload / 8
    )
    track = preset.track
    for key, value in scenario.overrides.items():
        part, name = key.split(".", 1)
        target: Any = vehicle if part == "vehicle" else track
        names = {f.name for f in fields(target)}
        if name not in names:
            raise ValueError(f"overrides: {key!r} is not a field (known: {sorted(names)})")
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"overrides.{key} must be a finite number >= 0, got {value!r}")
        if part == "vehicle":
            vehicle = replace(vehicle, **{name: float(value)})
        else:
            track = replace(track, **{name: float(value)})
    check_positive(
        "vehicle",
        carbody_mass=vehicle.carbody_mass,
        bolster_mass=vehicle.bolster_mass,
        wheel_mass=vehicle.wheel_mass,
        k1=vehicle.k1,
        k2=vehicle.k2,
        hertz_constant=vehicle.hertz_constant,
        wheel_radius=vehicle.wheel_radius,
    )
    check_positive(
        "track",
        young_modulus=track.young_modulus,
        second_moment=track.second_moment,
        area=track.area,
        density=track.density,
        sleeper_spacing=track.sleeper_spacing,
        sleeper_mass=track.sleeper_mass,
        pad_k0=track.pad_k0,
        ballast_k0=track.ballast_k0,
    )
    return vehicle, track


def build_model(scenario: Scenario) -> Model:
    """Mesh, profile and wheel path for ``scenario`` (validated here)."""
    scenario.validate()
    vehicle, track = resolve_params(scenario)
    nm = scenario.numerics
    bay = track.sleeper_spacing
    duration = scenario.sim_duration
    x_first = scenario.start_position
    x_last = x_first + scenario.speed * duration
    margin = (max(nm.window_behind, nm.window_ahead, nm.margin_bays) + 1) * bay
    x_lo, x_hi = x_first - margin, x_last + margin
    breaks = [
        (it.position, it.param("gap"))
        for it in scenario.items
        if it.kind == "break" and not it.held
    ]
    mesh = build_mesh(track, x_lo, x_hi, breaks, nm.elements_per_bay)
    background = None
    if scenario.irregularity is not None:
        # Generated on a frame fixed by the track (not by this pass's start and duration), so
        # a seed is one track: passes at other speeds or over parts of it see the same profile.
        f_lo, f_hi = -margin, scenario.track_length + margin
        frame = irregularity.generate(
            scenario.irregularity, f_hi - f_lo, nm.profile_step, scenario.seed
        )
        n = int(np.ceil((x_hi - x_lo) / nm.profile_step)) + 1
        xs = x_lo + nm.profile_step * np.arange(n)
        background = np.interp(xs, f_lo + nm.profile_step * np.arange(frame.size), frame)
    profile = build_profile(
        scenario.items, x_lo, x_hi, nm.profile_step, vehicle.wheel_radius, background
    )
    substeps = max(1, math.ceil(1.0 / (scenario.output_rate * nm.max_step) - 1e-9))
    dt = 1.0 / (scenario.output_rate * substeps)
    n_out = math.floor(duration * scenario.output_rate + 1e-9)
    nsteps = n_out * substeps
    x_path = (x_first + scenario.speed * dt * np.arange(nsteps + 1)).astype(np.float64)
    d_path, s_path = profile.at(x_path)
    return Model(scenario, vehicle, track, mesh, profile, dt, substeps, x_path, d_path, s_path)


def _element_dofs(mesh: Mesh) -> NDArray[np.int64]:
    na = mesh.node_dof[mesh.elem_nodes[:, 0]]
    nb = mesh.node_dof[mesh.elem_nodes[:, 1]]
    return np.stack([na, na + 1, nb, nb + 1], axis=1).astype(np.int64)


def _vehicle_matrices(v: VehicleParams) -> tuple[FloatArray, FloatArray, FloatArray]:
    m = np.array([v.wheel_mass, v.bolster_mass, v.carbody_mass])
    k = np.array([[v.k1, -v.k1, 0.0], [-v.k1, v.k1 + v.k2, -v.k2], [0.0, -v.k2, v.k2]])
    c = np.array([[v.c1, -v.c1, 0.0], [-v.c1, v.c1 + v.c2, -v.c2], [0.0, -v.c2, v.c2]])
    return m, k, c


STATIC_TOLERANCE_M = 1e-9
"""Newton's last correction (m) that ends the static solve. 1e-14 m was below what round-off
lets some tracks reach: a broken rail on a long mesh settles at 1e-13..1e-10 m and never got
there (a 134 mm break at 40 m/s on an 84 m track; a 64 mm break at 30 m/s on a 64 m track). 1 nm
is 1e-6 of the static deflection (~1 mm) and far below any effect on the pass."""


def static_state(model: Model, load: float, x_load: float) -> FloatArray:
    """Static track displacement (m, down) under gravity and a wheel load (N) at ``x_load``."""
    mesh = model.mesh
    tr = model.track
    edofs = _element_dofs(mesh)
    e, xi, _ = _locate_on_rail(mesh, x_load, x_load)
    nsh = np.empty(4)
    kernel.shape(xi, float(mesh.elem_len[e]), nsh)
    u = np.zeros(mesh.n_dof)
    its = kernel.static_track(
        u, mesh.stiffness, mesh.gravity, mesh.fixed, mesh.sleeper_wdof, mesh.sleeper_sdof,
        np.array([tr.pad_k0, tr.pad_k2]), np.array([tr.ballast_k0, tr.ballast_k2]),
        edofs[e].copy(), nsh, float(load), STATIC_TOLERANCE_M, 60,
    )  # fmt: skip
    if its > 60:
        raise RuntimeError("static equilibrium of the track did not converge")
    return u


def integrate(model: Model) -> tuple[FloatArray, dict[str, Any]]:
    """Run the compiled integrator; returns the per-step record (see :func:`kernel.run`)."""
    mesh, tr, veh, nm = model.mesh, model.track, model.vehicle, model.scenario.numerics
    load = veh.wheel_load
    u = static_state(model, load, float(model.s_path[0]))
    edofs = _element_dofs(mesh)
    e, xi, _ = _locate_on_rail(mesh, float(model.x_path[0]), float(model.s_path[0]))
    nsh = np.empty(4)
    kernel.shape(xi, float(mesh.elem_len[e]), nsh)
    w_p = float(nsh @ u[edofs[e]])
    delta0 = (load / veh.hertz_constant) ** (2.0 / 3.0)
    zw = w_p + float(model.d_path[0]) + delta0
    zb = zw + (veh.carbody_mass + veh.bolster_mass) * GRAVITY / veh.k1
    zc = zb + veh.carbody_mass * GRAVITY / veh.k2
    z = np.array([zw, zb, zc])
    vm, vk, vc = _vehicle_matrices(veh)
    c_a = 1.0 / (nm.beta * model.dt**2)
    c_v = nm.gamma / (nm.beta * model.dt)
    a0 = mesh.stiffness + c_v * mesh.damping + c_a * mesh.mass
    sl_node = np.searchsorted(mesh.node_dof, mesh.sleeper_wdof).astype(np.int64)
    d_corner = np.array(
        [[model.profile.depth_at(a), model.profile.depth_at(b)] for a, b in mesh.seg_x]
    )
    bay = tr.sleeper_spacing
    reach = veh.wheel_radius + 2 * float(mesh.elem_len.max())
    back = max(nm.window_behind * bay, reach)
    ahead = max(nm.window_ahead * bay, reach)
    out = np.zeros((model.x_path.size, 14))
    t0 = time.perf_counter()
    failures = kernel.run(
        u, np.zeros(mesh.n_dof), np.zeros(mesh.n_dof), z, np.zeros(3), np.zeros(3),
        a0, mesh.stiffness, mesh.mass, np.array([tr.pad_c, tr.ballast_c]), mesh.gravity,
        mesh.fixed,
        mesh.node_x, mesh.node_dof, mesh.sleeper_wdof, mesh.sleeper_sdof, sl_node,
        np.array([tr.pad_k0, tr.pad_k2]), np.array([tr.ballast_k0, tr.ballast_k2]),
        mesh.seg_x, mesh.seg_elem, mesh.elem_x0, mesh.elem_len, edofs, d_corner,
        vm, vk, vc, veh.hertz_constant, veh.wheel_radius,
        model.x_path, model.s_path, model.d_path,
        model.dt, nm.beta, nm.gamma, back, ahead, nm.tolerance, nm.max_iterations,
        nm.refactor_every, out,
    )  # fmt: skip
    info = {
        "dt": model.dt,
        "substeps": model.substeps,
        "newton_failures": int(failures),
        "mean_newton_iterations": float(out[1:, 12].mean()) if out.shape[0] > 1 else 0.0,
        "factorisations_per_step": float(out[-1, 13]) / max(out.shape[0] - 1, 1),
        "integrate_seconds": time.perf_counter() - t0,
        # At the integrator's rate: the outputs are band-limited to output_rate, so an impact's
        # force peak is lower there, and rings below zero around it and around a landing.
        "peak_contact_force": float(out[:, 9].max()),
        "airborne_seconds": float(np.count_nonzero(out[1:, 11] == 0) * model.dt),
        "n_dof": int(mesh.n_dof),
        "static_hertz_compression": delta0,
        "wheel_load": load,
    }
    return out, info


def _locate_on_rail(mesh: Mesh, x_o: float, s_star: float) -> tuple[int, float, float]:
    dist = np.maximum(np.maximum(mesh.seg_x[:, 0] - x_o, x_o - mesh.seg_x[:, 1]), 0.0)
    seg = int(np.argmin(dist))
    e, xi, xp = kernel.locate(mesh.seg_x, mesh.seg_elem, mesh.elem_x0, mesh.elem_len, seg, s_star)
    return int(e), float(xi), float(xp)


def simulate(scenario: Scenario) -> SimResult:
    """Simulate one pass of ``scenario``; see :class:`SimResult` for what comes back."""
    model = build_model(scenario)
    out, info = integrate(model)
    finite = np.isfinite(out[:, :11]).all(axis=1)
    if not finite.all():
        # NaN does not fail a convergence test (every comparison with it is false), so a
        # diverged pass would otherwise come back as a record of NaNs, silently.
        k = int(np.argmin(finite))
        raise RuntimeError(
            f"simulate: the solution is not finite from step {k} (t = {k * model.dt:.6f} s, "
            f"x = {model.x_path[k]:.3f} m) on: the integration diverged (check the overrides "
            "and numerics)"
        )
    if info["newton_failures"]:
        warnings.warn(
            f"simulate: {info['newton_failures']} of {out.shape[0] - 1} steps did not converge "
            f"to numerics.tolerance={scenario.numerics.tolerance} m within "
            f"{scenario.numerics.max_iterations} iterations",
            RuntimeWarning,
            stacklevel=2,
        )
    q = model.substeps
    # All eleven signal columns through one anti-alias filter (resample_poly's, to round-off).
    sig = decimate(out, q, columns=11)

    def down(col: int) -> FloatArray:
        return np.asarray(sig[:, col], dtype=np.float64)

    x = model.x_path[::q]
    t = np.arange(x.size) / scenario.output_rate
    names = ("wheel", "bolster", "carbody")
    # Internally downward-positive; outputs are up-positive.
    disp = {b: -down(i) for i, b in enumerate(names)}
    vel = {b: -down(3 + i) for i, b in enumerate(names)}
    acc = {b: -down(6 + i) for i, b in enumerate(names)}
    items = [
        {
            "kind": it.kind,
            "category": it.category,
            "start": it.position,
            "end": it.position + item_extent(it),
            "params": {k: it.param(k) for k in sorted(_param_names(it.kind))},
            **({"held": True} if it.held else {}),
        }
        for it in scenario.items
    ]
    return SimResult(
        t=t,
        x=x,
        displacement=disp,
        velocity=vel,
        acceleration=acc,
        contact_force=down(9),
        rail_deflection=-down(10),
        contact_count=out[::q, 11].astype(np.int16),
        labels=labels_at(scenario.items, x),
        label_names=LABELS,
        items=items,
        fs=scenario.output_rate,
        scenario=scenario.to_dict(),
        info=info,
    )


def _param_names(kind: str) -> set[str]:
    from railfbg.sim.scenario import ITEM_KINDS

    return set(ITEM_KINDS[kind][1])
