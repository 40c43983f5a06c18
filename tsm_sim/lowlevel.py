"""Low-level helpers of the kernels: unowned arrays, atomics, spin-wait hints, futex sleeps, cycle counts.

* :func:`unowned` (any platform): the same array without its memory-info pointer. numba counts references
  to an array with atomic increments on that block, and inlined helpers that take arrays leave some of
  them in per-row loops; on several threads that bounces the block's cache line between cores (measured:
  20x slower), on one thread it is still a cost per row. A null pointer turns every count into a null
  test. Only for arrays the caller keeps alive for the whole call.
* :func:`atomic_add`, :func:`atomic_load`, :func:`atomic_store` (any platform, LLVM atomics).
* :func:`cpu_relax`, :func:`futex`: on x86-64 Linux the PAUSE instruction and the futex system call (a
  waiting thread sleeps instead of spinning when it has waited long). Elsewhere, or with
  ``TSM_TEAM_PORTABLE=1``, portable stand-ins: no hint, and a "futex" that returns at once, so waiting
  threads keep spinning (correct everywhere, wasteful only when there are more threads than free cores).
  :data:`NATIVE` says which is compiled; the numba cache is kept apart per choice (tsm_sim/__init__.py).
* :func:`cycles`: llvm.readcyclecounter (the time-stamp counter on x86; 0 where a target has none), the
  thread team's busy time per thread.
"""

import os
import platform
import sys

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

NATIVE = (
    sys.platform.startswith("linux")
    and platform.machine() in ("x86_64", "AMD64")
    and os.environ.get("TSM_TEAM_PORTABLE", "") != "1"
)
SYS_FUTEX = 202  # x86-64 Linux system call number
FUTEX_WAIT_PRIVATE = 128
FUTEX_WAKE_PRIVATE = 129


def _pointer(context, builder, signature, args):
    aryty = signature.args[0]
    ary = context.make_array(aryty)(context, builder, args[0])
    return cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)


@intrinsic
def unowned(typingctx, arr):
    """The array without its memory-info pointer (module docstring)."""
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
def atomic_add(typingctx, arr, idx, val):
    """arr[idx] += val atomically (sequentially consistent); returns the old value. arr: int64 array."""
    sig = types.int64(arr, types.intp, types.int64)

    def codegen(context, builder, signature, args):
        return builder.atomic_rmw("add", _pointer(context, builder, signature, args), args[2], "seq_cst")

    return sig, codegen


@intrinsic
def atomic_load(typingctx, arr, idx):
    """arr[idx] read atomically (acquire), so a spin loop re-reads memory every turn."""
    sig = types.int64(arr, types.intp)

    def codegen(context, builder, signature, args):
        return builder.load_atomic(_pointer(context, builder, signature, args), "acquire", 8)

    return sig, codegen


@intrinsic
def atomic_store(typingctx, arr, idx, val):
    """arr[idx] = val atomically (an exchange, sequentially consistent). arr: int64 array."""
    sig = types.int64(arr, types.intp, types.int64)

    def codegen(context, builder, signature, args):
        return builder.atomic_rmw("xchg", _pointer(context, builder, signature, args), args[2], "seq_cst")

    return sig, codegen


@intrinsic
def cycles(typingctx):
    """The CPU's cycle counter (llvm.readcyclecounter)."""
    sig = types.int64()

    def codegen(context, builder, signature, args):
        fn = builder.module.declare_intrinsic("llvm.readcyclecounter", fnty=ir.FunctionType(ir.IntType(64), []))
        return builder.call(fn, [])

    return sig, codegen


@intrinsic
def _pause(typingctx):
    """The x86 PAUSE instruction: a spin-wait hint."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        fn = builder.module.declare_intrinsic("llvm.x86.sse2.pause", fnty=ir.FunctionType(ir.VoidType(), []))
        builder.call(fn, [])
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _no_pause(typingctx):
    """The portable spin-wait hint: nothing."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _futex_syscall(typingctx, arr, idx, op, val):
    """syscall(SYS_futex, &arr[idx], op, val, NULL) on the low 32 bits of int64 arr[idx] (little endian).

    FUTEX_WAIT sleeps while that word equals ``val`` (checked atomically by the kernel); FUTEX_WAKE wakes
    up to ``val`` sleepers. libc's syscall() is linked by name, so the numba cache keeps working.
    """
    sig = types.int64(arr, types.intp, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        ptr = _pointer(context, builder, signature, args)
        i64 = ir.IntType(64)
        fnty = ir.FunctionType(i64, [i64], var_arg=True)
        fn = cgutils.get_or_insert_function(builder.module, fnty, "syscall")
        addr = builder.ptrtoint(ptr, i64)
        i32 = ir.IntType(32)
        return builder.call(
            fn,
            [
                ir.Constant(i64, SYS_FUTEX),
                addr,
                builder.trunc(args[2], i32),
                builder.trunc(args[3], i32),
                ir.Constant(i64, 0),
            ],
        )

    return sig, codegen


@intrinsic
def _futex_none(typingctx, arr, idx, op, val):
    """The portable stand-in of the futex call: returns 0 at once (a waiter goes on spinning)."""
    sig = types.int64(arr, types.intp, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        return ir.Constant(ir.IntType(64), 0)

    return sig, codegen


cpu_relax = _pause if NATIVE else _no_pause
futex = _futex_syscall if NATIVE else _futex_none
