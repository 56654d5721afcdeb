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
"""
from numba import njit

JIT = dict(cache=True, nogil=True, error_model="numpy")
JIT_PARALLEL = dict(JIT, parallel=True)

jit = njit(**JIT)
jit_parallel = njit(**JIT_PARALLEL)
