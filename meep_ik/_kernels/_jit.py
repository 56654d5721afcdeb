"""The one place that fixes numba options for every kernel.

* ``cache=True``: a new process loads machine code from disk instead of compiling.
* ``error_model="numpy"``: division by zero gives inf/nan instead of raising, which lets
  division loops vectorise (measured 4.0 ms -> 0.75 ms on a batch kernel).  Kernels guard
  every division themselves so finite input never yields NaN.
* ``nogil=True``: Python threads may run kernels side by side.
* no ``fastmath``: results must be bit-identical between the scalar single-chain path and the
  SIMD batch path, and between serial and parallel runs.

numba's disk cache ignores jit options, so a serial and a parallel variant must be two
functions with their own names, never one function jitted twice.

``jit_inline`` inlines at numba-IR level (``inline="always"``): for per-item helpers called
inside a batch loop, where a call left in the loop body keeps LLVM from vectorising it.
Kernels write conditional values as ``select(c, a, b)`` (``_llvm.select``), not
``a if c else b``: numba's IR inlining copies every block of a helper with its whole
variable scope once per call site, and each conditional expression is three blocks, so
the nested helpers made the cold compile quadratic (``meep_ik.warmup()`` from an empty
cache: 312 s with conditional expressions, 147 s with ``select``, same machine code).
A conditional expression stays only where the branch not taken must not run (an index
into an array that may be empty).
"""
import llvmlite.binding as llvm
from numba import njit

# Batch loops that read many arrays exceed LLVM's default budget of 16 runtime SCEV checks
# ("Too many SCEV assumptions") and stay scalar; raising the budget lets them vectorise
# behind runtime checks (two-bone batch: 116 -> 24 ns per limb).  This is a process-wide LLVM
# option, set here once before any kernel compiles; it only lets more loops vectorise.
llvm.set_option("", "--vectorize-scev-check-threshold=256")

JIT = dict(cache=True, nogil=True, error_model="numpy")
JIT_PARALLEL = dict(JIT, parallel=True)

jit = njit(**JIT)
jit_parallel = njit(**JIT_PARALLEL)
jit_inline = njit(inline="always", **JIT)
