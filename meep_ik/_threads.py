"""Whether numba's parallel kernels can run in this process.

``parallel=True`` kernels run on numba's threading layer; without TBB installed that is GNU
OpenMP, which cannot start again in a child forked after the parent started it: the child
aborts ("fork() called from a process already using GNU OpenMP, this is unsafe").  fork is
``multiprocessing``'s default start method on Linux, so a crowd split over worker processes
after any ``parallel=True`` call lost every worker (found by a review).  In such a child
``parallel=True`` runs the serial kernels instead -- the same bits (parallel == serial on
every path), on one thread -- with a ``RuntimeWarning`` the first time.  The fork hook is
registered when this module is imported, so the parent must have imported ``meep_ik`` before
it forked (a parent that ran numba parallel code of its own and imports meep_ik only in the
child is not seen).  The 'spawn' and 'forkserver' start methods keep parallel workers
parallel.
"""
import os
import warnings

from ._validate import flag as _flag

_forked_after_omp = False
_warned = False


def _after_fork_in_child():
    global _forked_after_omp
    try:
        from numba.np.ufunc import parallel as _p
        if _p._is_initialized and _p._threading_layer == "omp":
            _forked_after_omp = True
    except Exception:           # another numba layout: keep parallel as asked
        pass


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def parallel(flag):
    """The ``parallel`` argument checked (a bool: TypeError otherwise); False in a process
    forked after numba's OpenMP threads started."""
    global _warned
    flag = _flag("parallel", flag)
    if flag and _forked_after_omp:
        if not _warned:
            _warned = True
            warnings.warn("meep_ik: parallel=True runs serially in this process (same results): "
                          "it was forked after its parent started numba's OpenMP threads, which "
                          "cannot run in a forked child; use the 'spawn' or 'forkserver' start "
                          "method for parallel workers", RuntimeWarning, stacklevel=3)
        return False
    return flag
