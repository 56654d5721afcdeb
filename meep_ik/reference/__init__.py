"""Pure-Python reference solvers: the slow, obvious truth.

No numba and no numpy in the inner loops: plain floats, tuples and the ``math`` module, written
for readability.  Tests compare the njit kernels against these; benchmarks race them.
"""
