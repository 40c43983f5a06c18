"""A candidate kernel's one-core cost on the box scene, against the engine's, in the same process.

    python -m bench.kernel_prototype [--reps R] [--json PATH] [--no-fastmath]

Not the engine: a scratch kernel for the peer benchmark's box scene (bench.peer_liggghts: 3,375 spheres,
5,714 steps), written the way the speed issue's note says 2x LIGGGHTS would need, to measure what that
would give before rewriting the engine for it:
- struct-of-arrays fields (one float64 array per component);
- a half neighbour list in CSR form (each pair once, i < j, no entries to skip);
- each pair's force added straight to both particles (Newton's third law), no pair buffer;
- numba fastmath (reassociation, fused multiply-add) unless --no-fastmath.
It has the engine's box physics (linear spring-dashpot with restitution damping, regularised Coulomb
friction with rotation, on pairs and on the floor and four walls; velocity Verlet with the predicted
velocity; a Verlet list rebuilt when a particle moved half the skin) but none of the screening machine
(levels, decks, outlets, frame transforms, events, fault records). Its sums run in another order than
the engine's, so its bits differ: the settled bed is printed beside the engine's and LIGGGHTS' (in
bench/results/peer_liggghts.json) to show it is the same physics.

The engine runs on one thread, alternating with the prototype; medians of the repetitions.
"""
import argparse
import json
import math
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
from numba import njit

ROOT = Path(__file__).resolve().parents[1]


def half_list(x, y, z, n, cut):
    # simple cell list -> CSR half list (i < j)
    lo = np.array([x.min(), y.min(), z.min()])
    dims = np.array([int((x.max() - lo[0]) / cut) + 1, int((y.max() - lo[1]) / cut) + 1, int((z.max() - lo[2]) / cut) + 1])
    nc = dims[0] * dims[1] * dims[2]
    cid = np.empty(n, np.int64)
    cnt = np.zeros(nc + 1, np.int64)
    for i in range(n):
        cx = min(int((x[i] - lo[0]) / cut), dims[0] - 1); cy = min(int((y[i] - lo[1]) / cut), dims[1] - 1); cz = min(int((z[i] - lo[2]) / cut), dims[2] - 1)
        c = (cz * dims[1] + cy) * dims[0] + cx
        cid[i] = c; cnt[c + 1] += 1
    for c in range(nc):
        cnt[c + 1] += cnt[c]
    fill = cnt[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cid[i]]] = i; fill[cid[i]] += 1
    start = np.zeros(n + 1, np.int64)
    js = np.empty(n * 16, np.int64)
    k = 0
    cut2 = cut * cut
    for i in range(n):
        c = cid[i]
        cx = c % dims[0]; cy = (c // dims[0]) % dims[1]; cz = c // (dims[0] * dims[1])
        for zz in range(max(cz - 1, 0), min(cz + 2, dims[2])):
            for yy in range(max(cy - 1, 0), min(cy + 2, dims[1])):
                for xx in range(max(cx - 1, 0), min(cx + 2, dims[0])):
                    cc = (zz * dims[1] + yy) * dims[0] + xx
                    for q in range(cnt[cc], cnt[cc + 1]):
                        j = order[q]
                        if j <= i:
                            continue
                        dx = x[i] - x[j]; dy = y[i] - y[j]; dz = z[i] - z[j]
                        if dx * dx + dy * dy + dz * dz < cut2:
                            js[k] = j; k += 1
        start[i + 1] = k
    return start, js[:k]

def steps(m, n, x, y, z, vx, vy, vz, wx, wy, wz, fx, fy, fz, tx, ty, tz, rad, mass, imass, iinv, start, js,
          rx, ry, rz, h, g, k, zeta, mu, vreg, kw, zw, muw, hx, hy, half2):
    hh = 0.5 * h
    ex = np.empty(n); ey = np.empty(n); ez = np.empty(n)
    for s in range(m):
        moved = 0
        for i in range(n):      # kick, drift, predicted velocity, walls (floor + 4 sides)
            ax = fx[i] * imass[i]; ay = fy[i] * imass[i]; az = fz[i] * imass[i] - g
            vx[i] += hh * ax; vy[i] += hh * ay; vz[i] += hh * az
            x[i] += h * vx[i]; y[i] += h * vy[i]; z[i] += h * vz[i]
            ex[i] = vx[i] + hh * ax; ey[i] = vy[i] + hh * ay; ez[i] = vz[i] + hh * az
            b = iinv[i]
            wx[i] += hh * tx[i] * b; wy[i] += hh * ty[i] * b; wz[i] += hh * tz[i] * b
            ddx = x[i] - rx[i]; ddy = y[i] - ry[i]; ddz = z[i] - rz[i]
            moved += ddx * ddx + ddy * ddy + ddz * ddz > half2
            fx[i] = 0.0; fy[i] = 0.0; fz[i] = 0.0; tx[i] = 0.0; ty[i] = 0.0; tz[i] = 0.0
            r = rad[i]
            cw = 2.0 * zw * math.sqrt(kw * mass[i])
            if not (math.isfinite(x[i]) and math.isfinite(y[i]) and math.isfinite(z[i])):
                return -1 - i
            d = z[i]
            if d < r:
                # floor: normal +z, contact point velocity v + w x (-r n)
                cvx = ex[i] - r * wy[i]
                cvy = ey[i] + r * wx[i]
                fn = kw * (r - d) - cw * ez[i]
                vt = math.sqrt(cvx * cvx + cvy * cvy)
                sc = muw * abs(fn) / max(vt, vreg)
                fx[i] -= sc * cvx; fy[i] -= sc * cvy; fz[i] += fn
                tx[i] += -r * sc * cvy; ty[i] -= -r * sc * cvx
            for side in range(4):
                if side == 0:
                    d = x[i] + hx; sx = 1.0; sy = 0.0
                elif side == 1:
                    d = hx - x[i]; sx = -1.0; sy = 0.0
                elif side == 2:
                    d = y[i] + hy; sx = 0.0; sy = 1.0
                else:
                    d = hy - y[i]; sx = 0.0; sy = -1.0
                if d < r:
                    # side wall: normal (sx, sy, 0); contact point velocity v + w x (-r n)
                    cvx = ex[i] + r * (wz[i] * sy)
                    cvy = ey[i] - r * (wz[i] * sx)
                    cvz = ez[i] - r * (wx[i] * sy - wy[i] * sx)
                    vn = cvx * sx + cvy * sy
                    fn = kw * (r - d) - cw * vn
                    tvx = cvx - vn * sx; tvy = cvy - vn * sy; tvz = cvz
                    vt = math.sqrt(tvx * tvx + tvy * tvy + tvz * tvz)
                    sc = muw * abs(fn) / max(vt, vreg)
                    gx = -sc * tvx; gy = -sc * tvy; gz = -sc * tvz
                    fx[i] += fn * sx + gx; fy[i] += fn * sy + gy; fz[i] += gz
                    tx[i] += -r * (sy * gz); ty[i] += -r * (-sx * gz); tz[i] += -r * (sx * gy - sy * gx)
        if moved > 0:
            return s
        for i in range(n):      # pairs, each once, direct scatter
            xi = x[i]; yi = y[i]; zi = z[i]; ri = rad[i]; mi = mass[i]
            ax = 0.0; ay = 0.0; az = 0.0; bx = 0.0; by = 0.0; bz = 0.0
            for q in range(start[i], start[i + 1]):
                j = js[q]
                dx = xi - x[j]; dy = yi - y[j]; dz = zi - z[j]
                rs = ri + rad[j]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 >= rs * rs:
                    continue
                d = math.sqrt(d2)
                inv = 1.0 / d
                nx = dx * inv; ny = dy * inv; nz = dz * inv
                mj = mass[j]
                c = 2.0 * zeta * math.sqrt(k * mi * mj / (mi + mj))
                wsx = ri * wx[i] + rad[j] * wx[j]; wsy = ri * wy[i] + rad[j] * wy[j]; wsz = ri * wz[i] + rad[j] * wz[j]
                cvx = ex[i] - ex[j] - (wsy * nz - wsz * ny)
                cvy = ey[i] - ey[j] - (wsz * nx - wsx * nz)
                cvz = ez[i] - ez[j] - (wsx * ny - wsy * nx)
                vn = cvx * nx + cvy * ny + cvz * nz
                fn = k * (rs - d) - c * vn
                tvx = cvx - vn * nx; tvy = cvy - vn * ny; tvz = cvz - vn * nz
                vt = math.sqrt(tvx * tvx + tvy * tvy + tvz * tvz)
                sc = mu * abs(fn) / max(vt, vreg)
                gx = fn * nx - sc * tvx; gy = fn * ny - sc * tvy; gz = fn * nz - sc * tvz
                # torque on i: (-ri n) x Ft ; on j: (-rj n) x Ft (same sign: both contact points)
                qx = -(ny * (-sc * tvz) - nz * (-sc * tvy)); qy = -(nz * (-sc * tvx) - nx * (-sc * tvz)); qz = -(nx * (-sc * tvy) - ny * (-sc * tvx))
                ax += gx; ay += gy; az += gz
                bx += ri * qx; by += ri * qy; bz += ri * qz
                fx[j] -= gx; fy[j] -= gy; fz[j] -= gz
                rj = rad[j]
                tx[j] += rj * qx; ty[j] += rj * qy; tz[j] += rj * qz
            fx[i] += ax; fy[i] += ay; fz[i] += az; tx[i] += bx; ty[i] += by; tz[i] += bz
        for i in range(n):      # closing kick
            vx[i] += hh * fx[i] * imass[i]; vy[i] += hh * fy[i] * imass[i]; vz[i] += hh * (fz[i] * imass[i] - g)
            b = iinv[i]
            wx[i] += hh * tx[i] * b; wy[i] += hh * ty[i] * b; wz[i] += hh * tz[i] * b
    return m


def kernels(fastmath=True):
    """(half_list, steps) compiled with or without numba fastmath. Only the fastmath pair is cached: numba's
    cache index does not tell the two apart, so the other is compiled afresh in each process."""
    jit = njit(fastmath=fastmath, cache=fastmath)
    return jit(half_list), jit(steps)


def fields(state):
    """SoA copies of the engine state's arrays (the prototype starts from the same particles)."""
    f = np.ascontiguousarray
    return dict(x=f(state.pos[:, 0]), y=f(state.pos[:, 1]), z=f(state.pos[:, 2]), vx=f(state.vel[:, 0]),
                vy=f(state.vel[:, 1]), vz=f(state.vel[:, 2]), wx=f(state.omg[:, 0]), wy=f(state.omg[:, 1]),
                wz=f(state.omg[:, 2]))


def run_prototype(scene, nsteps, compiled):
    """The box scene for nsteps steps on the prototype (``compiled``: :func:`kernels`); returns (loop wall
    time [s], builds, settle dict)."""
    from tsm_sim.forces import (P_BOX_HX, P_BOX_HY, P_DT, P_G, P_KP, P_KW, P_MUP, P_MUW, P_SKIN, P_VREG, P_ZP,
                                P_ZW)
    from tsm_sim.simulator import Simulator
    half_list_jit, steps_jit = compiled
    sim = Simulator(scene)
    st = sim.state
    p = sim.prm
    n = len(st)
    a = fields(st)
    frc = [np.zeros(n) for _ in range(6)]
    rad = st.rad.copy()
    mass = st.mass.copy()
    skin = p[P_SKIN]
    cut = 2.0 * rad.max() + skin
    done = builds = 0
    t0 = time.perf_counter()
    while done < nsteps:
        start, js = half_list_jit(a["x"], a["y"], a["z"], n, cut)
        builds += 1
        ref = (a["x"].copy(), a["y"].copy(), a["z"].copy())
        k = steps_jit(nsteps - done, n, a["x"], a["y"], a["z"], a["vx"], a["vy"], a["vz"], a["wx"], a["wy"], a["wz"],
                      *frc, rad, mass, 1.0 / mass, st.inv_i, start, js, *ref, p[P_DT], p[P_G], p[P_KP], p[P_ZP],
                      p[P_MUP], p[P_VREG], p[P_KW], p[P_ZW], p[P_MUW], p[P_BOX_HX], p[P_BOX_HY], 0.25 * skin * skin)
        if k < 0:
            raise RuntimeError(f"prototype: particle {-1 - k} is not finite")
        done += k
    wall = time.perf_counter() - t0
    v2 = a["vx"] ** 2 + a["vy"] ** 2 + a["vz"] ** 2
    return wall, builds, dict(bed_top_m=float((a["z"] + rad).max()), mean_z_m=float(a["z"].mean()),
                              ke_j=float(0.5 * (mass * v2).sum()))


def run_engine(scene, nsteps):
    from tsm_sim.simulator import Simulator
    sim = Simulator(scene)
    sim.team_threads = 1
    t0 = time.perf_counter()
    sim.advance(nsteps * sim.dt)
    wall = time.perf_counter() - t0
    s = sim.state
    return wall, sim.rebuilds, dict(bed_top_m=float((s.pos[:, 2] + s.rad).max()), mean_z_m=float(s.pos[:, 2].mean()),
                                    ke_j=float(0.5 * (s.mass * (s.vel ** 2).sum(axis=1)).sum()))


def main(argv=None):
    from bench.peer_liggghts import STEPS, lattice, our_scene
    from tsm_sim.simulator import warm_up
    ap = argparse.ArgumentParser(prog="python -m bench.kernel_prototype", description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--json", default=str(ROOT / "bench" / "results" / "kernel_prototype.json"))
    ap.add_argument("--no-fastmath", action="store_true", help="compile the prototype without fastmath")
    a = ap.parse_args(argv)
    fastmath = not a.no_fastmath
    compiled = kernels(fastmath)
    scene = our_scene(lattice())
    warm_up()
    c0 = time.perf_counter()
    run_prototype(scene, 20, compiled)
    jit = time.perf_counter() - c0
    run_engine(scene, 20)
    rows = []
    for rep in range(a.reps):
        pw, pb, ps = run_prototype(scene, STEPS, compiled)
        ew, eb, es = run_engine(scene, STEPS)
        rows.append(dict(rep=rep, prototype_wall_s=pw, engine_wall_s=ew, speedup=ew / pw, prototype_builds=pb,
                         engine_builds=eb, load=os.getloadavg()[0]))
        print(f"rep {rep}: prototype {pw:.3f} s, engine (one thread) {ew:.3f} s, speed-up {ew / pw:.2f}", flush=True)
    n = len(lattice())
    med_p = statistics.median(r["prototype_wall_s"] for r in rows)
    med_e = statistics.median(r["engine_wall_s"] for r in rows)
    out = dict(benchmark="kernel_prototype", fastmath=fastmath, n_particles=n, steps=STEPS,
               prototype_wall_s=med_p, engine_wall_s=med_e, speedup=med_e / med_p,
               speedup_median_of_pairs=statistics.median(r["speedup"] for r in rows),
               prototype_ns_per_particle_step=1e9 * med_p / (n * STEPS),
               engine_ns_per_particle_step=1e9 * med_e / (n * STEPS),
               settle=dict(prototype=ps, engine=es), prototype_jit_s=jit, runs=rows,
               machine=dict(cpus=os.cpu_count(), python=platform.python_version()))
    print(f"median: prototype {med_p:.3f} s ({out['prototype_ns_per_particle_step']:.1f} ns per particle-step), "
          f"engine {med_e:.3f} s ({out['engine_ns_per_particle_step']:.1f} ns), speed-up {out['speedup']:.2f} "
          f"(median of pairs {out['speedup_median_of_pairs']:.2f})")
    print(f"settled at step {STEPS}: prototype bed top {ps['bed_top_m'] * 1e3:.3f} mm, KE {ps['ke_j']:.4f} J; "
          f"engine {es['bed_top_m'] * 1e3:.3f} mm, KE {es['ke_j']:.4f} J")
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
