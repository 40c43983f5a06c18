"""A team of OS threads that runs the whole time loop of a kernel call: one barrier per step.

numba's parallel loops open and close a parallel region for every pass: three per step, each ending on
the threading layer's barrier. On this 2-core VM those regions cost more than the second core gives
(simulator.PARALLEL_MIN_PARTICLES). Here each thread instead enters compiled code once per call of
:func:`run_chunk_team` and stays there for every step of it (``nogil``). Thread t owns a block of rows
[lo_t, hi_t) and runs, each step:

    pass one of its rows (kick, drift, machine contacts)                        barrier
    thread 0: events in row order; neighbour-list rebuild if due       (barriers only when it did either)
    cross phase: the pairs of a lower block's row i with a neighbour j in this block, evaluated from i's
        side (slot (i, q) and the mirror in j's row), then a flag
    sweep of its rows in increasing order (integrate._sweep_row, the one-thread sweep restricted to
        the block), with the closing kick; before its first row that has a neighbour in a higher block
        it waits for the flags of the higher blocks (they wrote that row's slots and read its data)

There is no barrier between the sweep and the next step's pass one: after its flags, no other thread
reads or writes this block's rows until the next barrier. Rows sorted in space (the box scene's
lattice) have few cross pairs; rows in insertion order (the screening machine's feed) have many, and
the cross phase then takes a larger share of the step.

The blocks are re-balanced every step from the threads' measured busy cycles (_balance; every thread
computes the same bounds from the same shared numbers). Who owns a row never changes the result: every
pair slot has one writer, every row sums its contacts in list order, so a team of any size gives the
same bits as the one-thread serial sweep (integrate._pass_two_serial). Arrays shared between the threads
are allocated by the caller; the neighbour list has a fixed width per call, and a rebuild that needs
more aborts the call (the caller restores its snapshot and repeats with a wider list).
"""
import threading

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from .forces import P_DT, P_KP, P_LIMIT, P_MUP, P_RMAX, P_ROT, P_SKIN, P_VREG, particle_law
from .geometry import ST_LEFT
from .integrate import (INTEGRATOR_VELOCITY_VERLET, _pair_half_row, _pass_one_at, _sweep_row, collect_events,
                        frame_is_still)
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
C_FLAG_SLEEPERS = 9   # threads asleep on a cross-phase flag's futex
MAX_THREADS = 64
C_THREAD = 16     # per thread t and step parity p: C_THREAD + 4 t + 2 p (events flagged), + 1 (rows past skin / 2)
C_BUSY = C_THREAD + 4 * MAX_THREADS    # per thread t and parity p: C_BUSY + 2 t + p, busy cycles of the last step
C_NEEDS = C_BUSY + 2 * MAX_THREADS     # per thread: the longest row of its share of a rebuild
C_CROSS = C_NEEDS + MAX_THREADS        # per thread: the stamp of the step whose cross phase it has done
CTL_SIZE = C_CROSS + MAX_THREADS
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


@intrinsic
def _atomic_store(typingctx, arr, idx, val):
    """arr[idx] = val atomically (an exchange, sequentially consistent). arr: int64 array."""
    sig = types.int64(arr, types.intp, types.int64)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        return builder.atomic_rmw("xchg", ptr, args[2], "seq_cst")
    return sig, codegen


@intrinsic
def _rdtsc(typingctx):
    """The CPU's time-stamp counter (cycles at a constant rate): the team's busy time per thread."""
    sig = types.int64()

    def codegen(context, builder, signature, args):
        fn = builder.module.declare_intrinsic("llvm.readcyclecounter", fnty=ir.FunctionType(ir.IntType(64), []))
        return builder.call(fn, [])
    return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def _raise_flag(ctl, idx, val):
    """ctl[idx] = val, waking any thread asleep in _wait_flag (the same ordering as team_barrier)."""
    _atomic_store(ctl, idx, val)
    if _atomic_load(ctl, C_FLAG_SLEEPERS) > 0:
        _futex(ctl, idx, FUTEX_WAKE_PRIVATE, MAX_THREADS)


@njit(cache=True, nogil=True, inline="always")
def _wait_flag(ctl, idx, val, spins):
    """Wait until ctl[idx] == val: ``spins`` PAUSEd reads, then a futex sleep."""
    k = 0
    while True:
        cur = _atomic_load(ctl, idx)
        if cur == val:
            return
        _cpu_relax()
        k += 1
        if k > spins:
            _atomic_add(ctl, C_FLAG_SLEEPERS, 1)
            cur = _atomic_load(ctl, idx)
            while cur != val:
                _futex(ctl, idx, FUTEX_WAIT_PRIVATE, cur)
                cur = _atomic_load(ctl, idx)
            _atomic_add(ctl, C_FLAG_SLEEPERS, -1)
            return


@njit(cache=True, nogil=True, inline="always")
def _row_max(i, nb, nbc):
    """The largest neighbour index in row i (-1 for an empty row)."""
    m = -1
    for q in range(min(nbc[i], nb.shape[1])):
        m = max(m, nb[i, q])
    return m


@njit(cache=True, nogil=True, inline="always")
def _balance(bnd, rate, ctl, par, nthreads, n):
    """Move the block bounds bnd toward equal busy times (each thread computes the same bounds).

    rate[t] is a running mean of thread t's rows per busy cycle; the new shares are proportional to it.
    A bound moves at most n / 64 rows per step, and a block keeps at least n / (4 nthreads) rows, so a
    thread stalled once (an interrupt, a time slice lost) shifts little work. Which thread owns a row never
    changes the result: every slot has one writer and every row sums in its own order.
    """
    total = 0.0
    for t in range(nthreads):
        rows = bnd[t + 1] - bnd[t]
        cyc = max(ctl[C_BUSY + 2 * t + par], 1)
        inst = rows / cyc
        rate[t] = inst if rate[t] == 0.0 else 0.875 * rate[t] + 0.125 * inst
        total += rate[t]
    if total <= 0.0:
        return
    lim = max(1, n // 64)
    least = n // (4 * nthreads)
    acc = 0.0
    for t in range(1, nthreads):
        acc += rate[t - 1]
        want = int(n * acc / total + 0.5)
        want = min(max(want, bnd[t] - lim), bnd[t] + lim)
        want = min(max(want, bnd[t - 1] + least), n - (nthreads - t) * least)
        bnd[t] = want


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
def _block_pass_one(lo, hi, integrator, pos, vel, omg, frc, trq, prev, veval, weval, rad, mass, imass, inv_i, lev, st,
                    ref, evc, evx, ovl, r, A, rd, Ad, wl, still, geo, prm):
    """Pass one of rows [lo, hi) (integrate._pass_one_at); returns (events flagged, rows past skin / 2).

    The team's phases are separate functions, not inlined into the worker: one function holding every
    phase was compiled about 20 % slower per row. Each phase unowns its array arguments itself: the null
    memory-info pointer must be visible to the compiler for it to drop the reference counts of the
    inlined row helpers (unowned only by the caller, they stay as calls and the phase ran 6x slower).
    """
    pos = _unowned(pos); vel = _unowned(vel); omg = _unowned(omg); frc = _unowned(frc); trq = _unowned(trq)
    prev = _unowned(prev); veval = _unowned(veval); weval = _unowned(weval); rad = _unowned(rad)
    mass = _unowned(mass); imass = _unowned(imass); inv_i = _unowned(inv_i); lev = _unowned(lev); st = _unowned(st)
    ref = _unowned(ref); evc = _unowned(evc); evx = _unowned(evx); ovl = _unowned(ovl); r = _unowned(r)
    A = _unowned(A); rd = _unowned(rd); Ad = _unowned(Ad); wl = _unowned(wl); geo = _unowned(geo)
    prm = _unowned(prm)
    nev = 0
    moved = 0
    for i in range(lo, hi):
        if st[i] >= ST_LEFT:
            continue
        a, b = _pass_one_at(i, integrator, pos, vel, omg, frc, trq, prev, veval, weval, rad, mass, imass, inv_i, lev,
                            st, ref, evc, evx, ovl, r, A, rd, Ad, wl, still, geo, prm)
        nev += a
        moved += b
    return nev, moved


@njit(cache=True, nogil=True)
def _block_cross(lo, hi, pos, veval, weval, rad, mass, lev, st, nb, nbc, nbmax, mate, pbuf, pstamp, stamp, prm):
    """The cross phase of the block [lo, hi): each pair of a lower row i < lo with a neighbour j in the block,
    evaluated from i's side as the one-thread sweep does (slot (i, q) and the mirror in j's row)."""
    pos = _unowned(pos); veval = _unowned(veval); weval = _unowned(weval); rad = _unowned(rad)
    mass = _unowned(mass); lev = _unowned(lev); st = _unowned(st); nb = _unowned(nb); nbc = _unowned(nbc)
    nbmax = _unowned(nbmax); mate = _unowned(mate); pbuf = _unowned(pbuf); pstamp = _unowned(pstamp)
    prm = _unowned(prm)
    k = prm[P_KP]
    law = particle_law(prm)
    mu = prm[P_MUP]
    vreg = prm[P_VREG]
    limit = prm[P_LIMIT] > 0.5
    rot = prm[P_ROT] > 0.5
    for i in range(lo):
        if nbmax[i] < lo or st[i] >= ST_LEFT:
            continue
        _pair_half_row(i, lo, hi, pos, veval, weval, rad, mass, lev, st, nb, nbc, mate, pbuf, pstamp, stamp, k, law,
                       mu, vreg, limit, rot)


@njit(cache=True, nogil=True)
def _block_sweep(start, stop, hi, integrator, pos, vel, omg, frc, trq, prev, xnew, veval, weval, rad, mass, imass,
                 inv_i, lev, st, nb, nbc, mate, pbuf, pstamp, stamp, ovl, prm):
    """The sweep (integrate._sweep_row) of rows [start, stop) of the block ending at hi, with the position
    Verlet shift of each row after its closing step."""
    pos = _unowned(pos); vel = _unowned(vel); omg = _unowned(omg); frc = _unowned(frc); trq = _unowned(trq)
    prev = _unowned(prev); xnew = _unowned(xnew); veval = _unowned(veval); weval = _unowned(weval)
    rad = _unowned(rad); mass = _unowned(mass); imass = _unowned(imass); inv_i = _unowned(inv_i)
    lev = _unowned(lev); st = _unowned(st); nb = _unowned(nb); nbc = _unowned(nbc); mate = _unowned(mate)
    pbuf = _unowned(pbuf); pstamp = _unowned(pstamp); ovl = _unowned(ovl); prm = _unowned(prm)
    vv = integrator == INTEGRATOR_VELOCITY_VERLET
    for i in range(start, stop):
        if st[i] >= ST_LEFT:
            continue
        _sweep_row(i, hi, vv, pos, vel, omg, frc, trq, prev, xnew, veval, weval, rad, mass, imass, inv_i, lev, st, nb,
                   nbc, mate, pbuf, pstamp, stamp, ovl, prm)
        if not vv:
            for d in range(3):
                prev[i, d] = pos[i, d]
                pos[i, d] = xnew[i, d]


@njit(cache=True, nogil=True)
def team_worker(tid, nthreads, nsteps, t0, integrator, pos, vel, omg, frc, trq, prev, rad, mass, imass,
                inv_i, lev, st, pid, mach, geo, prm, veval, weval, xnew, evc, evx, ovl, ref, nb, nbc, nbmax, mate,
                pbuf, pstamp, clo, cdims, cstart, corder, cidx, cfill, ev_kind, ev_pid, ev_lev, ev_t, ev_pos, ev_n, share,
                share_rate, ctl, spins):
    """Thread ``tid``'s share of run_chunk_team for up to nsteps steps (see the module)."""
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
    nbmax = _unowned(nbmax)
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
    share = _unowned(share)
    share_rate = _unowned(share_rate)
    clo = _unowned(clo)
    cdims = _unowned(cdims)
    cstart = _unowned(cstart)
    corder = _unowned(corder)
    cidx = _unowned(cidx)
    cfill = _unowned(cfill)
    n = rad.shape[0]
    h = prm[P_DT]
    vv = integrator == INTEGRATOR_VELOCITY_VERLET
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
    # the row blocks of this step (every thread computes the same ones from the same shared timings)
    # (they start from the last call's when it had the same rows: share[nthreads] == n)
    bnd = np.empty(nthreads + 1, np.int64)
    rate = np.zeros(nthreads)
    again = share[nthreads] == n
    for t in range(nthreads + 1):
        bnd[t] = share[t] if again else n * t // nthreads
    for t in range(nthreads):
        rate[t] = share_rate[t] if again else 0.0
    lo = bnd[tid]
    hi = bnd[tid + 1]
    busy = 0
    for s in range(nsteps):
        if ev_n[0] + n > cap:     # ev_n changes only in thread 0's serial phase, between two barriers
            break
        par = s & 1               # this step's reduction slots (a fast thread may write the next step's
        mine = C_THREAD + 4 * tid + 2 * par   # before a slow one has read these)
        tm = t0 + (s + 1) * h if vv else t0 + s * h
        machine_at(mach, tm, r, A, rd, Ad, wl)
        still = frame_is_still(r, A, rd, Ad, wl)
        c0 = _rdtsc()
        nev, moved = _block_pass_one(lo, hi, integrator, pos, vel, omg, frc, trq, prev, veval, weval, rad, mass,
                                     imass, inv_i, lev, st, ref, evc, evx, ovl, r, A, rd, Ad, wl, still, geo, prm)
        busy += _rdtsc() - c0
        ctl[mine] = nev
        ctl[mine + 1] = moved
        ctl[C_BUSY + 2 * tid + par] = busy
        team_barrier(ctl, nthreads, spins)
        nev = 0
        moved = 0
        for t in range(nthreads):
            nev += ctl[C_THREAD + 4 * t + 2 * par]
            moved += ctl[C_THREAD + 4 * t + 2 * par + 1]
        if nthreads > 1:
            _balance(bnd, rate, ctl, par, nthreads, n)
            lo = bnd[tid]
            hi = bnd[tid + 1]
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
                    nbmax[i] = _row_max(i, nb, nbc)
                ctl[C_NEEDS + tid] = need
                team_barrier(ctl, nthreads, spins)
                need = 0
                for t in range(nthreads):
                    need = max(need, ctl[C_NEEDS + t])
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
                team_barrier(ctl, nthreads, spins)   # the cross phase reads other blocks' mirror slots
        stamp = s + 1
        c0 = _rdtsc()
        # cross phase: the pairs of a lower block's row i with a neighbour j in this block, evaluated from
        # i's side as the one-thread sweep does (slot (i, q) and the mirror in j's row); then the flag
        if tid > 0:
            _block_cross(lo, hi, pos, veval, weval, rad, mass, lev, st, nb, nbc, nbmax, mate, pbuf, pstamp, stamp, prm)
            _raise_flag(ctl, C_CROSS + tid, stamp)
        # the sweep of this block's rows; before the first row with a neighbour in a higher block, the
        # higher blocks' cross phases must be done (they wrote its slots and read its rows)
        w = hi
        if tid < nthreads - 1:
            for i in range(lo, hi):
                if nbmax[i] >= hi:
                    w = i
                    break
        _block_sweep(lo, w, hi, integrator, pos, vel, omg, frc, trq, prev, xnew, veval, weval, rad, mass, imass, inv_i,
                     lev, st, nb, nbc, mate, pbuf, pstamp, stamp, ovl, prm)
        c1 = _rdtsc()
        for t in range(tid + 1, nthreads):
            _wait_flag(ctl, C_CROSS + t, stamp, spins)
        c0 += _rdtsc() - c1
        _block_sweep(w, hi, hi, integrator, pos, vel, omg, frc, trq, prev, xnew, veval, weval, rad, mass, imass, inv_i,
                     lev, st, nb, nbc, mate, pbuf, pstamp, stamp, ovl, prm)
        busy = _rdtsc() - c0
        if tid == 0:
            ctl[C_DONE] = s + 1
    team_barrier(ctl, nthreads, spins)
    if tid == 0:     # the bounds for the next call (the others have read them at this call's start)
        for t in range(nthreads + 1):
            share[t] = bnd[t]
        for t in range(nthreads):
            share_rate[t] = rate[t]
    frame[0, 0, 0] = 0.0   # keeps the owner of r, A, rd, Ad, wl alive to here


@njit(cache=True)
def row_maxima(nb, nbc, n):
    """The largest neighbour index of each row (-1 for an empty row), (n,) int64."""
    out = np.empty(n, np.int64)
    for i in range(n):
        out[i] = _row_max(i, nb, nbc)
    return out


class Team:
    """``nthreads`` worker threads for run_chunk_team (thread 0 is the caller's own)."""

    def __init__(self, nthreads, spins=SPINS):
        self.nthreads = int(nthreads)
        self.spins = int(spins)
        if not 1 <= self.nthreads <= MAX_THREADS:
            raise ValueError(f"team threads: {nthreads!r} is not allowed; use 1 to {MAX_THREADS}")
        # the row blocks and per-thread rates a call ends with, for the next call (share[nthreads]: its rows)
        self.share = np.full(self.nthreads + 1, -1, np.int64)
        self.share_rate = np.zeros(self.nthreads)

    def run(self, args):
        ctl = args[-2]
        ctl[:] = 0
        threads = [threading.Thread(target=team_worker, args=(t, self.nthreads) + args, daemon=True)
                   for t in range(1, self.nthreads)]
        for th in threads:
            th.start()
        team_worker(0, self.nthreads, *args)
        for th in threads:
            th.join()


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
    nbmax = row_maxima(nb, nbc, n)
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
            mach, geo, prm, veval, weval, xnew, evc, evx, ovl, ref, nb, nbc, nbmax, mate, pbuf, pstamp, clo,
            cdims, cstart, corder, cidx, cfill, ev_kind, ev_pid, ev_lev, ev_t, ev_pos, ev_n, team.share, team.share_rate,
            ctl, team.spins)
    team.run(args)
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
