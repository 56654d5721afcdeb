"""Around the solvers, as a crowd simulation runs them: a caller's floating-point mode,
worker processes forked after parallel kernels ran, a fork during a lazy Embree build."""
import multiprocessing as mp

import numpy as np
import pytest
from numba import njit

from meep_ik._kernels._llvm import flush_denormals, restore_fp_mode
from meep_ik.fabrik import fabrik_solve_batch
from meep_ik.one_bone import align_bones, align_bones_to_terrain
from meep_ik.terrain import Terrain
from meep_ik.two_bone import two_bone_ik_batch

F = np.float32
TINY = F(3e-39)                 # a float32 denormal


@njit
def _set_mode(mode):
    old = flush_denormals()
    if mode >= 0:
        restore_fp_mode(np.int32(mode))
    return old


def _limbs(n=20_000):
    r = np.random.default_rng(0)
    a = np.zeros((n, 3), F)
    a[:, 0] = TINY * r.integers(1, 5, n)
    b = (a + np.array([0, -1, 0.1], F)).astype(F)
    c = (a + np.array([0, -2, 0], F)).astype(F)
    b[:, 2] = TINY * r.integers(1, 9, n)
    c[:, 2] = TINY
    t = np.column_stack([TINY * r.integers(0, 9, n), r.uniform(-1.9, -1.0, n),
                         TINY * r.integers(0, 9, n)]).astype(F)
    q = np.tile(np.array([0, 0, 0, 1], F), (n, 1))
    return a, b, c, t, q


def _two_bone(par, a, b, c, t, q):
    al, bl = q.copy(), q.copy()
    st = two_bone_ik_batch(a, b, c, t, 0.01, q, q, al, bl, parallel=par)
    return al, bl, st


def _one_bone(par, n=20_000):
    nrm = np.column_stack([np.full(n, TINY), np.ones(n), np.full(n, TINY)]).astype(F)
    rot = np.tile(np.array([TINY, 0, 0, 1], F), (n, 1))
    return align_bones(rot, np.array([TINY, 1, 0], F), nrm, 1.0, parallel=par)


def test_parallel_equals_serial_in_a_callers_flush_to_zero_mode():
    """Game engines often run with flush-to-zero / denormals-are-zero on.  numba's worker
    threads keep their own mode, so parallel two-bone and 1BSA batches gave other bits than
    serial ones on inputs with denormals (17,950 and 19,520 values of 20,000 rows; found by
    a review).  Each parallel chunk now runs in the caller's mode."""
    limbs = _limbs()
    # numba's worker threads start on the first parallel call, in the mode of the thread
    # that starts them: started here in the default mode, as in a process that ran a
    # parallel kernel before the engine turned flush-to-zero on
    _one_bone(True, 100)
    _two_bone(True, *_limbs(100))
    saved = _set_mode(-1)              # flush-to-zero + denormals-are-zero on this thread
    try:
        serial, par = _two_bone(False, *limbs), _two_bone(True, *limbs)
        s1, p1 = _one_bone(False), _one_bone(True)
    finally:
        _set_mode(saved)
    assert all(np.array_equal(x, y) for x, y in zip(serial, par))
    assert np.array_equal(s1, p1)
    # and the mode matters here (else the test shows nothing): the default mode differs
    assert not np.array_equal(_one_bone(False), s1) or not all(
        np.array_equal(x, y) for x, y in zip(_two_bone(False, *limbs), serial))


@pytest.mark.parametrize("rounding", [1, 2, 3])      # MXCSR 13-14: down, up, toward zero
def test_parallel_equals_serial_in_a_callers_rounding_mode(rounding):
    """FABRIK or-ed flush-to-zero into the mode of whichever thread ran a block, so with a
    caller rounding another way parallel gave other bits than serial (13,000 of 36,000
    coordinates; found by a review): its kernels now set one fixed mode on every thread.
    Two-bone and 1BSA run every chunk in the caller's mode."""
    P, L, O, T = _chains(3000)
    T = T + np.random.default_rng(1).normal(size=T.shape).astype(F)
    limbs = _limbs(5000)
    limbs = (limbs[0], limbs[1], limbs[2], (limbs[3] + F(0.3)).astype(F), limbs[4])
    _parallel_jobs()                            # worker threads started in the default mode
    saved = _set_mode(-1)
    _set_mode(0x1F80 | (rounding << 13))
    try:
        runs = []
        for par in (False, True):
            p = P.copy()
            res = fabrik_solve_batch(p, L, O, T, 6, parallel=par)
            runs.append((p, res.distance_sq, *_two_bone(par, *limbs), _one_bone(par, 5000)))
    finally:
        _set_mode(saved)
    assert all(np.array_equal(x, y) for x, y in zip(*runs))


def _chains(m=600, n=5):
    P = np.zeros((m, n, 3), F)
    P[:, :, 1] = np.arange(n)
    T = np.tile(np.array([1.0, 2.0, 0.5], F), (m, 1))
    return P, np.ones(n - 1, F), np.zeros((m, 3), F), T


def _parallel_jobs(_=None):
    import warnings

    import meep_ik._threads
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        P, L, O, T = _chains()
        fabrik_solve_batch(P, L, O, T, 8, parallel=True)
        limbs = _limbs(2000)
        two, one = _two_bone(True, *limbs), _one_bone(True, 2000)
    said = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    return P, two, one, meep_ik._threads._forked_after_omp, said


def test_a_worker_forked_after_parallel_kernels_ran_still_solves_with_parallel_true():
    """numba's OpenMP threads cannot start in a child forked after the parent started them:
    with fork (Linux's default start method) every worker using parallel=True aborted, and
    the pool broke (found by a review).  There parallel=True now runs the serial kernels:
    the same bits, and a RuntimeWarning."""
    want = _parallel_jobs()                     # the parent starts its OpenMP threads here
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        got = pool.apply_async(_parallel_jobs).get(timeout=120)
    from numba.np.ufunc import parallel as numba_parallel
    assert got[3] == (numba_parallel._threading_layer == "omp")   # serial only where needed
    assert len([m for m in got[4] if "runs serially" in m]) == int(got[3])   # said once
    assert np.array_equal(want[0], got[0])
    assert all(np.array_equal(x, y) for x, y in zip(want[1], got[1]))
    assert np.array_equal(want[2], got[2])


def _first_raycast(terrain, q):
    hit = terrain.raycast(np.array([[0.5, 5.0, 0.5]], F), np.array([[0, -1, 0]], F), backend="embree")
    q.put(bool(hit.hit[0]))


def test_a_child_forked_while_a_scene_is_being_built_can_raycast():
    """A fork while another thread built a terrain's Embree scene (holding its lock) left
    the child's copy of the lock held: its first raycast waited forever (found by a review).
    The lock is made anew in the child."""
    t = Terrain.from_heightfield(np.zeros((4, 4), F), 1.0)
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    with t._lock:                               # as a build in another thread does
        child = ctx.Process(target=_first_raycast, args=(t, q))
        child.start()
    child.join(120)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and child.exitcode == 0 and q.get(timeout=10) is True


def test_parallel_must_be_a_bool_everywhere_and_is_checked_before_any_write():
    """A truth value was taken of anything (``parallel="no"`` ran in parallel) in the FABRIK
    and 1BSA wrappers; two-bone refused it (found by a review).  Every wrapper now takes a
    bool (or 0 / 1), and align_bones_to_terrain checks it before its contact step writes."""
    P, L, O, T = _chains(4)
    q = np.tile(np.array([0, 0, 0, 1], F), (4, 1))
    nrm = np.tile(np.array([0, 1, 0], F), (4, 1))
    a, b, c, t, q2 = _limbs(4)
    t_ = Terrain.from_heightfield(np.zeros((4, 4), F), 1.0)
    p = np.tile(np.array([1.5, 1.0, 1.5], F), (4, 1))
    bone = np.tile(np.array([1.5, 0.0, 1.5], F), (4, 1))
    contacts = (np.full((4, 3), 7, F), np.full((4, 3), 7, F), np.zeros(4, bool), np.full(4, 7, F))
    from meep_ik.fabrik import fabrik_solve_ragged
    calls = [
        lambda v: fabrik_solve_batch(P.copy(), L, O, T, 4, parallel=v),
        lambda v: fabrik_solve_ragged(P.reshape(-1, 3).copy(), np.tile(L, 4), np.arange(0, 21, 5),
                                      O, T, 4, parallel=v),
        lambda v: align_bones(q.copy(), np.array([0, 1, 0], F), nrm, parallel=v),
        lambda v: align_bones(q[:0].copy(), np.array([0, 1, 0], F), nrm[:0], parallel=v),
        lambda v: two_bone_ik_batch(a, b, c, t, 0.01, q2, q2, q2.copy(), q2.copy(), parallel=v),
        lambda v: align_bones_to_terrain(t_, q.copy(), np.array([0, 1, 0], F), p, bone, 1.0,
                                         contacts=contacts, parallel=v),
    ]
    for call in calls:
        for bad in ("no", None, 2, 0.5, [True]):
            with pytest.raises(TypeError, match="parallel: expected a bool"):
                call(bad)
    assert (contacts[0] == 7).all() and (contacts[3] == 7).all()   # nothing written
    for call in calls:
        for good in (True, False, np.True_, 1, 0):
            call(good)
