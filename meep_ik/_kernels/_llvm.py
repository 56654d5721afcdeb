"""LLVM-level helpers for njit kernels: exact fused multiply-add, a select, 512-bit vector
tuning and an 8 x 8 register transpose.

All keep results bit-identical between the scalar and SIMD forms of a loop (and so between
single, batch, serial and parallel paths), which ``fastmath`` does not promise.
"""
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def fma(typingctx, a, b, c):
    """``a * b + c`` rounded once (``llvm.fma``: a single ``vfmadd`` on an FMA CPU, a libm
    call elsewhere).  Exact by definition, so the scalar and SIMD code give the same bits,
    unlike ``fastmath`` contraction, which LLVM may apply to one and not the other."""
    if isinstance(a, types.Float) and a == b and b == c:
        def codegen(context, builder, sig, args):
            return builder.fma(*args)
        return a(a, b, c), codegen
    return None



@intrinsic
def select(typingctx, cond, a, b):
    """``a if cond else b`` as one LLVM ``select`` (both ``a`` and ``b`` are evaluated).

    The same value as the conditional expression for pure operands (numbers or booleans,
    unified to one type as the conditional expression unifies them).  A
    conditional expression becomes three numba IR blocks and a phi variable, and numba's
    IR-level inlining (``jit_inline``) deep-copies every block with the whole variable
    scope, once per call site: the kernels' cold compile time grows with blocks x
    variables.  A select is one expression, so the helpers inline with a fraction of that
    work; LLVM turns the phi into the same select anyway (the batch loops compile to the
    same instructions either way).  Not for an operand that must not run when not chosen,
    such as an index into an array that may be empty.
    """
    ty = typingctx.unify_types(a, b)     # (the conditional expression's own unification)
    if isinstance(cond, types.Boolean) and isinstance(ty, (types.Float, types.Integer,
                                                           types.Boolean)):
        def codegen(context, builder, sig, args):
            c = context.cast(builder, args[0], sig.args[0], types.boolean)
            x = context.cast(builder, args[1], sig.args[1], ty)
            y = context.cast(builder, args[2], sig.args[2], ty)
            return builder.select(c, x, y)
        return ty(cond, a, b), codegen
    return None


@intrinsic
def prefer_512_bit_vectors(typingctx):
    """Mark the calling njit function ``"prefer-vector-width"="512"`` (a no-op call).

    LLVM's tuning for this project's Xeon (and every AVX-512 CPU since Skylake-X) prefers
    256-bit vectors; this per-function attribute (clang's ``-mprefer-vector-width=512``)
    lets the batch loops below run 16 bones per instruction instead of 8: measured 3.1 ->
    2.5 ns per bone.  Only the cost model changes: the same IEEE operations lane by lane,
    so the same bits as the scalar and 256-bit code, and nothing on CPUs without AVX-512.
    llvmlite whitelists attribute names, hence ``set.add``; if that ever fails the
    attribute is skipped (256-bit code, same results).
    """
    def codegen(context, builder, sig, args):
        try:
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')
        except Exception:  # pragma: no cover - a future llvmlite: keep the default width
            pass
        return context.get_dummy_value()
    return types.none(), codegen


_LO = (0, 8, 1, 9, 4, 12, 5, 13)          # unpacklo: pairs of floats
_HI = (2, 10, 3, 11, 6, 14, 7, 15)        # unpackhi
_Q0 = (0, 1, 8, 9, 4, 5, 12, 13)          # pairs of pairs
_Q1 = (2, 3, 10, 11, 6, 7, 14, 15)
_H0 = (0, 1, 2, 3, 8, 9, 10, 11)          # 128-bit halves
_H1 = (4, 5, 6, 7, 12, 13, 14, 15)


@intrinsic
def transpose8(typingctx, src, soffs, dst, doffs):
    """Copy an 8 x 8 block of float32 transposed: ``dst[doffs[i] + j] = src[soffs[j] + i]``.

    ``src``, ``dst``: 1-D float32 arrays; ``soffs``, ``doffs``: tuples of 8 ints, the start of
    each source and destination row of 8 values (every row must lie inside its array: not
    checked).  Eight vector loads, the 24 shuffles of an in-register transpose, eight vector
    stores: numba has no vector types, and its loops transposing one value at a time cost
    about 1.3 cycles a value where this costs ~0.5.  Pure data movement, so the same bits.
    """
    ok = (isinstance(src, types.Array) and isinstance(dst, types.Array) and src.ndim == 1
          and dst.ndim == 1 and src.dtype == types.float32 and dst.dtype == types.float32
          and isinstance(soffs, types.UniTuple) and isinstance(doffs, types.UniTuple)
          and soffs.count == 8 and doffs.count == 8
          and isinstance(soffs.dtype, types.Integer) and isinstance(doffs.dtype, types.Integer))
    if not ok:
        return None

    def codegen(context, builder, sig, args):
        from llvmlite import ir
        sv, so, dv, do = args
        sdata = context.make_array(sig.args[0])(context, builder, sv).data
        ddata = context.make_array(sig.args[2])(context, builder, dv).data
        f32 = ir.FloatType()
        vec = ir.VectorType(f32, 8)
        i64 = ir.IntType(64)

        def ptr(data, offs, ty, i):
            off = builder.sext(builder.extract_value(offs, i), i64) if ty.bitwidth < 64 else \
                builder.extract_value(offs, i)
            p = builder.gep(data, [off], inbounds=True, source_etype=f32)
            return builder.bitcast(p, vec.as_pointer())

        def shuf(a, b, m):
            return builder.shuffle_vector(a, b, ir.Constant(ir.VectorType(ir.IntType(32), 8), list(m)))

        r = [builder.load(ptr(sdata, so, sig.args[1].dtype, i), align=4, typ=vec) for i in range(8)]
        t = []
        for i in range(0, 8, 2):
            t += [shuf(r[i], r[i + 1], _LO), shuf(r[i], r[i + 1], _HI)]
        u = [shuf(t[0], t[2], _Q0), shuf(t[0], t[2], _Q1), shuf(t[1], t[3], _Q0), shuf(t[1], t[3], _Q1),
             shuf(t[4], t[6], _Q0), shuf(t[4], t[6], _Q1), shuf(t[5], t[7], _Q0), shuf(t[5], t[7], _Q1)]
        for i in range(4):
            builder.store(shuf(u[i], u[i + 4], _H0), ptr(ddata, do, sig.args[3].dtype, i), align=4)
            builder.store(shuf(u[i], u[i + 4], _H1), ptr(ddata, do, sig.args[3].dtype, i + 4), align=4)
        return context.get_dummy_value()
    return types.none(src, soffs, dst, doffs), codegen


_FTZ_DAZ = 0x8040      # MXCSR bits: flush-to-zero (15) and denormals-are-zero (6)
_FIXED = _FTZ_DAZ | 0x1F80   # those, every exception masked (7-12), round to nearest (13-14 = 0)


def _mxcsr(builder, name, slot):
    from llvmlite import ir
    i8p = ir.IntType(8).as_pointer()
    fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p]), name)
    builder.call(fn, [builder.bitcast(slot, i8p)])


def _is_x86(builder):
    return "x86_64" in (builder.module.triple or "") or "i686" in (builder.module.triple or "")


@intrinsic
def flush_denormals(typingctx):
    """Set this thread's floating-point mode to a fixed one (x86 MXCSR): flush-to-zero and
    denormals-are-zero on, round to nearest, every exception masked (the status flags kept);
    returns the previous mode for ``restore_fp_mode``.  A no-op returning 0 on other CPUs.
    Fixed, not or-ed into the caller's: numba's worker threads keep their own mode, so with a
    caller rounding toward zero (say) parallel FABRIK gave other bits than serial (review).

    float32 FABRIK from a straight (axis-aligned) start makes coordinates like 1e-45 and
    squares below 1e-38; every such operand or result costs a microcode assist (~100+ cycles)
    and a 32-joint batch ran at less than half speed.  With both bits set, values below
    1.2e-38 count as 0, the same in scalar and SIMD code, so every path that sets them gives
    the same bits."""
    def codegen(context, builder, sig, args):
        from llvmlite import ir
        i32 = ir.IntType(32)
        if not _is_x86(builder):
            return ir.Constant(i32, 0)
        slot = cgutils.alloca_once(builder, i32)
        _mxcsr(builder, "llvm.x86.sse.stmxcsr", slot)
        old = builder.load(slot)
        builder.store(builder.or_(builder.and_(old, ir.Constant(i32, 0x3F)),
                                  ir.Constant(i32, _FIXED)), slot)
        _mxcsr(builder, "llvm.x86.sse.ldmxcsr", slot)
        return old
    return types.int32(), codegen


@intrinsic
def restore_fp_mode(typingctx, old):
    """Put back the floating-point mode ``flush_denormals`` returned (x86; no-op elsewhere)."""
    if old != types.int32:
        return None

    def codegen(context, builder, sig, args):
        from llvmlite import ir
        if _is_x86(builder):
            slot = cgutils.alloca_once(builder, ir.IntType(32))
            builder.store(args[0], slot)
            _mxcsr(builder, "llvm.x86.sse.ldmxcsr", slot)
        return context.get_dummy_value()
    return types.none(old), codegen
