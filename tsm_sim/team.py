"""A team of OS threads that runs the whole time loop of a kernel call, with spin barriers between phases.

numba's parallel loops open and close a parallel region for every pass: three per step, each ending on
the threading layer's barrier. On this 2-core VM those regions cost more than the second core gives
(simulator.PARALLEL_MIN_PARTICLES). Here each thread instead enters compiled code once per call of
:func:`run_chunk_team` and stays there for every step of it (``nogil``): thread t owns the working rows
[lo_t, hi_t) and meets the others at a spin barrier (atomic counter and generation, about 1 us) where a
phase needs the rows of another thread:

    pass one (kick, drift, machine contacts of own rows)           barrier
    thread 0: events in row order; neighbour-list rebuild if due     barrier (only when it did either)
    pair pass, each pair once (_pair_half_row, own rows i < j)      barrier
    each own row sums its pair slots, closing kick (_sums_row)      (next step's pass one touches own rows)

The per-row arithmetic is that of integrate._pass_one / _pair_half / _pass_two_sums, so a team of any
size gives the same bits as the one-thread serial sweep. Arrays shared between the threads are allocated
by the caller; the neighbour list has a fixed width per call, and a rebuild that needs more aborts the
call (the caller restores its snapshot and repeats with a wider list).
"""
import threading

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from .forces import P_DT, P_G, P_KP, P_LIMIT, P_MUP, P_RMAX, P_ROT, P_SKIN, P_VREG, P_ZP
from .geometry import ST_LEFT
from .integrate import (INTEGRATOR_POSITION_VERLET, INTEGRATOR_VELOCITY_VERLET, _pair_half_row, _pass_one_at,
                        _sums_row, collect_events, frame_is_still)
from .kinematics import machine_at
from .neighbours import _cell_grid, _fill_row, _mirror_row, bin_particles_into

# shared control block ``ctl`` (int64): the barrier and the per-thread reductions
C_COUNT = 0       # threads arrived at the barrier
C_GEN = 1         # barrier generation
C_ABORT = 2       # 1: the neighbour list overflowed; every thread leaves the loop
C_NEED = 3        # the row width the overflowing build needed
C_DONE = 4        # steps done (written by thread 0)
C_REBUILDS = 5    # neighbour-list builds (thread 0)
C_SLEEPERS = 6    # threads asleep on the barrier's futex
C_NEED_CELLS = 7  # the cell count the overflowing binning needed
C_THREAD = 8      # per thread t: slots C_THREAD + 2 t (events flagged), + 2 t + 1 (rows past skin / 2)
CTL_SIZE = C_THREAD + 2 * 64
SPINS = int(__import__("os").environ.get("TSM_TEAM_SPINS", 100000))  # PAUSEd reads before a waiting thread sleeps (~2-5 ms)


@intrinsic
def _atomic_add(typingctx, arr, idx, val):
    """arr[idx] += val atomically (sequentially consistent); returns the old value. arr: int64 array."""
    sig = types.int64(arr, types.intp, types.int64)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        return builder.atomic_rmw("add", ptr, args[2], "seq_cst")
    return sig, codegen


@intrinsic
def _atomic_load(typingctx, arr, idx):
    """arr[idx] read atomically (acquire), so a spin loop re-reads memory every turn."""
    sig = types.int64(arr, types.intp)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        return builder.load_atomic(ptr, "acquire", 8)
    return sig, codegen


SYS_FUTEX = 202       # x86-64 Linux system call number
FUTEX_WAIT_PRIVATE = 128
FUTEX_WAKE_PRIVATE = 129


@intrinsic
def _futex(typingctx, arr, idx, op, val):
    """syscall(SYS_futex, &arr[idx], op, val, NULL) on the low 32 bits of int64 arr[idx] (little endian).

    FUTEX_WAIT sleeps while that word equals ``val`` (checked atomically by the kernel); FUTEX_WAKE wakes
    up to ``val`` sleepers. libc's syscall() is linked by name, so the numba cache keeps working.
    """
    sig = types.int64(arr, types.intp, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        i64 = ir.IntType(64)
        fnty = ir.FunctionType(i64, [i64], var_arg=True)
        fn = cgutils.get_or_insert_function(builder.module, fnty, "syscall")
        addr = builder.ptrtoint(ptr, i64)
        i32 = ir.IntType(32)
        return builder.call(fn, [ir.Constant(i64, SYS_FUTEX), addr, builder.trunc(args[2], i32),
                                 builder.trunc(args[3], i32), ir.Constant(i64, 0)])
    return sig, codegen


@intrinsic
def _unowned(typingctx, arr):
    """The same array without its memory-info pointer, so numba's reference counting skips it.

    numba counts references to an array with atomic increments on its memory-info block, and inlined
    helpers taking arrays leave some of those in the per-row loops. Two threads doing that on the same
    arrays bounce the block's cache line between the cores on every row (measured: the team ran 20x
    slower than one thread). A null meminfo turns each count into a null test. Only for arguments: the
    caller keeps the arrays alive for the whole call.
    """
    sig = arr(arr)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        src = context.make_array(aryty)(context, builder, value=args[0])
        dst = context.make_array(aryty)(context, builder)
        for name in ("parent", "nitems", "itemsize", "data", "shape", "strides"):
            setattr(dst, name, getattr(src, name))
        dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
        return dst._getvalue()
    return sig, codegen


@intrinsic
def _cpu_relax(typingctx):
    """The x86 PAUSE instruction: a spin-wait hint (frees the core's pipeline for a sibling thread and
    leaves the spin loop without a memory-order flush when the awaited store lands)."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        fn = builder.module.declare_intrinsic("llvm.x86.sse2.pause", fnty=ir.FunctionType(ir.VoidType(), []))
        builder.call(fn, [])
        return context.get_dummy_value()
    return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def team_barrier(ctl, nthreads, spins):
    """Wait until all ``nthreads`` threads have called this (a counter and a generation).

    A waiting thread spins for ``spins`` reads of the generation (about 1 us per barrier when every
    thread has a core), then sleeps on a futex: with more runnable threads than free cores the thread
    being waited for may need this one's core, and a spinning wait would cost it a time slice.
    The last to arrive bumps the generation and wakes the sleepers (sleepers++ before the kernel's check
    of the generation and the bump before the read of sleepers are both sequentially consistent, so no
    wake-up is lost).
    """
    if nthreads == 1:
        return
    gen = _atomic_load(ctl, C_GEN)
    if _atomic_add(ctl, C_COUNT, 1) == nthreads - 1:
        _atomic_add(ctl, C_COUNT, -nthreads)
        _atomic_add(ctl, C_GEN, 1)
        if _atomic_load(ctl, C_SLEEPERS) > 0:
            _futex(ctl, C_GEN, FUTEX_WAKE_PRIVATE, nthreads)
    else:
        k = 0
        while _atomic_load(ctl, C_GEN) == gen:
            _cpu_relax()
            k += 1
            if k > spins:
                _atomic_add(ctl, C_SLEEPERS, 1)
                while _atomic_load(ctl, C_GEN) == gen:
                    _futex(ctl, C_GEN, FUTEX_WAIT_PRIVATE, gen)
                _atomic_add(ctl, C_SLEEPERS, -1)
                break


@njit(cache=True, nogil=True)
def team_worker(tid, nthreads, lo, hi, nsteps, t0, integrator, pos, vel, omg, frc, trq, prev, rad, mass, imass,
                inv_i, lev, st, pid, mach, geo, prm, veval, weval, xnew, evc, evx, ovl, ref, nb, nbc, mate, pbuf,
                pstamp, clo, cdims, cstart, corder, cidx, cfill, ev_kind, ev_pid, ev_lev, ev_t, ev_pos, ev_n, ctl,
                spins):
    """Thread ``tid``'s share of run_chunk_team: rows [lo, hi) for up to nsteps steps (see the module)."""
    pos = _unowned(pos)
    vel = _unowned(vel)
    omg = _unowned(omg)
    frc = _unowned(frc)
    trq = _unowned(trq)
    prev = _unowned(prev)
    rad = _unowned(rad)
    mass = _unowned(mass)
    imass = _unowned(imass)
    inv_i = _unowned(inv_i)
    lev = _unowned(lev)
    st = _unowned(st)
    pid = _unowned(pid)
    mach = _unowned(mach)
    geo = _unowned(geo)
    prm = _unowned(prm)
    veval = _unowned(veval)
    weval = _unowned(weval)
    xnew = _unowned(xnew)
    evc = _unowned(evc)
    evx = _unowned(evx)
    ovl = _unowned(ovl)
    ref = _unowned(ref)
    nb = _unowned(nb)
    nbc = _unowned(nbc)
    mate = _unowned(mate)
    pbuf = _unowned(pbuf)
    pstamp = _unowned(pstamp)
    ev_kind = _unowned(ev_kind)
    ev_pid = _unowned(ev_pid)
    ev_lev = _unowned(ev_lev)
    ev_t = _unowned(ev_t)
    ev_pos = _unowned(ev_pos)
    ev_n = _unowned(ev_n)
    ctl = _unowned(ctl)
    clo = _unowned(clo)
    cdims = _unowned(cdims)
    cstart = _unowned(cstart)
    corder = _unowned(corder)
    cidx = _unowned(cidx)
    cfill = _unowned(cfill)
    n = rad.shape[0]
    h = prm[P_DT]
    hh = 0.5 * h
    h2 = h * h
    g = prm[P_G]
    rot = prm[P_ROT] > 0.5
    vv = integrator == INTEGRATOR_VELOCITY_VERLET
    k = prm[P_KP]
    zeta = prm[P_ZP]
    mu = prm[P_MUP]
    vreg = prm[P_VREG]
    limit = prm[P_LIMIT] > 0.5
    skin = prm[P_SKIN]
    rmax = prm[P_RMAX]
    cell = 2.0 * rmax + skin
    width = nb.shape[1]
    # the machine frame of each step, thread-local; unowned too (the owner, frame, is used at the end)
    frame = np.empty((5, 3, 3))
    r = _unowned(frame[0, 0])
    A = _unowned(frame[1])
    rd = _unowned(frame[2, 0])
    Ad = _unowned(frame[3])
    wl = _unowned(frame[4, 0])
    cap = ev_t.shape[0]
    mine = C_THREAD + 2 * tid
    for s in range(nsteps):
        if ev_n[0] + n > cap:     # ev_n changes only in thread 0's serial phase, between two barriers
            break
        tm = t0 + (s + 1) * h if vv else t0 + s * h
        machine_at(mach, tm, r, A, rd, Ad, wl)
        still = frame_is_still(r, A, rd, Ad, wl)
        nev = 0
        moved = 0
        for i in range(lo, hi):
            if st[i] >= ST_LEFT:
                continue
            a, b = _pass_one_at(i, integrator, pos, vel, omg, frc, trq, prev, veval, weval, rad, mass, imass,
                                inv_i, lev, st, ref, evc, evx, ovl, r, A, rd, Ad, wl, still, geo, prm)
            nev += a
            moved += b
        ctl[mine] = nev
        ctl[mine + 1] = moved
        team_barrier(ctl, nthreads, spins)
        nev = 0
        moved = 0
        for t in range(nthreads):
            nev += ctl[C_THREAD + 2 * t]
            moved += ctl[C_THREAD + 2 * t + 1]
        if nev > 0 or moved > 0:
            if tid == 0:
                if nev > 0:
                    collect_events(n, tm, evc, evx, pid, lev, ev_kind, ev_pid, ev_lev, ev_t, ev_pos, ev_n)
                if moved > 0:
                    nc = bin_particles_into(pos, st, n, cell, clo, cdims, cstart, corder, cidx, cfill)
                    if nc < 0:
                        ctl[C_NEED_CELLS] = -nc
                        ctl[C_ABORT] = 1
            team_barrier(ctl, nthreads, spins)
            if ctl[C_ABORT] != 0:
                break
            if moved > 0:
                # every thread fills and mirrors its own rows of the new list
                need = 0
                for i in range(lo, hi):
                    c = _fill_row(i, pos, rad, cidx, cdims, cstart, corder, skin, nb, width)
                    nbc[i] = c
                    need = max(need, c)
                ctl[mine] = need
                team_barrier(ctl, nthreads, spins)
                need = 0
                for t in range(nthreads):
                    need = max(need, ctl[C_THREAD + 2 * t])
                if need > width:      # every thread sees the same need and leaves
                    if tid == 0:
                        ctl[C_NEED] = need
                        ctl[C_ABORT] = 1
                    break
                for i in range(lo, hi):
                    _mirror_row(i, nb, nbc, mate)
                    ref[i, 0] = pos[i, 0]
                    ref[i, 1] = pos[i, 1]
                    ref[i, 2] = pos[i, 2]
                if tid == 0:
                    ctl[C_REBUILDS] += 1
        stamp = s + 1
        for i in range(lo, hi):
            if st[i] >= ST_LEFT:
                continue
            _pair_half_row(i, pos, veval, weval, rad, mass, lev, st, nb, nbc, mate, pbuf, pstamp, stamp, k, zeta,
                           mu, vreg, limit, rot)
        team_barrier(ctl, nthreads, spins)
        for i in range(lo, hi):
            if st[i] >= ST_LEFT:
                continue
            _sums_row(i, vv, rot, h, hh, h2, g, pos, vel, omg, frc, trq, prev, xnew, rad, imass, inv_i, nbc, pbuf,
                      pstamp, stamp, ovl)
            if integrator == INTEGRATOR_POSITION_VERLET:
                for d in range(3):
                    prev[i, d] = pos[i, d]
                    pos[i, d] = xnew[i, d]
        if tid == 0:
            ctl[C_DONE] = s + 1
    team_barrier(ctl, nthreads, spins)
    frame[0, 0, 0] = 0.0   # keeps the owner of r, A, rd, Ad, wl alive to here


class Team:
    """``nthreads`` worker threads for run_chunk_team (thread 0 is the caller's own)."""

    def __init__(self, nthreads, spins=SPINS):
        self.nthreads = int(nthreads)
        self.spins = int(spins)
        if self.nthreads < 1:
            raise ValueError(f"team threads: {nthreads!r} is not allowed; use 1 or more")

    def run(self, bounds, args):
        ctl = args[-2]
        ctl[:] = 0
        threads = [threading.Thread(target=team_worker, args=(t, self.nthreads, bounds[t], bounds[t + 1]) + args,
                                    daemon=True) for t in range(1, self.nthreads)]
        for th in threads:
            th.start()
        team_worker(0, self.nthreads, bounds[0], bounds[1], *args)
        for th in threads:
            th.join()


def split_rows(n, nthreads):
    """Row bounds [0, b1, ..., n] of nearly equal shares."""
    return [n * t // nthreads for t in range(nthreads + 1)]


def run_chunk_team(team, nsteps, t0, integrator, pos, vel, omg, frc, trq, prev, rad, mass, inv_i, lev, st, pid,
                   mach, geo, prm, ev_kind, ev_pid, ev_lev, ev_t, ev_pos, ev_n, stats, nb_width, cells=0):
    """integrate.run_chunk on a team of threads (same arguments, same results to the last bit).

    cells: capacity of the shared cell grid (0: four times the grid of the current positions).

    Returns:
        (width, cells, ok): the neighbour-list width and cell capacity for the next call, and False when a
        rebuild needed more than ``nb_width`` or ``cells`` (the state is then mid-step: restore it and
        call again with the returned sizes).
    """
    from .integrate import S_MAX_OVERLAP, S_MAX_OVERLAP_AT, S_PAIR_SLOTS, S_REBUILDS, S_STEPS
    from .neighbours import build_neighbours, mirror_slots
    n = rad.shape[0]
    skin = prm[P_SKIN]
    nb, nbc = build_neighbours(pos, rad, st, n, skin, prm[P_RMAX], nb_width)
    width = nb.shape[1]
    mate = mirror_slots(nb, nbc, n)
    veval = np.empty((n, 3))
    weval = np.empty((n, 3))
    xnew = np.empty((n, 3))
    evc = np.zeros(n, dtype=np.int64)
    evx = np.zeros((n, 3))
    ovl = np.zeros(n)
    ref = pos.copy()
    pbuf = np.empty((n, width, 7))
    pstamp = np.zeros((n, width), np.int64)
    ctl = np.zeros(CTL_SIZE, np.int64)
    clo = np.empty(3)
    cdims = np.ones(3, np.int64)
    if cells <= 0:
        cells = 4 * max(1, _cell_grid(pos, st, n, 2.0 * prm[P_RMAX] + skin, clo, cdims))
    cstart = np.zeros(cells + 1, np.int64)
    cfill = np.empty(cells, np.int64)
    corder = np.empty(n, np.int64)
    cidx = np.empty(n, np.int64)
    args = (nsteps, t0, integrator, pos, vel, omg, frc, trq, prev, rad, mass, 1.0 / mass, inv_i, lev, st, pid,
            mach, geo, prm, veval, weval, xnew, evc, evx, ovl, ref, nb, nbc, mate, pbuf, pstamp, clo, cdims,
            cstart, corder, cidx, cfill, ev_kind, ev_pid, ev_lev, ev_t, ev_pos, ev_n, ctl, team.spins)
    team.run(split_rows(n, team.nthreads), args)
    if ctl[C_ABORT]:
        if ctl[C_NEED_CELLS] > cells:
            return width, 2 * int(ctl[C_NEED_CELLS]), False
        return max(2 * width, int(ctl[C_NEED]) + 8), cells, False
    imo = int(np.argmax(ovl)) if n else -1
    stats[S_STEPS] = ctl[C_DONE]
    stats[S_REBUILDS] = 1 + ctl[C_REBUILDS]
    stats[S_MAX_OVERLAP] = ovl[imo] if n and ovl[imo] > 0.0 else 0.0
    stats[S_PAIR_SLOTS] = int(nbc.sum())
    stats[S_MAX_OVERLAP_AT] = imo if n and ovl[imo] > 0.0 else -1
    return width, cells, True
