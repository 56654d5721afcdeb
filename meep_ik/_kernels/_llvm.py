"""LLVM-level helpers for njit kernels: exact fused multiply-add and 512-bit vector tuning.

Both keep results bit-identical between the scalar and SIMD forms of a loop (and so between
single, batch, serial and parallel paths), which ``fastmath`` does not promise.
"""
from numba import types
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
