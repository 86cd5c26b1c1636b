"""Compiled code calling compiled code through C addresses: MuJoCo's ``mj_step`` (the
closed loop's plant) and the units' step (unit_step_c, the C form of
muscle_kernels.muscles_step_trial), with the pointer casts the loop's arrays over
foreign memory are made from (numba.carray).

Why the units' step is a C function of its own: numba compiles a function's callees
with it and links their code into its own, so the closed loop (kernels.closed_loop_block,
one specialisation per controller) compiled and optimised the unit kernel again in each,
and could not compile before it.  Called through its address, the unit kernel is one
numba cfunc (~3 s to compile, cached like every kernel), which the loop's compile does
not wait for: with numba's cache cold, a helper process compiles it while the command
compiles the loop (neuroelbow.compile_ahead).  The arithmetic is muscles_step_trial's on
the same memory, so every result is the same (tests/test_compile_ahead.py steps both,
bit for bit; the golden file).
"""

from __future__ import annotations

import functools

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

from .kernel_inputs import MuscleIn, UnitState
from .muscle_kernels import muscles_step_trial

# numba's cache checks only this file: the files whose code unit_step_c's machine code
# bakes in, by SHA-256 (tests/test_kernels.py keeps it current)
SOURCES_SHA256 = {
    "kernel_inputs.py": "419722d3c9593f683ca5dfdab3a9aa40ed756f0890da92d1748c059f91d334dc",
    "muscle_kernels.py": "51d4b075c2d9c58adfd763992567a59da822f5b57dbb98c55f90b71afb3b7804",
}


# ========================================================================================
# Calling MuJoCo from compiled code
# ========================================================================================
@intrinsic
def call_mj_step(typingctx, fn_addr, model_addr, data_addr):
    """Call ``void mj_step(const mjModel*, mjData*)`` given its address.  The address
    is a run-time value, so the compiled loop stays cacheable across processes."""
    sig = types.void(types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        fa, ma, da = args
        vp = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [vp, vp])
        fn = builder.inttoptr(fa, fnty.as_pointer())
        builder.call(fn, [builder.inttoptr(ma, vp), builder.inttoptr(da, vp)])
        return context.get_dummy_value()

    return sig, codegen


def _pointer_from_address(dtype, doc: str):
    """An intrinsic: a dtype* from an address (an int64), for numba.carray over memory
    the caller owns; the LLVM pointer type is numba's own for CPointer(dtype)."""
    @intrinsic
    def cast(typingctx, addr):
        sig = types.CPointer(dtype)(types.int64)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

        return sig, codegen

    cast.__doc__ = doc
    return cast


f64_ptr = _pointer_from_address(types.float64, "A float64* from an address (MjData's buffers, the unit arrays).")
u64_ptr = _pointer_from_address(types.uint64, "A uint64* from an address (the units' keys and draw counters).")
u8_ptr = _pointer_from_address(types.uint8, "A uint8* from an address (discharge counts and rate modes).")


# ========================================================================================
# The unit kernel as a C function of its own, compiled apart from the loop
# ========================================================================================
# MuscleIn's and UnitState's arrays in field order: (dtype code, ndim); F = float64,
# Q = uint64, B = uint8
UNIT_ARRAYS = (("F", 2), ("F", 2), ("F", 2), ("Q", 3), ("F", 1), ("F", 1), ("B", 1),
               ("F", 3), ("F", 3), ("F", 3), ("F", 3), ("Q", 3), ("F", 3), ("F", 3), ("B", 3), ("F", 3),
               ("F", 3), ("F", 3))
NUNIT_ARRAYS = len(UNIT_ARRAYS)
UNIT_STEP_SIG = types.void(types.int64, types.float64, types.float64, types.CPointer(types.float64),
                           types.CPointer(types.float64), types.CPointer(types.float64), types.CPointer(types.int64),
                           types.CPointer(types.int64), types.CPointer(types.float64))


def unit_tables(muscles, state):
    """(addresses (18,) int64, shapes (18, 3) int64) of MuscleIn's and UnitState's arrays,
    in field order: what unit_step_c rebuilds them from.  Each must be C-contiguous
    and of its field's dtype (conform and engine.build_state make them so)."""
    arrays = (*muscles, *state)
    names = [f"MuscleIn.{f}" for f in muscles._fields] + [f"UnitState.{f}" for f in state._fields]
    if len(arrays) != NUNIT_ARRAYS:
        raise ValueError(f"{len(arrays)} unit arrays, but unit_step_c rebuilds {NUNIT_ARRAYS} (UNIT_ARRAYS)")
    codes = {"F": np.float64, "Q": np.uint64, "B": np.uint8}
    dims = np.ones((NUNIT_ARRAYS, 3), dtype=np.int64)
    for j, (name, a, (code, nd)) in enumerate(zip(names, arrays, UNIT_ARRAYS)):
        if a.dtype != codes[code] or a.ndim != nd or not a.flags.c_contiguous:
            raise ValueError(f"{name}: a {a.dtype} array of shape {a.shape}, not a C-contiguous "
                             f"{codes[code].__name__} array of {nd} dimensions")
        dims[j, :nd] = a.shape
    return np.array([a.ctypes.data for a in arrays], dtype=np.int64), dims


def unit_step_c(i, t, dt, e, lm, vm, addrs, dims, force):
    """muscles_step_trial behind a C signature (UNIT_STEP_SIG): the groups' arrays
    rebuilt from unit_tables' addresses and shapes, the muscles' vectors (M,) from
    their pointers; the same arithmetic on the same memory.  Compiled as a numba cfunc
    of its own (unit_step_cfunc), which kernels.closed_loop_block calls through its address
    (call_unit_step), so that the loop and the unit kernel compile apart (in two
    processes on a cold cache: neuroelbow.compile_ahead) and every specialisation of
    the loop shares one compiled unit kernel.  Per call, rebuilding the 18 arrays is a
    few dozen loads and multiplies, against the ~120 units' step."""
    a = numba.carray(addrs, NUNIT_ARRAYS)
    d = numba.carray(dims, (NUNIT_ARRAYS, 3))
    m = d[0, 0]
    mus = MuscleIn(numba.carray(f64_ptr(a[0]), (d[0, 0], d[0, 1])), numba.carray(f64_ptr(a[1]), (d[1, 0], d[1, 1])),
                   numba.carray(f64_ptr(a[2]), (d[2, 0], d[2, 1])),
                   numba.carray(u64_ptr(a[3]), (d[3, 0], d[3, 1], d[3, 2])), numba.carray(f64_ptr(a[4]), d[4, 0]),
                   numba.carray(f64_ptr(a[5]), d[5, 0]), numba.carray(u8_ptr(a[6]), d[6, 0]))
    st = UnitState(numba.carray(f64_ptr(a[7]), (d[7, 0], d[7, 1], d[7, 2])),
                   numba.carray(f64_ptr(a[8]), (d[8, 0], d[8, 1], d[8, 2])),
                   numba.carray(f64_ptr(a[9]), (d[9, 0], d[9, 1], d[9, 2])),
                   numba.carray(f64_ptr(a[10]), (d[10, 0], d[10, 1], d[10, 2])),
                   numba.carray(u64_ptr(a[11]), (d[11, 0], d[11, 1], d[11, 2])),
                   numba.carray(f64_ptr(a[12]), (d[12, 0], d[12, 1], d[12, 2])),
                   numba.carray(f64_ptr(a[13]), (d[13, 0], d[13, 1], d[13, 2])),
                   numba.carray(u8_ptr(a[14]), (d[14, 0], d[14, 1], d[14, 2])),
                   numba.carray(f64_ptr(a[15]), (d[15, 0], d[15, 1], d[15, 2])),
                   numba.carray(f64_ptr(a[16]), (d[16, 0], d[16, 1], d[16, 2])),
                   numba.carray(f64_ptr(a[17]), (d[17, 0], d[17, 1], d[17, 2])))
    muscles_step_trial(i, t, dt, numba.carray(e, m), numba.carray(lm, m), numba.carray(vm, m), mus, st,
                       numba.carray(force, m))


@functools.cache
def unit_step_cfunc():
    """unit_step_c as a numba cfunc (UNIT_STEP_SIG), compiled or loaded from numba's
    cache on first use (neuroelbow.compile_ahead's helper compiles it into a cold cache
    while the command compiles the loop); once per process."""
    return numba.cfunc(UNIT_STEP_SIG, cache=True, error_model="numpy")(unit_step_c)


def unit_step_address() -> int:
    """The address of unit_step_c's C function (unit_step_cfunc)."""
    return unit_step_cfunc().address


@intrinsic
def call_unit_step(typingctx, fn, i, t, dt, e, lm, vm, addrs, dims, force):
    """Call unit_step_c through its address fn: e, lm, vm, force the muscles' (M,)
    float64 arrays, addrs and dims unit_tables' arrays (all passed as their data)."""
    sig = types.void(types.int64, types.int64, types.float64, types.float64, e, lm, vm, addrs, dims, force)

    def codegen(context, builder, signature, args):
        f, ii, tt, dd = args[:4]
        ptrs = []
        for ty, val in zip(signature.args[4:], args[4:]):
            ary = context.make_array(ty)(context, builder, val)
            ptrs.append(ary.data)
        dp = ir.DoubleType().as_pointer()
        ip = ir.IntType(64).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(64), ir.DoubleType(), ir.DoubleType(), dp, dp, dp, ip, ip, dp])
        fp = builder.inttoptr(f, fnty.as_pointer())
        builder.call(fp, [ii, tt, dd] + ptrs)
        return context.get_dummy_value()

    return sig, codegen
