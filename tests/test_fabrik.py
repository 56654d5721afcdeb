"""FABRIK: invariants of SEMANTICS.md section 1, reference agreement, batch/parallel identity."""
import math
import threading

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st, HealthCheck

import meep_ik.fabrik as F
from meep_ik.reference.fabrik import fabrik_reference, fabrik_rotations_reference

f32 = np.float32


def random_chain(rng, n, scale=1.0, zero_frac=0.0):
    lengths = rng.uniform(0.2, 1.5, n - 1).astype(f32) * f32(scale)
    if zero_frac:
        lengths[rng.random(n - 1) < zero_frac] = 0
    dirs = rng.normal(size=(n - 1, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pos = np.zeros((n, 3))
    pos[1:] = np.cumsum(dirs * lengths[:, None], axis=0)
    return pos.astype(f32), lengths


def random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(f32)


def bone_lengths(pos):
    return np.linalg.norm(np.diff(pos.astype(np.float64), axis=-2), axis=-1)


chains = st.builds(
    lambda seed, n, zero, tfrac, offset: (seed, n, zero, tfrac, offset),
    st.integers(0, 2**31), st.integers(2, 14), st.sampled_from([0.0, 0.3]),
    st.floats(0.0, 1.6), st.floats(-50, 50),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(chains)
def test_invariants_root_lengths_finite_and_reach(case):
    seed, n, zero, tfrac, offset = case
    rng = np.random.default_rng(seed)
    pos, lengths = random_chain(rng, n, zero_frac=zero)
    pos += f32(offset)
    origin = (pos[0] + rng.normal(size=3) * 0.3).astype(f32)
    d = rng.normal(size=3)
    target = (origin + d / np.linalg.norm(d) * tfrac * lengths.sum()).astype(f32)
    res = F.fabrik3d_solve_primitive(pos.reshape(-1), lengths, origin, target, 300, 1e-7)
    assert np.isfinite(pos).all()
    assert np.array_equal(pos[0], origin)                       # root pinned exactly
    np.testing.assert_allclose(bone_lengths(pos), lengths, rtol=1e-5, atol=2e-6 * (1 + abs(offset)))
    dist = float(np.linalg.norm(target.astype(np.float64) - origin))
    if dist > lengths.astype(np.float64).sum() * (1 + 1e-6):
        assert res.iterations == 0
    elif dist < 0.98 * lengths.sum() and lengths.max() < 0.5 * lengths.sum():
        # reachable with slack: FABRIK converges; the kernel reports what it measured
        assert res.distance_sq <= 1e-7 + 1e-10 * offset**2
        assert res.distance_sq == pytest.approx(float(np.sum((pos[-1] - target.astype(np.float64)) ** 2)), abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.integers(2, 12), st.floats(1.01, 5.0))
def test_unreachable_lays_chain_straight_toward_target(seed, n, over):
    rng = np.random.default_rng(seed)
    pos, lengths = random_chain(rng, n)
    origin = rng.normal(size=3).astype(f32)
    d = rng.normal(size=3)
    u = d / np.linalg.norm(d)
    target = (origin + u * over * lengths.sum()).astype(f32)
    res = F.fabrik3d_solve_primitive(pos.reshape(-1), lengths, origin, target)
    assert res.iterations == 0
    want = origin + np.concatenate([[0], np.cumsum(lengths)])[:, None] * u
    np.testing.assert_allclose(pos, want, atol=1e-5 * lengths.sum())
    np.testing.assert_allclose(res.distance_sq, ((over - 1) * lengths.sum()) ** 2, rtol=1e-3)


def test_tolerance_is_squared_distance_and_early_exit():
    pos = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0]], f32)
    lengths = np.ones(3, f32)
    target = np.array([1.0, 2.0, 0.5], f32)
    loose = pos.copy()
    r_loose = F.fabrik3d_solve_primitive(loose.reshape(-1), lengths, pos[0].copy(), target, 50, 1e-2)
    tight = pos.copy()
    r_tight = F.fabrik3d_solve_primitive(tight.reshape(-1), lengths, pos[0].copy(), target, 50, 1e-10)
    assert r_loose.distance_sq <= 1e-2 < (1e-2) ** 0.5  # a squared threshold, not a distance
    assert 1 <= r_loose.iterations < r_tight.iterations
    # already solved: nothing moves, zero iterations
    again = tight.copy()
    r = F.fabrik3d_solve_primitive(again.reshape(-1), lengths, pos[0].copy(), tight[-1].copy(), 50, 1e-10)
    assert r.iterations == 0 and np.array_equal(again, tight)
    # max_iterations bounds the passes
    capped = pos.copy()
    assert F.fabrik3d_solve_primitive(capped.reshape(-1), lengths, pos[0].copy(), target, 1, 0.0).iterations == 1


@pytest.mark.parametrize("case", ["coincident", "zero_lengths", "target_on_origin", "all_zero", "single_joint"])
def test_degenerate_input_stays_finite(case):
    n = 6
    pos = np.zeros((n, 3), f32)
    lengths = np.ones(n - 1, f32)
    origin = np.zeros(3, f32)
    target = np.array([1.0, 2.0, 0.0], f32)
    if case == "zero_lengths":
        pos[:, 1] = np.arange(n)
        lengths[::2] = 0
    elif case == "target_on_origin":
        pos[:, 0] = np.arange(n)
        target = origin.copy()
    elif case == "all_zero":
        lengths[:] = 0
        target = origin.copy()
    elif case == "single_joint":
        pos, lengths = pos[:1].copy(), lengths[:0].copy()
    rot = np.tile(np.array([0, 0, 0, 1], f32), (len(pos), 1))
    F.fabrik_solve(pos, rot, lengths, origin, target, 20)
    assert np.isfinite(pos).all() and np.isfinite(rot).all()
    np.testing.assert_allclose(np.linalg.norm(rot, axis=1), 1, atol=1e-6)
    np.testing.assert_allclose(bone_lengths(pos), lengths, atol=1e-5)
    assert np.array_equal(pos[0], origin)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.integers(2, 12), st.floats(0.1, 1.5), st.booleans())
def test_njit_agrees_with_reference(seed, n, tfrac, limited):
    # a target at exactly full extension is reachable in one precision and not the other
    assume(abs(tfrac - 1.0) > 1e-3)
    rng = np.random.default_rng(seed)
    pos, lengths = random_chain(rng, n)
    origin = pos[0].copy()
    d = rng.normal(size=3)
    target = (origin + d / np.linalg.norm(d) * tfrac * lengths.sum()).astype(f32)
    kw = {}
    if limited:
        kw = dict(cone_limits=rng.uniform(0.5, 2.5, n - 1).astype(f32))
    want, it_ref, _ = fabrik_reference(pos.tolist(), lengths.tolist(), origin.tolist(), target.tolist(), 6, 0.0,
                                       **{k: v.tolist() for k, v in kw.items()})
    got = pos.copy()
    res = F.fabrik3d_solve_primitive(got.reshape(-1), lengths, origin, target, 6, 0.0, **kw)
    if res.distance_sq > 1e-10:  # float32 can land exactly on the target a pass earlier
        assert res.iterations == it_ref
    np.testing.assert_allclose(got, np.array(want), atol=2e-4 * lengths.sum())


def test_rotations_follow_bones_and_match_reference():
    rng = np.random.default_rng(3)
    pos, lengths = random_chain(rng, 7)
    rot = random_rotations(rng, 7)
    before, rot0 = pos.copy(), rot.copy()
    target = (pos[0] + np.array([1.0, 1.5, -0.5])).astype(f32)
    F.fabrik_solve(pos, rot, lengths, pos[0].copy(), target, 10)
    want = fabrik_rotations_reference(before.astype(float).tolist(), pos.astype(float).tolist(), rot0.tolist())
    np.testing.assert_allclose(rot, np.array(want), atol=1e-6)
    assert np.array_equal(rot[-1], rot0[-1])  # the tip has no bone: its rotation is kept
    # delta = rot_new * rot_old^-1 carries each bone's old direction onto its new one
    from scipy.spatial.transform import Rotation as R
    for i in range(6):
        delta = R.from_quat(rot[i].astype(float)) * R.from_quat(rot0[i].astype(float)).inv()
        b0 = before[i + 1] - before[i]
        b1 = pos[i + 1] - pos[i]
        np.testing.assert_allclose(delta.apply(b0 / np.linalg.norm(b0)), b1 / np.linalg.norm(b1), atol=1e-5)


def make_batch(rng, m, n, per_chain_lengths=False):
    P = np.empty((m, n, 3), f32)
    Ls = np.empty((m, n - 1), f32)
    for k in range(m):
        P[k], Ls[k] = random_chain(rng, n)
    if not per_chain_lengths:
        Ls[:] = Ls[0]
        for k in range(m):  # rebuild with the shared lengths
            d = np.diff(P[k].astype(float), axis=0)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            P[k, 1:] = np.cumsum(d * Ls[0][:, None], axis=0)
    O = P[:, 0].copy()
    d = rng.normal(size=(m, 3))
    frac = rng.uniform(0.0, 1.3, (m, 1))
    T = (O + d / np.linalg.norm(d, axis=1, keepdims=True) * frac * Ls.sum(1, keepdims=True)).astype(f32)
    T[::7] = O[::7]  # some targets on the origin
    return P, (Ls if per_chain_lengths else Ls[0].copy()), O, T


@pytest.mark.parametrize("per_chain", [False, True])
@pytest.mark.parametrize("limited", [False, True])
def test_batch_equals_loop_of_singles_and_parallel_equals_serial(per_chain, limited):
    rng = np.random.default_rng(11)
    m, n = 600, 8  # not a multiple of the 256-chain block
    P, L, O, T = make_batch(rng, m, n, per_chain)
    R0 = np.tile(random_rotations(rng, n), (m, 1, 1))
    kw = dict(cone_limits=np.full(n - 1, 1.2, f32)) if limited else {}
    Pb, Rb = P.copy(), R0.copy()
    res = F.fabrik_solve_batch(Pb, L, O, T, 10, 1e-7, rotations=Rb, **kw)
    Pp, Rp = P.copy(), R0.copy()
    resp = F.fabrik_solve_batch(Pp, L, O, T, 10, 1e-7, rotations=Rp, parallel=True, **kw)
    assert np.array_equal(Pb, Pp) and np.array_equal(Rb, Rp)
    assert np.array_equal(res.iterations, resp.iterations) and np.array_equal(res.distance_sq, resp.distance_sq)
    for k in range(m):
        p, r = P[k].copy(), R0[k].copy()
        one = F.fabrik_solve(p, r, L[k] if per_chain else L, O[k], T[k], 10, 1e-7, **kw)
        assert np.array_equal(p, Pb[k]) and np.array_equal(r, Rb[k]), k
        assert one.iterations == res.iterations[k] and np.float32(one.distance_sq) == res.distance_sq[k]
    assert (res.iterations > 1).any() and ((res.iterations == 0).any() or limited)  # exercised both exits
    # chains retiring at different passes inside one block while others run on (the passes
    # keep moving a retired chain's column: its result must come from the copy taken when it
    # retired), and chains still unconverged at the last pass
    early = (res.iterations > 0) & (res.iterations < 10)
    assert early.sum() > 100 and (res.iterations == 10).any() and len(np.unique(res.iterations[early])) >= 5


@given(st.floats(0.0, 1e39, allow_nan=False) | st.sampled_from([0.0, 1e-7, 1e-45, 3.4028235e38, 1e300]))
def test_tolerance_rounded_down_to_float32_decides_as_float64(tol):
    # the lock-step convergence test compares float32 distances with the largest float32 <= tol
    from meep_ik._kernels.fabrik import round_down_f32
    t = round_down_f32(tol)
    assert isinstance(t, (float, np.floating)) and np.float32(t) == t and float(t) <= tol
    with np.errstate(over="ignore"):        # FLT_MAX's successor is inf
        up = np.nextafter(np.float32(t), np.float32(np.inf))
    assert float(up) > tol


@pytest.mark.parametrize("n", [8, 32])
def test_straight_start_flushes_denormals_alike_in_every_path(n):
    """From a straight, axis-aligned start, float32 FABRIK makes values like 1e-45 (each one a
    slow microcode assist); the kernels flush denormals to zero, the same way in the batch,
    the parallel batch and single solves, and leave the caller's floating-point mode as it
    was."""
    rng = np.random.default_rng(n)
    m = 300
    L = np.full(n - 1, 0.5, f32)
    P = np.zeros((m, n, 3), f32)
    P[:, :, 1] = np.arange(n) * 0.5
    d = rng.normal(size=(m, 3))
    T = (d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.2, 0.95, (m, 1)) * L.sum()).astype(f32)
    O = np.zeros((m, 3), f32)
    Pb, Pp = P.copy(), P.copy()
    rb = F.fabrik_solve_batch(Pb, L, O, T, 10, 0.0)
    rp = F.fabrik_solve_batch(Pp, L, O, T, 10, 0.0, parallel=True)
    assert np.array_equal(Pb, Pp) and np.array_equal(rb.iterations, rp.iterations)
    for k in range(0, m, 7):
        p = P[k].copy()
        one = F.fabrik3d_solve_primitive(p.reshape(-1), L, O[k], T[k], 10, 0.0)
        assert np.array_equal(p, Pb[k]) and one.iterations == rb.iterations[k], k
    tiny = np.finfo(f32).tiny
    assert not ((Pb != 0) & (np.abs(Pb) < tiny)).any()      # no denormal left in the output
    assert np.float32(1e-30) * np.float32(1e-10) != 0         # the caller's mode is back (IEEE)


def test_transpose8_moves_an_8x8_block():
    # the register transpose used by the batch load/unload, at scattered row offsets
    from numba import njit
    from meep_ik._kernels._llvm import transpose8

    @njit
    def run(src, so, dst, do):
        transpose8(src, so, dst, do)

    rng = np.random.default_rng(3)
    src = rng.normal(size=200).astype(f32)
    dst = np.zeros(300, f32)
    so = tuple(int(x) for x in rng.choice(192, 8, replace=False))
    do = tuple(int(x) for x in np.arange(8) * 37 + 5)
    run(src, so, dst, do)
    want = np.zeros(300, f32)
    for i in range(8):
        for j in range(8):
            want[do[i] + j] = src[so[j] + i]
    assert np.array_equal(dst, want)



def test_select_is_the_conditional_expression():
    # the kernels' select intrinsic: the conditional expression's value and type, for mixed
    # float / int operands (unified as the expression unifies them), -0.0 and NaN kept
    from numba import njit
    from meep_ik._kernels._llvm import select

    @njit
    def both(c, a, b, i):
        return select(c, a, b), (a if c else b), select(c, i, 0), (i if c else 0)

    for c in (True, False):
        for a, b in ((f32(-0.0), f32(0.0)), (f32(np.nan), f32(2.5)), (np.float64(1e300), f32(3))):
            s, e, si, ei = both(c, a, b, np.int64(7))
            assert type(s) is type(e) and np.array_equal(s, e, equal_nan=True)
            assert np.signbit(s) == np.signbit(e) and si == ei and type(si) is type(ei)
    with pytest.raises(Exception, match="select"):     # a non-boolean condition is refused
        njit(lambda x: select(x, 1.0, 2.0))(1.5)

def test_batch_with_chains_solved_on_entry_equals_singles():
    """Chains already solved on entry (root on the origin, tip within tolerance, bones at
    their lengths) sit in one block with chains whose tip is on target but whose bones are
    wrong, with unreachable targets and with ordinary ones: each is what its single solve
    gives, and only the first kind uses no pass."""
    rng = np.random.default_rng(21)
    m, n = 300, 6
    P, L, O, T = make_batch(rng, m, n)
    kinds = np.arange(m) % 4           # 0 solved, 1 tip on target with a wrong bone, 2 far, 3 as made
    T[kinds == 0] = P[kinds == 0, -1]
    T[kinds == 1] = P[kinds == 1, -1]
    P[kinds == 1, 1:] += np.float32(0.01)   # bone 0 stretched: the shortcut must not apply
    T[kinds == 1] = P[kinds == 1, -1]
    d = rng.normal(size=(m, 3))
    far = (O + d / np.linalg.norm(d, axis=1, keepdims=True) * 2.0 * L.sum()).astype(f32)
    T[kinds == 2] = far[kinds == 2]
    Pb = P.copy()
    res = F.fabrik_solve_batch(Pb, L, O, T, 10, 1e-7)
    for k in range(m):
        p = P[k].copy()
        one = F.fabrik3d_solve_primitive(p.reshape(-1), L, O[k], T[k], 10, 1e-7)
        assert np.array_equal(p, Pb[k]) and one.iterations == res.iterations[k], k
    # (a made chain's float32 bones can miss their lengths by more than rtol 1e-5: those iterate)
    zero = (kinds == 0) & (res.iterations == 0)
    assert zero.sum() > 0.5 * (kinds == 0).sum() and np.array_equal(Pb[zero], P[zero])
    assert (res.iterations[kinds == 1] >= 1).all() and (res.iterations[kinds == 2] == 0).all()
    np.testing.assert_allclose(np.linalg.norm(np.diff(Pb[kinds == 1], axis=1), axis=2),
                               np.broadcast_to(L, (int((kinds == 1).sum()), n - 1)), rtol=1e-5)


def test_positions_only_batch_equals_primitive():
    rng = np.random.default_rng(5)
    P, L, O, T = make_batch(rng, 300, 5)
    Pb = P.copy()
    F.fabrik_solve_batch(Pb, L, O, T, 7)
    for k in range(300):
        p = P[k].copy()
        F.fabrik3d_solve_primitive(p.reshape(-1), L, O[k], T[k], 7)
        assert np.array_equal(p, Pb[k])


@pytest.mark.parametrize("rotations", [True, False])
@pytest.mark.parametrize("parallel", [False, True])
def test_ragged_equals_singles(parallel, rotations, monkeypatch):
    # scattered lengths (one at a time) mixed with lengths common enough for the lock-step
    # kernels (RAGGED_LOCKSTEP_MIN chains or more, single-joint chains included)
    rng = np.random.default_rng(8)
    sizes = np.concatenate([rng.integers(1, 20, 150), np.full(300, 8), np.full(F.RAGGED_LOCKSTEP_MIN, 1),
                            np.full(F.RAGGED_LOCKSTEP_MIN + 1, 5)])
    rng.shuffle(sizes)
    sizes[3] = 80  # longer than the 64-joint scratch
    chains = [random_chain(rng, int(s)) for s in sizes]
    pos = np.concatenate([c[0] for c in chains])
    lengths = np.concatenate([c[1] for c in chains])
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    O = np.array([c[0][0] for c in chains], f32)
    T = (O + rng.normal(size=(len(sizes), 3)) * 2).astype(f32)
    rot = random_rotations(rng, len(pos))
    locked = []
    name = "solve_batch_parallel" if parallel else "solve_batch"
    real = getattr(F.K, name)
    monkeypatch.setattr(F.K, name, lambda *a: (locked.append(a[0].shape[1]), real(*a))[1])
    P2, R2 = pos.copy(), rot.copy()
    kw = dict(rotations=R2) if rotations else {}
    res = F.fabrik_solve_ragged(P2, lengths, offsets, O, T, 9, parallel=parallel, **kw)
    assert sorted(locked) == [1, 5, 8]
    for k, (p, l) in enumerate(chains):
        p = p.copy()
        r = rot[offsets[k]:offsets[k + 1]].copy()
        one = F.fabrik_solve(p, r, l, O[k], T[k], 9)
        assert np.array_equal(p, P2[offsets[k]:offsets[k + 1]]), k
        if rotations:
            assert np.array_equal(r, R2[offsets[k]:offsets[k + 1]]), k
        assert one.iterations == res.iterations[k] and np.float32(one.distance_sq) == res.distance_sq[k]
    if not rotations:
        assert np.array_equal(R2, rot)


_RAGGED_ALLOCATIONS = r"""
import sys
import numpy as np
from numba.core.runtime import rtsys
import meep_ik.fabrik as F

parallel = sys.argv[1] == "1"
rng = np.random.default_rng(5)


def batch(m):
    sizes = rng.integers(3, 9, m)
    pos = np.concatenate([np.cumsum(rng.normal(size=(k, 3)), axis=0) for k in sizes]).astype(np.float32)
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    L = np.concatenate([np.linalg.norm(np.diff(pos[off[i]:off[i + 1]], axis=0), axis=1)
                        for i in range(m)]).astype(np.float32)
    O = pos[off[:-1]].copy()
    T = (O + rng.normal(size=(m, 3))).astype(np.float32)
    q = rng.normal(size=(len(pos), 4))
    return pos, L, off, O, T, (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def allocations(args):
    pos, L, off, O, T, rot = args
    F.fabrik_solve_ragged(pos.copy(), L, off, O, T, 4, rotations=rot.copy(), parallel=parallel)
    a = rtsys.get_allocation_stats().alloc
    F.fabrik_solve_ragged(pos.copy(), L, off, O, T, 4, rotations=rot.copy(), parallel=parallel)
    return rtsys.get_allocation_stats().alloc - a


print(allocations(batch(10)), allocations(batch(40)))
"""


@pytest.mark.parametrize("parallel", [False, True])
def test_ragged_with_rotations_allocates_per_call_not_per_chain(parallel):
    """Scattered chains with rotations allocated a scratch for every chain on every call (19
    allocations for 10 chains, 49 for 40: found by a review); now one per call (per 64
    chains in parallel): the count does not grow with the chains.  (numba counts
    allocations only when NUMBA_NRT_STATS is set at start-up: a fresh process.)"""
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_NRT_STATS="1")
    p = subprocess.run([sys.executable, "-c", _RAGGED_ALLOCATIONS, "1" if parallel else "0"],
                       capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    few, many = map(int, p.stdout.split())
    assert few == many, (few, many)


def test_long_chain_beyond_scratch_matches_reference():
    rng = np.random.default_rng(2)
    pos, lengths = random_chain(rng, 100, scale=0.1)
    target = (pos[0] + np.array([2.0, 3.0, 1.0])).astype(f32)
    want, _, _ = fabrik_reference(pos.tolist(), lengths.tolist(), pos[0].tolist(), target.tolist(), 5, 0.0)
    got = pos.copy()
    F.fabrik3d_solve_primitive(got.reshape(-1), lengths, pos[0].copy(), target, 5, 0.0)
    np.testing.assert_allclose(got, np.array(want), atol=1e-3)


def threads_disagreeing(solve, wants, reps):
    """Run ``solve(i)`` ``reps`` times on one thread per case, all started together; returns
    the cases whose result (a tuple of arrays) ever differed from ``wants[i]``."""
    bad = []
    barrier = threading.Barrier(len(wants))

    def work(i):
        barrier.wait()
        for _ in range(reps):
            if not all(np.array_equal(g, w) for g, w in zip(solve(i), wants[i])):
                bad.append(i)
                return

    ts = [threading.Thread(target=work, args=(i,)) for i in range(len(wants))]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    return bad


def test_threads_do_not_share_scratch():
    rng = np.random.default_rng(4)
    cases, wants = [], []
    for _ in range(8):
        pos, lengths = random_chain(rng, 40)
        target = (pos[0] + rng.normal(size=3) * 5).astype(f32)
        want = pos.copy()
        F.fabrik3d_solve_primitive(want.reshape(-1), lengths, pos[0].copy(), target, 50, 0.0)
        cases.append((pos, lengths, target))
        wants.append((want,))

    def solve(i):
        pos, lengths, target = cases[i]
        p = pos.copy()
        F.fabrik3d_solve_primitive(p.reshape(-1), lengths, pos[0].copy(), target, 50, 0.0)
        return (p,)

    assert not threads_disagreeing(solve, wants, 200)


# ------------------------------------------------------------------ joint limits

def angle(u, v):
    u = u / np.linalg.norm(u)
    v = v / np.linalg.norm(v)
    return math.acos(np.clip(np.dot(u, v), -1, 1))


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31), st.integers(3, 10), st.floats(0.05, 1.5))
def test_cone_limits_hold_at_every_bone(seed, n, cone):
    rng = np.random.default_rng(seed)
    # start inside the limits: a gently curved chain
    lengths = rng.uniform(0.3, 1.0, n - 1).astype(f32)
    pos = np.zeros((n, 3), f32)
    pos[1:, 1] = np.cumsum(lengths)
    r0 = np.array([0, 1.0, 0])
    target = (rng.normal(size=3) * lengths.sum()).astype(f32)
    cones = np.full(n - 1, cone, f32)
    F.fabrik3d_solve_primitive(pos.reshape(-1), lengths, np.zeros(3, f32), target, 20, 1e-7, cone_limits=cones)
    assert np.isfinite(pos).all()
    np.testing.assert_allclose(bone_lengths(pos), lengths, rtol=1e-5, atol=1e-6)
    bones = np.diff(pos.astype(float), axis=0)
    assert angle(bones[0], r0) <= cone + 1e-4
    for i in range(1, n - 1):
        assert angle(bones[i], bones[i - 1]) <= cone + 1e-4


@pytest.mark.parametrize("cone", [0.5, 1.2])
def test_cone_limited_chain_toward_a_target_behind_the_root_keeps_its_bone_lengths(cone):
    """A target straight behind the root (opposite bone 0's start): bone 0's direction is
    then (nearly) opposite its reference, where d - (d . r) r is mostly rounding and partly
    along r, and the clamped bone came out 35-70% long for ~1 in 200 directions (found by a
    review; the float64 reference had the same flaw at 1e-15).  Every bone keeps its length
    on 400 random directions, njit (single and batch) and reference alike."""
    rng = np.random.default_rng(11)
    lengths = np.ones(2, f32)
    cones = np.full(2, cone, f32)
    for _ in range(400):
        v = rng.normal(size=3)
        v = (v / np.linalg.norm(v)).astype(f32)
        pos = np.stack([np.zeros(3), v, 2.0 * v]).astype(f32)
        target = (-1.5 * v).astype(f32)
        p = pos.copy()
        F.fabrik3d_solve_primitive(p.reshape(-1), lengths, np.zeros(3, f32), target, 10, 0.0,
                                   cone_limits=cones)
        np.testing.assert_allclose(bone_lengths(p), lengths, rtol=1e-5)
        P = pos[None].copy()
        F.fabrik_solve_batch(P, lengths, np.zeros((1, 3), f32), target[None], 10, 0.0,
                             cone_limits=cones)
        assert np.array_equal(P[0], p)
        q, _, _ = fabrik_reference(pos.tolist(), lengths.tolist(), [0.0] * 3, target.tolist(), 10,
                                   0.0, cone_limits=cones.tolist())
        np.testing.assert_allclose(bone_lengths(np.array(q)), lengths, rtol=1e-9)


def test_rotation_reference_takes_a_zero_rotation_as_identity_like_the_kernel():
    """A zero world rotation: the njit solve makes it identity times the arc; the reference
    divided by its zero norm (found by a review)."""
    before = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0]], f32)
    rots = np.array([[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1]], f32)
    P, Rt = before.copy(), rots.copy()
    F.fabrik_solve(P, Rt, np.ones(2, f32), np.zeros(3, f32), np.array([1.5, 0, 0], f32), 20)
    want = fabrik_rotations_reference(before.tolist(), P.astype(float).tolist(), rots.tolist())
    np.testing.assert_allclose(Rt, np.array(want), atol=1e-6)
    assert np.isfinite(Rt).all()
    # identity times the arc, as with an identity rotation given (both gave identity, the
    # turn of the bone lost: found by a later review)
    Pi, Ri = before.copy(), np.tile(np.array([0, 0, 0, 1], f32), (3, 1))
    F.fabrik_solve(Pi, Ri, np.ones(2, f32), np.zeros(3, f32), np.array([1.5, 0, 0], f32), 20)
    assert np.array_equal(Rt, Ri) and abs(Rt[0, 3]) < 0.99
    want_i = fabrik_rotations_reference(before.tolist(), P.astype(float).tolist(),
                                        np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)).tolist())
    np.testing.assert_allclose(np.array(want), np.array(want_i), atol=1e-12)


def test_hinge_keeps_bones_in_plane_and_still_reaches():
    n = 4
    lengths = np.ones(n - 1, f32)
    pos = np.zeros((n, 3), f32)
    pos[1:, 1] = np.cumsum(lengths)
    hinge = np.tile(np.array([0, 0, 1], f32), (n - 1, 1))   # bend in the XY plane only
    for target in ([1.5, 1.5, 0.0], [0.5, -1.0, 0.0], [1.0, 1.0, 1.0]):
        p = pos.copy()
        target = np.array(target, f32)
        res = F.fabrik3d_solve_primitive(p.reshape(-1), lengths, np.zeros(3, f32), target, 100, 1e-8,
                                         hinge_axes=hinge)
        bones = np.diff(p.astype(float), axis=0)
        assert np.abs(bones[:, 2]).max() < 1e-5
        if target[2] == 0:
            assert res.distance_sq < 1e-6
        else:
            assert res.distance_sq > 0.9  # out of plane: cannot reach, but stays in plane


def test_limits_off_is_the_unlimited_solver():
    rng = np.random.default_rng(9)
    pos, lengths = random_chain(rng, 6)
    target = (pos[0] + 0.5).astype(f32)
    a, b = pos.copy(), pos.copy()
    F.fabrik3d_solve_primitive(a.reshape(-1), lengths, pos[0].copy(), target, 5)
    F.fabrik3d_solve_primitive(b.reshape(-1), lengths, pos[0].copy(), target, 5, cone_limits=None, hinge_axes=None)
    assert np.array_equal(a, b)


# ------------------------------------------------------------------ bad input

def good_args():
    pos = np.zeros(12, f32)
    pos[1::3] = np.arange(4)
    return dict(positions=pos, lengths=np.ones(3, f32), origin=np.zeros(3, f32),
                target=np.array([1, 1, 0], f32))


@pytest.mark.parametrize("mutate, exc, words", [
    (lambda a: a.update(positions=a["positions"].astype(np.float64)), TypeError, ["positions", "float32", "ascontiguousarray"]),
    (lambda a: a.update(positions=list(a["positions"])), TypeError, ["positions", "numpy array"]),
    (lambda a: a.update(lengths=np.ones(4, f32)), ValueError, ["lengths", "3 bone lengths"]),
    (lambda a: a.update(lengths=np.array([1, -1, 1], f32)), ValueError, ["lengths", "negative"]),
    (lambda a: a.update(lengths=np.array([1, np.nan, 1], f32)), ValueError, ["lengths", "NaN"]),
    (lambda a: a.update(positions=np.zeros(24, f32)[::2]), ValueError, ["positions", "C-contiguous"]),
    (lambda a: a.update(positions=np.zeros(11, f32)), ValueError, ["positions", "3n"]),
    (lambda a: a.update(target=np.zeros(2, f32)), ValueError, ["target", "(3,)"]),
    (lambda a: a.update(origin=np.zeros(3, np.float64)), TypeError, ["origin", "float32"]),
    (lambda a: a.update(target=np.array([np.inf, 0, 0], f32)), ValueError, ["target", "finite"]),
    (lambda a: a.update(target=a["positions"][3:6]), ValueError, ["positions", "shares memory", "target"]),
    (lambda a: a.update(max_iterations=0), ValueError, ["max_iterations"]),
    (lambda a: a.update(max_iterations=2.5), TypeError, ["max_iterations"]),
    (lambda a: a.update(distance_tolerance=-1.0), ValueError, ["distance_tolerance"]),
    (lambda a: a.update(cone_limits=np.ones(2, f32)), ValueError, ["cone_limits"]),
    (lambda a: a.update(hinge_axes=np.ones((3, 3), f32)), ValueError, ["hinge_axes", "unit"]),
])
def test_primitive_rejects_bad_input_before_writing(mutate, exc, words):
    args = good_args()
    mutate(args)
    snapshot = {k: np.copy(v) for k, v in args.items() if isinstance(v, np.ndarray)}
    with pytest.raises(exc) as e:
        F.fabrik3d_solve_primitive(**args)
    for w in words:
        assert w in str(e.value), (w, str(e.value))
    for k, v in snapshot.items():
        assert np.array_equal(args[k], v, equal_nan=True), k


def test_read_only_output_is_rejected():
    args = good_args()
    args["positions"].setflags(write=False)
    with pytest.raises(ValueError, match="read-only"):
        F.fabrik3d_solve_primitive(**args)


def test_batch_rejects_bad_input_before_writing():
    rng = np.random.default_rng(0)
    P, L, O, T = make_batch(rng, 10, 4)
    rot = np.tile(np.array([0, 0, 0, 1], f32), (10, 4, 1))
    P0, R0 = P.copy(), rot.copy()
    bad_calls = [
        (dict(targets=T[:9]), ValueError, "targets"),
        (dict(lengths=np.ones((9, 3), f32)), ValueError, "lengths"),
        (dict(rotations=rot[:, :3]), ValueError, "rotations"),
        (dict(rotations=rot.astype(np.float64)), TypeError, "rotations"),
        (dict(iterations=np.zeros(10, np.int64)), TypeError, "iterations"),
        (dict(rotations=rot, distance_sq=np.zeros(20, f32)[::2]), ValueError, "C-contiguous"),
        (dict(rotations=rot, iterations=np.zeros(10, np.int32), distance_sq=np.zeros(10, f32)[:9]), ValueError, "distance_sq"),
    ]
    for over, exc, word in bad_calls:
        args = dict(positions=P, lengths=L, origins=O, targets=T)
        kw = {k: v for k, v in over.items() if k in ("rotations", "iterations", "distance_sq")}
        args.update({k: v for k, v in over.items() if k not in kw})
        with pytest.raises(exc, match=word):
            F.fabrik_solve_batch(args.pop("positions"), args.pop("lengths"), args.pop("origins"),
                                 args.pop("targets"), **kw)
        assert np.array_equal(P, P0) and np.array_equal(rot, R0)


def test_ragged_rejects_bad_offsets():
    pos = np.zeros((6, 3), f32)
    with pytest.raises(ValueError, match="offsets"):
        F.fabrik_solve_ragged(pos, np.ones(4, f32), np.array([0, 4, 5], np.int64), np.zeros((2, 3), f32),
                              np.zeros((2, 3), f32))
    with pytest.raises(TypeError, match="offsets"):
        F.fabrik_solve_ragged(pos, np.ones(4, f32), np.array([0, 3, 6], np.int32), np.zeros((2, 3), f32),
                              np.zeros((2, 3), f32))


def test_fabrik_solve_rejects_aliasing_and_nan_rotations_before_writing():
    args = good_args()
    pos = args["positions"].reshape(4, 3)
    rot = np.tile(np.array([0, 0, 0, 1], f32), (4, 1))
    p0, r0 = pos.copy(), rot.copy()
    with pytest.raises(ValueError, match="rotations"):
        bad = rot.copy()
        bad[2, 1] = np.nan
        F.fabrik_solve(pos, bad, args["lengths"], args["origin"], args["target"])
    buf = np.zeros(28, f32)  # rotations overlapping positions' memory
    buf[:12] = p0.reshape(-1)
    with pytest.raises(ValueError, match="shares memory"):
        F.fabrik_solve(buf[:12].reshape(4, 3), buf[8:24].reshape(4, 4), args["lengths"], args["origin"], args["target"])
    assert np.array_equal(buf[:12], p0.reshape(-1))
    assert np.array_equal(pos, p0) and np.array_equal(rot, r0)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 700), st.integers(1, 9), st.integers(0, 2**31))
def test_parallel_equals_serial_any_size(m, n, seed):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(m, n, 3)).astype(f32)
    L = rng.uniform(0, 1, n - 1).astype(f32)
    O = rng.normal(size=(m, 3)).astype(f32)
    T = rng.normal(size=(m, 3)).astype(f32) * 2
    a, b = P.copy(), P.copy()
    ra = F.fabrik_solve_batch(a, L, O, T, 6)
    rb = F.fabrik_solve_batch(b, L, O, T, 6, parallel=True)
    assert np.array_equal(a, b) and np.array_equal(ra.iterations, rb.iterations)
    assert np.isfinite(a).all()


# ------------------------------------------------------------------ review additions

def test_tolerance_exit_is_the_first_pass_with_squared_error_within_tolerance():
    # The error after k passes, d2[k], from capped solves; with a tolerance the solver must stop
    # at the first k with d2[k] <= tol (a squared distance): not earlier, not later.
    pos = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0]], f32)
    lengths = np.ones(3, f32)
    target = np.array([1.0, 2.0, 0.5], f32)
    d2 = [None]
    for k in range(1, 40):
        p = pos.copy()
        d2.append(F.fabrik3d_solve_primitive(p.reshape(-1), lengths, pos[0].copy(), target, k, 0.0).distance_sq)
    checked = 0
    for tol in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6):
        want = next(k for k in range(1, 40) if d2[k] <= np.float32(tol))
        if d2[want] <= tol ** 2:
            continue  # would not tell a squared threshold from a plain one
        p = pos.copy()
        res = F.fabrik3d_solve_primitive(p.reshape(-1), lengths, pos[0].copy(), target, 50, tol)
        assert res.iterations == want, (tol, res.iterations, want)
        checked += 1
    assert checked >= 3


@pytest.mark.parametrize("limited", [False, True])
@pytest.mark.parametrize("case", ["zeros_target_on_origin", "tip_on_target_wrong_lengths"])
def test_tip_already_on_target_still_gets_its_bone_lengths(case, limited):
    # The "already solved" shortcut may only skip chains whose bones have their lengths: a
    # zero-initialised buffer with the target on the origin must come back with real bones.
    n = 5
    lengths = np.ones(n - 1, f32)
    origin = np.zeros(3, f32)
    pos = np.zeros((n, 3), f32)
    target = origin.copy()
    if case == "tip_on_target_wrong_lengths":
        pos[:, 1] = np.arange(n) * 0.5          # bones of 0.5, lengths say 1
        target = pos[-1].copy()
    kw = dict(cone_limits=np.full(n - 1, 3.0, f32)) if limited else {}
    want, _, _ = fabrik_reference(pos.tolist(), lengths.tolist(), origin.tolist(), target.tolist(), 30, 1e-7,
                                  **{k: v.tolist() for k, v in kw.items()})
    np.testing.assert_allclose(bone_lengths(np.array(want)), lengths, rtol=1e-5)
    rot = np.tile(np.array([0, 0, 0, 1], f32), (n, 1))
    outs = []
    for how in ("primitive", "solve", "batch"):
        p = pos.copy()
        if how == "primitive":
            res = F.fabrik3d_solve_primitive(p.reshape(-1), lengths, origin, target, 30, 1e-7, **kw)
            it = res.iterations
        elif how == "solve":
            res = F.fabrik_solve(p, rot.copy(), lengths, origin, target, 30, 1e-7, **kw)
            it = res.iterations
        else:
            P = p[None].copy()
            it = F.fabrik_solve_batch(P, lengths, origin[None], target[None], 30, 1e-7, **kw).iterations[0]
            p = P[0]
        assert it >= 1, how
        assert np.isfinite(p).all() and np.array_equal(p[0], origin)
        np.testing.assert_allclose(bone_lengths(p), lengths, rtol=1e-5, err_msg=how)
        outs.append(p)
    assert np.array_equal(outs[0], outs[1]) and np.array_equal(outs[0], outs[2])


def test_ragged_rejects_empty_chain_naming_offsets():
    pos = np.zeros((16, 3), f32)
    off = np.array([0, 8, 8, 16], np.int64)
    with pytest.raises(ValueError, match="offsets"):
        F.fabrik_solve_ragged(pos, np.ones(14, f32), off, np.zeros((3, 3), f32), np.ones((3, 3), f32))


def test_negative_cone_limit_message_names_cones_not_lengths():
    args = good_args()
    with pytest.raises(ValueError) as e:
        F.fabrik3d_solve_primitive(**args, cone_limits=np.array([1, -1, 1], f32))
    assert "cone_limits" in str(e.value) and "radians" in str(e.value) and "bone lengths" not in str(e.value)


def test_joint_limits_may_not_share_memory_with_outputs():
    # A batch writes distance_sq/positions block by block while later blocks still read the
    # limits: an aliased limit array would change under the solve (batch != singles).
    rng = np.random.default_rng(0)
    m, n = 300, 8
    P, L, O, T = make_batch(rng, m, n)
    d2 = np.zeros(m, f32)
    d2[:n - 1] = 1.0
    P0, d20 = P.copy(), d2.copy()
    with pytest.raises(ValueError, match="cone_limits"):
        F.fabrik_solve_batch(P, L, O, T, 5, cone_limits=d2[:n - 1], distance_sq=d2)
    assert np.array_equal(P, P0) and np.array_equal(d2, d20)
    # hinge rows read out of the positions being solved
    pos = np.zeros((n, 3), f32)
    pos[:, 2] = 1.0
    pos[0] = 0
    p0 = pos.copy()
    for call in (lambda: F.fabrik3d_solve_primitive(pos.reshape(-1), L, O[0], T[0], hinge_axes=pos[1:]),
                 lambda: F.fabrik_solve(pos, np.tile(np.array([0, 0, 0, 1], f32), (n, 1)), L, O[0], T[0],
                                        hinge_axes=pos[1:]),
                 lambda: F.fabrik_solve_batch(pos[None], L, O[:1], T[:1], hinge_axes=pos[1:])):
        with pytest.raises(ValueError, match="hinge_axes"):
            call()
        assert np.array_equal(pos, p0)


def _bad_base(n=4):
    p = np.zeros((n, 3), f32)
    p[:, 1] = np.arange(n)
    return dict(p=p, r=np.tile(np.array([0, 0, 0, 1], f32), (n, 1)), L=np.ones(n - 1, f32),
                o=np.zeros(3, f32), t=np.array([1, 1, 0], f32))


def _call_public(fn, a, limited):
    kw = dict(cone_limits=np.full(3, 1.0, f32)) if limited else {}
    if fn == "primitive":
        return F.fabrik3d_solve_primitive(a["p"].reshape(-1), a["L"], a["o"], a["t"], **kw)
    if fn == "solve":
        return F.fabrik_solve(a["p"], a["r"], a["L"], a["o"], a["t"], **kw)
    if fn == "batch":
        return F.fabrik_solve_batch(a["p"][None], a["L"], a["o"][None], a["t"][None], rotations=a["r"][None], **kw)
    return F.fabrik_solve_ragged(a["p"], a["L"], np.array([0, 4], np.int64), a["o"][None], a["t"][None],
                                 rotations=a["r"])


def _with_nan(x, i):
    x = x.copy()
    x.reshape(-1)[i] = np.nan
    return x


_BAD_CASES = [
    ("positions NaN", lambda a: a.update(p=_with_nan(a["p"], 4)), ValueError, ["positions", "finite"]),
    ("positions inf", lambda a: a.update(p=_with_nan(a["p"], 4) * 0 + np.inf), ValueError, ["positions", "finite"]),
    ("positions read-only", lambda a: a["p"].setflags(write=False), ValueError, ["positions", "read-only"]),
    ("positions float64", lambda a: a.update(p=a["p"].astype(np.float64)), TypeError, ["positions", "float32"]),
    ("lengths negative", lambda a: a.update(L=np.array([1, -1, 1], f32)), ValueError, ["lengths", "negative"]),
    ("lengths NaN", lambda a: a.update(L=np.array([1, np.nan, 1], f32)), ValueError, ["lengths", "finite"]),
    ("lengths count", lambda a: a.update(L=np.ones(4, f32)), ValueError, ["lengths"]),
    ("lengths strided", lambda a: a.update(L=np.ones(6, f32)[::2]), ValueError, ["lengths", "C-contiguous"]),
    ("origin NaN", lambda a: a.update(o=np.array([0, np.nan, 0], f32)), ValueError, ["origin", "finite"]),
    ("target inf", lambda a: a.update(t=np.array([0, np.inf, 0], f32)), ValueError, ["target", "finite"]),
    ("target float64", lambda a: a.update(t=np.array([0, 1, 0.0])), TypeError, ["target", "float32"]),
    ("rotations NaN", lambda a: a.update(r=_with_nan(a["r"], 5)), ValueError, ["rotations", "finite"]),
    ("rotations read-only", lambda a: a["r"].setflags(write=False), ValueError, ["rotations", "read-only"]),
    ("rotations float64", lambda a: a.update(r=a["r"].astype(np.float64)), TypeError, ["rotations", "float32"]),
]


@pytest.mark.parametrize("fn, limited", [("primitive", False), ("primitive", True), ("solve", False),
                                         ("solve", True), ("batch", False), ("batch", True), ("ragged", False)])
@pytest.mark.parametrize("label, mutate, exc, words", _BAD_CASES, ids=[c[0] for c in _BAD_CASES])
def test_every_public_function_rejects_bad_input_before_writing(fn, limited, label, mutate, exc, words):
    if fn == "primitive" and label.startswith("rotations"):
        pytest.skip("the primitive has no rotations")
    a = _bad_base()
    mutate(a)
    snap = {k: v.copy() for k, v in a.items()}
    with pytest.raises(exc) as e:
        _call_public(fn, a, limited)
    msg = str(e.value)
    for w in words:
        assert w in msg, (w, msg)
    for k, v in snap.items():
        assert np.array_equal(a[k], v, equal_nan=True), k


@pytest.mark.parametrize("n", [64, 65, 80])
def test_limited_single_and_batch_agree_around_the_64_joint_scratch(n):
    # n <= 64 runs in the per-thread scratch, n > 64 allocates: both must give the batch's bits
    rng = np.random.default_rng(n)
    P, L, O, T = make_batch(rng, 5, n)
    cones = np.full(n - 1, 0.4, f32)
    R0 = np.tile(random_rotations(rng, n), (5, 1, 1))
    Pb, Rb = P.copy(), R0.copy()
    res = F.fabrik_solve_batch(Pb, L, O, T, 6, 1e-7, rotations=Rb, cone_limits=cones)
    for k in range(5):
        p, r = P[k].copy(), R0[k].copy()
        one = F.fabrik_solve(p, r, L, O[k], T[k], 6, 1e-7, cone_limits=cones)
        q = P[k].copy()
        F.fabrik3d_solve_primitive(q.reshape(-1), L, O[k], T[k], 6, 1e-7, cone_limits=cones)
        assert np.array_equal(p, Pb[k]) and np.array_equal(r, Rb[k]) and np.array_equal(q, Pb[k])
        assert one.iterations == res.iterations[k]
    want, _, _ = fabrik_reference(P[1].tolist(), L.tolist(), O[1].tolist(), T[1].tolist(), 6, 1e-7,
                                  cone_limits=cones.tolist())
    np.testing.assert_allclose(Pb[1], np.array(want), atol=1e-3 * L.sum())


def test_threads_do_not_share_the_limit_and_rotation_scratch():
    # fabrik_solve keeps the old pose, and the joint-limit path its workspace, in per-thread
    # scratch buffers; threads solving different chains at once must not see each other's.
    rng = np.random.default_rng(6)
    cases, wants = [], []
    for i in range(8):
        pos, lengths = random_chain(rng, 40)
        rot = random_rotations(rng, 40)
        target = (pos[0] + rng.normal(size=3) * 5).astype(f32)
        kw = dict(cone_limits=np.full(39, 0.6, f32)) if i % 2 else {}
        p, r = pos.copy(), rot.copy()
        F.fabrik_solve(p, r, lengths, pos[0].copy(), target, 30, 0.0, **kw)
        cases.append((pos, rot, lengths, target, kw))
        wants.append((p, r))

    def solve(i):
        pos, rot, lengths, target, kw = cases[i]
        p, r = pos.copy(), rot.copy()
        F.fabrik_solve(p, r, lengths, pos[0].copy(), target, 30, 0.0, **kw)
        return p, r

    assert not threads_disagreeing(solve, wants, 100)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.integers(2, 10), st.floats(0.1, 0.9))
def test_non_binding_limits_solve_like_the_unlimited_solver(seed, n, tfrac):
    # cones of pi and no hinge bind nothing: the limit path must then be plain FABRIK
    rng = np.random.default_rng(seed)
    pos, lengths = random_chain(rng, n)
    d = rng.normal(size=3)
    target = (pos[0] + d / np.linalg.norm(d) * tfrac * lengths.sum()).astype(f32)
    a, b = pos.copy(), pos.copy()
    ra = F.fabrik3d_solve_primitive(a.reshape(-1), lengths, pos[0].copy(), target, 8, 0.0)
    rb = F.fabrik3d_solve_primitive(b.reshape(-1), lengths, pos[0].copy(), target, 8, 0.0,
                                    cone_limits=np.full(n - 1, np.pi, f32), hinge_axes=np.zeros((n - 1, 3), f32))
    if min(ra.distance_sq, rb.distance_sq) > 1e-10:  # float32 may land exactly on the target a pass earlier
        assert ra.iterations == rb.iterations
    np.testing.assert_allclose(a, b, atol=1e-4 * lengths.sum())


@pytest.mark.parametrize("scale", [0.9991, 1.0, 1.0009])
def test_hinge_axis_accepted_off_unit_still_keeps_bones_in_its_plane(scale):
    # the wrappers accept hinge rows within 1e-3 of unit length; the bone must still end up
    # perpendicular to the axis itself, not off the plane by the axis' length error
    n = 5
    lengths = np.ones(n - 1, f32)
    pos = np.zeros((n, 3), f32)
    pos[:, 1] = np.arange(n)
    h = np.array([0.3, 0.2, 1.0])
    h /= np.linalg.norm(h)
    hinge = np.tile((h * scale).astype(f32), (n - 1, 1))
    target = np.array([1.5, 1.5, -0.2], f32)
    p = pos.copy()
    F.fabrik3d_solve_primitive(p.reshape(-1), lengths, np.zeros(3, f32), target, 50, 1e-9, hinge_axes=hinge)
    bones = np.diff(p.astype(float), axis=0)
    assert np.abs(bones @ h / np.linalg.norm(bones, axis=1)).max() < 1e-5
    want, _, _ = fabrik_reference(pos.tolist(), lengths.tolist(), [0, 0, 0], target.tolist(), 50, 1e-9,
                                  hinge_axes=hinge.tolist())
    np.testing.assert_allclose(p, np.array(want), atol=1e-4)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.integers(2, 9), st.floats(0.1, 0.95))
def test_njit_agrees_with_reference_with_hinges_and_cones(seed, n, tfrac):
    rng = np.random.default_rng(seed)
    pos, lengths = random_chain(rng, n)
    origin = pos[0].copy()
    d = rng.normal(size=3)
    target = (origin + d / np.linalg.norm(d) * tfrac * lengths.sum()).astype(f32)
    h = rng.normal(size=(n - 1, 3))
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    h[rng.random(n - 1) < 0.3] = 0
    hinge = h.astype(f32)
    cones = rng.uniform(0.5, 3.2, n - 1).astype(f32)
    want, it_ref, _ = fabrik_reference(pos.tolist(), lengths.tolist(), origin.tolist(), target.tolist(), 3, 0.0,
                                       cone_limits=cones.tolist(), hinge_axes=hinge.tolist())
    got = pos.copy()
    res = F.fabrik3d_solve_primitive(got.reshape(-1), lengths, origin, target, 3, 0.0,
                                     cone_limits=cones, hinge_axes=hinge)
    if res.distance_sq > 1e-10:  # float32 can land exactly on the target a pass earlier
        assert res.iterations == it_ref
    np.testing.assert_allclose(got, np.array(want), atol=2e-4 * lengths.sum())
    bones = np.diff(got.astype(float), axis=0)
    hn = np.linalg.norm(hinge, axis=1) > 0
    assert np.abs(np.sum(bones * hinge, axis=1)[hn] / lengths[hn].clip(1e-6)).max(initial=0) < 1e-5


def test_primitive_says_how_to_pass_an_n_by_3_array():
    args = good_args()
    p0 = args["positions"].reshape(4, 3).copy()
    args["positions"] = p0.copy()
    with pytest.raises(ValueError) as e:
        F.fabrik3d_solve_primitive(**args)
    assert "positions" in str(e.value) and "reshape(-1)" in str(e.value)
    assert np.array_equal(args["positions"], p0)


def test_extreme_scalar_arguments_get_clear_errors():
    args = good_args()
    with pytest.raises(ValueError, match="max_iterations"):
        F.fabrik3d_solve_primitive(**args, max_iterations=2**64)
    with pytest.raises(ValueError, match="max_iterations"):
        F.fabrik3d_solve_primitive(**args, max_iterations=np.int64(2**40))
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # no overflow warning from the float32 cast
        res = F.fabrik3d_solve_primitive(**args, distance_tolerance=1e300)
    assert res.iterations == 0        # root pinned, bones kept, tip "within" it: already solved


# ------------------------------------------------------------------ review
def _straight_chains(m, n):
    P = np.zeros((m, n, 3), np.float32)
    P[:, :, 1] = np.arange(n) * 0.1
    L = np.full(n - 1, 0.1, np.float32)
    O = np.zeros((m, 3), np.float32)
    T = np.tile(np.array([[1.0, 2.0, 0.5]], np.float32), (m, 1))
    return P, L, O, T


def test_parallel_batch_accepts_chains_longer_than_100_joints():
    """numba unpacks no tuple of more than 100 elements in a parallel region, and the
    lock-step kernels take the chain length from one: parallel=True failed to compile for
    chains of 101 joints or more (found by a review); now bit-identical to serial."""
    P, L, O, T = _straight_chains(4, 101)
    Ps, Pp = P.copy(), P.copy()
    rs = F.fabrik_solve_batch(Ps, L, O, T)
    rp = F.fabrik_solve_batch(Pp, L, O, T, parallel=True)
    assert np.array_equal(Ps, Pp) and np.array_equal(rs.iterations, rp.iterations)


def test_ragged_parallel_with_64_chains_of_101_joints():
    """The ragged lock-step group (>= RAGGED_LOCKSTEP_MIN chains of one length) had the same
    limit."""
    m, n = 64, 101
    P, L, O, T = _straight_chains(m, n)
    pos = P.reshape(m * n, 3).copy()
    lens = np.tile(L, m)
    off = (np.arange(m + 1) * n).astype(np.int64)
    ps, pp = pos.copy(), pos.copy()
    F.fabrik_solve_ragged(ps, lens, off, O, T)
    F.fabrik_solve_ragged(pp, lens, off, O, T, parallel=True)
    assert np.array_equal(ps, pp)


def test_warmup_for_long_chain_length():
    F.warmup(chain_lengths=[101])                 # compiled serial and parallel: no error


def test_tolerance_rounded_up_to_float32_skips_a_chain_outside_tolerance():
    # documented: early exit / "already solved" only when squared tip error <= tolerance.
    # _check_common rounds the float64 tolerance to the *nearest* float32 (here 0.25 > tol),
    # which defeats the kernels' round_down_np.float32; the chain (d2 = 0.25 > tol) is returned
    # untouched with 0 passes, while the reference iterates.
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], np.float32)
    L = np.ones(2, np.float32)
    t = np.array([1.0, 0.5, 0.0], np.float32)
    tol = 0.25 - 1e-9
    _, ref_it, _ = fabrik_reference(p, L, np.zeros(3), t, 4, tol)
    q = p.copy()
    r = F.fabrik3d_solve_primitive(q.reshape(-1), L, np.zeros(3, np.float32), t, 4, tol)
    assert ref_it >= 1
    assert r.iterations >= 1 or r.distance_sq <= tol, r


def test_tiny_hinge_rows_are_refused_and_a_solved_chain_keeps_its_rotations():
    """Found by a review: a hinge row of length ~1e-23 passed the check as "zero" (its float32
    norm rounds to 0) and the kernel used it as a hinge of that length (bones shrank to 40%);
    a chain solved on entry (0 passes) still had its rotations renormalised."""
    P = np.array([[0, 2, 0], [0, 0, 0], [0, 2, 0], [0, 2, 0]], f32)
    H = np.zeros((3, 3), f32)
    H[:, 0] = 1e-23
    with pytest.raises(ValueError, match="hinge_axes: each row must be a unit axis"):
        F.fabrik3d_solve_primitive(P.reshape(-1), np.full(3, 0.5, f32), np.zeros(3, f32),
                                   np.zeros(3, f32), 1, hinge_axes=H)
    pos = np.zeros((3, 3), f32)
    pos[:, 1] = np.arange(3)
    rot = np.array([[0, 0, 0, 2], [0.6, 0, 0, 0.8], [0, 0, 0, 1]], f32)
    r0 = rot.copy()
    res = F.fabrik_solve(pos, rot, np.ones(2, f32), pos[0].copy(), pos[-1].copy())
    assert res.iterations == 0 and np.array_equal(rot, r0)
    P3, R3 = pos[None].copy(), rot[None].copy()
    F.fabrik_solve_batch(P3, np.ones(2, f32), pos[:1].copy(), pos[-1:].copy(), rotations=R3)
    assert np.array_equal(R3[0], r0)
    with pytest.raises(TypeError, match="chain_lengths: expected an iterable of ints"):
        F.warmup(chain_lengths=8)


def _on_line_chains(n, rng):
    """Chains lying on the line through their origin and target (found by a review: no pass
    bends them off it, so a reachable target stayed missed by its distance from the nearest
    on-line pose): straight poses aimed through the target, in front of the tip, between
    the joints, behind the root, along an axis and a float32-rounded diagonal, every joint
    on the origin, every joint on the target.  Returns positions, lengths, origins, targets."""
    lengths = rng.uniform(0.5, 1.5, n - 1).astype(f32)
    reach = float(lengths.sum())
    P, O, T = [], [], []
    for axis in ([0.0, 1.0, 0.0], [1.0, 2.0, -3.0]):
        u = np.array(axis) / np.linalg.norm(axis)
        o = np.array([0.3, -2.0, 5.0])
        straight = o + np.concatenate([[0.0], np.cumsum(lengths)])[:, None] * u
        for frac in (0.4, 0.75, 0.9, -0.3):
            P.append(straight), O.append(o), T.append(o + frac * reach * u)
        P.append(np.tile(o, (n, 1))), O.append(o), T.append(o + 0.6 * reach * u)
        P.append(np.tile(o + 0.6 * reach * u, (n, 1))), O.append(o), T.append(o + 0.6 * reach * u)
    return np.array(P, f32), lengths, np.array(O, f32), np.array(T, f32)


@pytest.mark.parametrize("slack, start, passes", [(0.0, 0.01, 4), (1e-4, 0.01, 4), (1e-5, 0.01, 4),
                                                  (1e-3, 0.0, 60)])
def test_straight_chain_with_its_target_near_full_reach_is_bent_as_little(slack, start, passes):
    """A straight chain on its target line with the target at or just inside full reach
    (last frame's straightened pose, the target moved in along the line): the bow is as
    deep as the reach needs, so it converges as a bent chain there does (slowly so near
    full reach: FABRIK's own pace; with the root a little off the origin, in one pass) (a fixed 0.1
    bow left it 8.8e-5 squared off after 4 passes, where one pass had reached it before,
    and 7.8e-6 after 100 with the target 1e-3 inside; found by a review)."""
    L = np.ones(3, f32)
    o = np.zeros(3, f32)
    P = np.array([[0, start + j, 0] for j in range(4)], f32)
    t = np.array([0, 3.0 - slack, 0], f32)
    p = P.copy()
    res = F.fabrik3d_solve_primitive(p.reshape(-1), L, o, t, passes)  # tolerance 1e-7
    assert res.distance_sq <= 1e-7, res
    ref, it, e = fabrik_reference(P.tolist(), L.tolist(), o.tolist(), t.tolist(), passes)
    assert e <= 1e-7 and it == res.iterations, (it, e, res)


@pytest.mark.parametrize("n", [3, 8, 70])
def test_chain_on_its_target_line_is_bent_and_reaches(n):
    rng = np.random.default_rng(n)
    P, L, O, T = _on_line_chains(n, rng)
    m = len(P)
    for k in range(m):
        p = P[k].copy()
        res = F.fabrik3d_solve_primitive(p.reshape(-1), L, O[k], T[k], 300)
        assert res.distance_sq <= 1e-7, (k, res)                 # reached (tolerance 1e-7)
        assert np.array_equal(p[0], O[k])
        np.testing.assert_allclose(bone_lengths(p), L, rtol=1e-5, atol=1e-6)
        ref, it, e = fabrik_reference(P[k].tolist(), L.tolist(), O[k].tolist(), T[k].tolist(), 300)
        assert e <= 1e-7 and abs(it - res.iterations) <= 2, (k, it, res)
        np.testing.assert_allclose(p, ref, atol=2e-3 * float(L.sum()))
    if n > 8:
        return
    # in a batch, among ordinary chains: the same bits as one by one, and parallel as serial
    Q, L2, O2, T2 = make_batch(rng, 300 - m, n, per_chain_lengths=True)
    PB, LB = np.concatenate([P, Q]), np.concatenate([np.tile(L, (m, 1)), L2])
    OB, TB = np.concatenate([O, O2]), np.concatenate([T, T2])
    R0 = np.tile(random_rotations(rng, n), (len(PB), 1, 1))
    Pb, Rb = PB.copy(), R0.copy()
    res = F.fabrik_solve_batch(Pb, LB, OB, TB, 300, rotations=Rb)
    Pp, Rp = PB.copy(), R0.copy()
    F.fabrik_solve_batch(Pp, LB, OB, TB, 300, rotations=Rp, parallel=True)
    assert np.array_equal(Pb, Pp) and np.array_equal(Rb, Rp)
    assert (res.distance_sq[:m] <= 1e-7).all()
    for k in range(len(PB)):
        p, r = PB[k].copy(), R0[k].copy()
        one = F.fabrik_solve(p, r, LB[k], OB[k], TB[k], 300)
        assert np.array_equal(p, Pb[k]) and np.array_equal(r, Rb[k]), k
        assert one.iterations == res.iterations[k]
