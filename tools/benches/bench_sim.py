#!/usr/bin/env python3
"""Simulator speed: simulated seconds per wall second of one converged pass, on one core.

Figures (one JSON line each, see tools/bench):
- the paper's broken-rail pass (0.5 s, 102 mm gap, 15.65 m/s, 1 kHz output), wall and CPU time;
- a typical 2 s freight pass (25 m/s, FRA class 4 profile, a squat and a bolted joint), same;
- passes per hour of the 2 s pass on one core;
- `run_sweep` over 40 such passes on all cores and in one process (wall clock, so it shrinks
  when other work shares the machine: the load average is printed beside it), and what the
  cores would do if idle, from the CPU time one shard costs; the CPU time a pass costs in the
  pool's workers against that; and a sweep of the default 50-pass shards, one per core.
Baseline, in the same run: scipy.integrate.solve_ivp (RK45, the naive way; BDF with a
finite-difference Jacobian is slower still: the consistent mass matrix makes M^-1 K dense) on
the very same equations (same mesh, pads, ballast, Hertz contact, vehicle), the whole rail
solved (no moving window), for the first 10 ms of the broken-rail pass; "larger is better".
A last row checks that both give the same wheel motion.
"""

from __future__ import annotations

import os
import time

from benchrow import row

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
import scipy.sparse as sp
from scipy.integrate import solve_ivp
from scipy.sparse.linalg import splu

from railfbg.sim import (
    Irregularity,
    Scenario,
    TrackItem,
    build_model,
    kernel,
    simulate,
)
from railfbg.sim.solver import (
    _element_dofs,
    _locate_on_rail,
    _vehicle_matrices,
    integrate,
    static_state,
)

BASELINE_SECONDS = float(os.environ.get("BENCH_SIM_BASELINE_S", "0.01"))
METHOD = os.environ.get("BENCH_SIM_METHOD", "RK45")


def broken_rail(duration: float = 0.5) -> Scenario:
    return Scenario(
        speed=15.65, preset="paper", track_length=20.0, start_position=6.4, duration=duration,
        items=(TrackItem("break", position=6.4 + 6.48, gap=0.102),),
    )  # fmt: skip


def freight_pass() -> Scenario:
    return Scenario(
        speed=25.0, preset="freight_loaded", track_length=60.0, start_position=5.0, duration=2.0,
        irregularity=Irregularity("fra", track_class=4), seed=1,
        items=(TrackItem("squat", 20.0, depth=0.8e-3, length=0.05), TrackItem("bolted_joint", 40.0)),
    )  # fmt: skip


def best_of(scenario: Scenario, repeats: int = 3) -> tuple[float, float]:
    """Best wall time and best CPU time (s) of ``repeats`` passes after a warm-up. On a shared
    machine the CPU time (time.process_time) is the steadier figure for "one core"."""
    simulate(scenario)  # compile / warm caches
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        simulate(scenario)
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best, best_cpu


def shard_cpu_seconds(n: int = 12) -> float:
    """Best CPU time (s) of one sweep shard of one 2 s pass (simulate + npz write), in process."""
    import tempfile

    from railfbg.sim.sweep import run_shard

    scen = freight_pass().to_dict()
    best = float("inf")
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(n):
            c0 = time.process_time()
            run_shard([dict(scen, seed=i)], f"{tmp}/s{i}.npz")
            best = min(best, time.process_time() - c0)
    return best


def baseline_solve_ivp(scenario: Scenario, seconds: float) -> tuple[float, float]:
    """Wall time of solve_ivp on the same equations for ``seconds`` of the pass; returns
    (wall seconds, max |wheel displacement difference| to the fast solver, m)."""
    model = build_model(scenario)
    mesh, tr, veh = model.mesh, model.track, model.vehicle
    n = mesh.n_dof
    free = ~mesh.fixed
    idx = np.flatnonzero(free)

    def band_sparse(band: np.ndarray) -> sp.csr_matrix:
        diags = [band[0]]
        offsets = [0]
        for d in range(1, band.shape[0]):
            diags += [band[d, d:], band[d, d:]]
            offsets += [-d, d]
        full = sp.diags(diags, offsets, shape=(n, n), format="csr")
        return full[idx][:, idx].tocsc()

    kk, mm, cc = (band_sparse(b) for b in (mesh.stiffness, mesh.mass, mesh.damping))
    m_lu = splu(mm)
    fg = mesh.gravity[idx]
    pos = {int(d): i for i, d in enumerate(idx)}
    sw = np.array([pos[int(d)] for d in mesh.sleeper_wdof])
    ss = np.array([pos[int(d)] for d in mesh.sleeper_sdof])
    edofs = _element_dofs(mesh)
    vm, vk, vc = _vehicle_matrices(veh)
    d_corner = np.array(
        [[model.profile.depth_at(a), model.profile.depth_at(b)] for a, b in mesh.seg_x]
    )
    x0 = float(model.x_path[0])
    speed = scenario.speed
    nf = idx.size
    cd = np.zeros((2, 4), dtype=np.int64)
    cn, cgw, cf, ck, cwp = np.zeros((2, 4)), np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2)

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        u = np.zeros(n)
        u[idx] = y[:nf]
        v = y[nf : 2 * nf]
        z, zv = y[2 * nf : 2 * nf + 3], y[2 * nf + 3 :]
        x_o = x0 + speed * t
        d_eff, s_star = model.profile.at(np.array([x_o]))
        f = fg - kk @ y[:nf] - cc @ v
        xp = y[:nf][sw] - y[:nf][ss]
        xb = y[:nf][ss]
        fp = tr.pad_k0 * xp + tr.pad_k2 * xp**3 / 3
        fb = tr.ballast_k0 * xb + tr.ballast_k2 * xb**3 / 3
        np.add.at(f, sw, -fp)
        np.add.at(f, ss, fp - fb)
        nc = kernel.contacts(
            u, float(z[0]), x_o, float(s_star[0]), float(d_eff[0]), d_corner,
            veh.wheel_radius, veh.hertz_constant, mesh.seg_x, mesh.seg_elem, mesh.elem_x0,
            mesh.elem_len, edofs, cd, cn, cgw, cf, ck, cwp,
        )  # fmt: skip
        fz = vm * 9.81 - vk @ z - vc @ zv
        for c in range(nc):
            for j in range(4):
                if cd[c, j] in pos:
                    f[pos[int(cd[c, j])]] += cf[c] * cn[c, j]
            fz[0] -= cf[c] * cgw[c]
        return np.concatenate([v, m_lu.solve(f), zv, fz / vm])

    u_st = static_state(model, veh.wheel_load, float(model.s_path[0]))
    e, xi, _ = _locate_on_rail(mesh, x0, float(model.s_path[0]))
    nsh = np.empty(4)
    kernel.shape(xi, float(mesh.elem_len[e]), nsh)
    zw = float(nsh @ u_st[edofs[e]]) + float(model.d_path[0])
    zw += (veh.wheel_load / veh.hertz_constant) ** (2 / 3)
    zb = zw + (veh.carbody_mass + veh.bolster_mass) * 9.81 / veh.k1
    zc = zb + veh.carbody_mass * 9.81 / veh.k2
    y0 = np.concatenate([u_st[idx], np.zeros(nf), [zw, zb, zc], np.zeros(3)])
    t_eval = np.arange(round(seconds * 1000) + 1) / 1000.0
    t0 = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), y0, method=METHOD, t_eval=t_eval, rtol=1e-6,
                    atol=1e-10)  # fmt: skip
    wall = time.perf_counter() - t0
    fast, _ = integrate(model)
    q = model.substeps
    diff = float(np.max(np.abs(sol.y[2 * nf] - fast[::q, 0][: sol.y.shape[1]])))
    return wall, diff


def sweep_rate(workers: int, n: int = 40, per_shard: int = 1) -> tuple[float, float]:
    """2 s passes per second through `run_sweep` (process pool, ``per_shard`` passes a shard),
    pool start-up included, and the CPU seconds a pass cost in the workers (RUSAGE_CHILDREN;
    the process's own with one worker), which against the in-process shard's CPU time shows
    what running beside another worker costs."""
    import resource
    import tempfile

    from railfbg.sim.sweep import Sweep, run_sweep

    base = freight_pass().to_dict()
    sweep = Sweep.from_dict({"base": base, "passes_per_shard": per_shard,
                             "random": {"n": n, "seed": 1, "speed": [20.0, 25.0]}})  # fmt: skip

    def cpu() -> float:
        own = resource.getrusage(resource.RUSAGE_SELF)
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime

    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), cpu()
        run_sweep(sweep, tmp, workers=workers)
        return n / (time.perf_counter() - t0), (cpu() - c0) / n


def main() -> None:
    load0 = os.getloadavg()[0]
    s_break = broken_rail()
    wall_break, cpu_break = best_of(s_break, repeats=7)
    s_pass = freight_pass()
    wall_pass, cpu_pass = best_of(s_pass, repeats=5)
    seconds = BASELINE_SECONDS
    base_wall, diff = baseline_solve_ivp(broken_rail(0.5), seconds)
    base_rate = seconds / base_wall
    row("sim: broken-rail pass (paper, 0.5 s)", s_break.sim_duration / wall_break,
        "sim s / wall s", "solve_ivp RK45, same equations", base_rate, ">= 10 (0.5 s in 50 ms)")  # fmt: skip
    row("sim: broken-rail pass (paper, 0.5 s), CPU time", s_break.sim_duration / cpu_break,
        "sim s / CPU s", "solve_ivp RK45, same equations", base_rate, ">= 10")  # fmt: skip
    row("sim: freight pass 2 s, FRA 4 + squat + joint", s_pass.sim_duration / wall_pass,
        "sim s / wall s", "solve_ivp RK45, same equations", base_rate, ">= 10")  # fmt: skip
    row("sim: freight pass 2 s, CPU time", s_pass.sim_duration / cpu_pass,
        "sim s / CPU s", "solve_ivp RK45, same equations", base_rate, ">= 10")  # fmt: skip
    row("sim: 2 s passes per hour, one core", 3600.0 / wall_pass, "passes/h",
        "solve_ivp RK45, same equations", 3600.0 * base_rate / 2.0, ">= 36000 per core")  # fmt: skip
    cores = os.cpu_count() or 1
    shard = shard_cpu_seconds()
    row(f"sim: sweep on {cores} idle cores, from the CPU time of a 1-pass shard", cores / shard,
        "passes/s", "", None, ">= 20 passes/s")  # fmt: skip
    (par, par_cpu), (seq, _) = sweep_rate(cores), sweep_rate(1)
    row(f"sim: sweep, 2 s passes per second on {cores} cores", par, "passes/s",
        "the same sweep in one process", seq, ">= 20 passes/s")  # fmt: skip
    row(f"sim: sweep on {cores} cores, CPU a pass in the workers", par_cpu * 1e3, "ms",
        "a 1-pass shard alone in one process", shard * 1e3, "<= 100 ms (20 passes/s on 2 cores)",
        larger=False)  # fmt: skip
    big, _ = sweep_rate(cores, n=50 * cores, per_shard=50)
    row(f"sim: sweep, 50 passes a shard (the default), passes per second on {cores} cores", big,
        "passes/s", "one pass a shard", par, ">= 20 passes/s")  # fmt: skip
    row("sim: load average (1 min) around these figures", max(load0, os.getloadavg()[0]),
        "runnable tasks", "", None, f"{cores} cores; above that the wall figures shrink")  # fmt: skip
    row("sim: solve_ivp vs fast solver, max wheel displacement gap", diff * 1e6, "um",
        "", 0.0, "< 1 um (same system)")  # fmt: skip


if __name__ == "__main__":
    main()
