"""meep_ik: inverse-kinematics solvers for games and crowd simulation.

Float32 everywhere by default; positions are ``(n, 3)``, quaternions ``(n, 4)`` in
x, y, z, w order; solvers write into caller-owned buffers.  Kernels are compiled by numba on
first use and cached on disk; call :func:`warmup` to pay that before the first frame.
"""
__version__ = "0.1.0.dev0"

from .fabrik import (  # noqa: F401
    FabrikBatchResult,
    FabrikResult,
    fabrik3d_solve_primitive,
    fabrik_solve,
    fabrik_solve_batch,
    fabrik_solve_ragged,
)


def warmup():
    """Compile or load from numba's disk cache every kernel, ahead of the first frame.

    The first jitted call in a process also pays numba's own start-up (a few hundred ms);
    after ``warmup()`` every solver's first call costs what later calls cost.
    """
    from . import fabrik

    fabrik.warmup()
