"""Two-bone IK: forward-kinematics reach, invariance, pole, weight, batch/single/reference/parallel
agreement, degenerate input and input validation.  Forward kinematics uses scipy's Rotation
(an independent quaternion implementation)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation as R

import meep_ik.two_bone as tb
from meep_ik.reference import two_bone as ref
from meep_ik.two_bone import (DEGENERATE_PLANE, MISSED, NON_UNIT_QUATERNION, OK, PARTIAL_WEIGHT,
                              SOFTENED, TARGET_AT_ROOT, UNREACHABLE, ZERO_LENGTH_BONE,
                              status_names, two_bone_ik_batch, two_joint_ik)

F32 = np.float32


# ---------------------------------------------------------------- limb construction and FK
def make_limb(parent, a_lr, b_lr, a, ob, oc, dtype=np.float64):
    """World positions and rotations of a limb from its parent world rotation, the local
    rotations of bones A and B, the root position and the bone offsets in A's / B's frame."""
    a_gr = parent * a_lr
    b = a + a_gr.apply(ob)
    b_gr = a_gr * b_lr
    c = b + b_gr.apply(oc)
    arr = lambda x: np.ascontiguousarray(x, dtype)  # noqa: E731
    return dict(a=arr(a), b=arr(b), c=arr(c), a_gr=arr(a_gr.as_quat()), b_gr=arr(b_gr.as_quat()),
                a_lr=arr(a_lr.as_quat()), b_lr=arr(b_lr.as_quat()))


def fk(limb, a_lr_new, b_lr_new):
    """Forward kinematics after the solve, in float64: returns (b', c', a_gr', b_gr')."""
    a, b, c = (np.asarray(limb[k], float) for k in "abc")
    a_gr, b_gr = R.from_quat(np.asarray(limb["a_gr"], float)), R.from_quat(np.asarray(limb["b_gr"], float))
    parent = a_gr * R.from_quat(np.asarray(limb["a_lr"], float)).inv()
    ob, oc = a_gr.inv().apply(b - a), b_gr.inv().apply(c - b)
    a_gr2 = parent * R.from_quat(np.asarray(a_lr_new, float))
    b2 = a + a_gr2.apply(ob)
    b_gr2 = a_gr2 * R.from_quat(np.asarray(b_lr_new, float))
    return b2, b2 + b_gr2.apply(oc), a_gr2, b_gr2


def lengths(limb):
    a, b, c = (np.asarray(limb[k], float) for k in "abc")
    return np.linalg.norm(b - a), np.linalg.norm(c - b)


def solve(limb, t, eps=0.01, **kw):
    a_lr, b_lr = limb["a_lr"].copy(), limb["b_lr"].copy()
    status = two_joint_ik(limb["a"], limb["b"], limb["c"], t, eps, limb["a_gr"], limb["b_gr"],
                          a_lr, b_lr, return_status=True, **kw)
    return a_lr, b_lr, status


def random_limb(seed, dtype=np.float64):
    rng = np.random.default_rng(seed)
    rots = R.random(3, random_state=seed)
    # bone vectors of length 0.3-2.0 in random directions (an unnormalised normal sample could
    # give a bone shorter than eps, for which no target is reachable)
    ob, oc = rng.normal(size=(2, 3))
    ob = ob / np.linalg.norm(ob) * rng.uniform(0.3, 2.0)
    oc = oc / np.linalg.norm(oc) * rng.uniform(0.3, 2.0)
    return make_limb(rots[0], rots[1], rots[2], rng.normal(size=3) * 3, ob, oc, dtype)


def reachable_target(limb, direction, frac, eps):
    """A target at a fraction of the reachable interval [|lab-lbc|+eps, lab+lbc-eps]."""
    lab, lbc = lengths(limb)
    lo, hi = abs(lab - lbc) + eps, lab + lbc - eps
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    return np.asarray(limb["a"], float) + u * (lo + frac * (hi - lo))


def as_batch(limbs, targets):
    stack = lambda k: np.ascontiguousarray(np.stack([l[k] for l in limbs]), F32)  # noqa: E731
    d = {k: stack(k) for k in ("a", "b", "c", "a_gr", "b_gr", "a_lr", "b_lr")}
    d["t"] = np.ascontiguousarray(np.stack(targets), F32)
    return d


unit3 = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.dot(v, v) > 1e-2)


# ---------------------------------------------------------------- reach
@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**31 - 1), unit3, st.floats(0.001, 0.999))
def test_fk_reaches_random_3d_targets_float64(seed, direction, frac):
    limb = random_limb(seed)
    t = reachable_target(limb, direction, frac, 0.01)
    a_lr, b_lr, status = solve(limb, t)
    assert status & MISSED == 0, status_names(status)
    b2, c2, _, _ = fk(limb, a_lr, b_lr)
    lab, lbc = lengths(limb)
    assert np.linalg.norm(c2 - t) <= 1e-5 * (lab + lbc)
    assert abs(np.linalg.norm(a_lr) - 1) < 1e-12 and abs(np.linalg.norm(b_lr) - 1) < 1e-12


def test_fk_reaches_targets_off_the_limb_plane_float32_batch():
    rng = np.random.default_rng(7)
    limbs = [random_limb(1000 + i, F32) for i in range(3000)]
    targets = [reachable_target(l, rng.normal(size=3), rng.uniform(0.02, 0.98), 0.01) for l in limbs]
    bt = as_batch(limbs, targets)
    status = two_bone_ik_batch(bt["a"], bt["b"], bt["c"], bt["t"], 0.01, bt["a_gr"], bt["b_gr"],
                               bt["a_lr"], bt["b_lr"])
    assert (status & MISSED == 0).all()
    off_plane = []
    for i, l in enumerate(limbs):
        _, c2, _, _ = fk(l, bt["a_lr"][i], bt["b_lr"][i])
        lab, lbc = lengths(l)
        assert np.linalg.norm(c2 - bt["t"][i]) <= 1e-4 * (lab + lbc), i
        a, b, c = (np.asarray(l[k], float) for k in "abc")
        n = np.cross(b - a, c - b)
        off_plane.append(abs(np.dot(n / np.linalg.norm(n), bt["t"][i] - a)) / (lab + lbc))
    # the targets really are spread out of the current limb plane (the case Meep misses)
    assert np.median(off_plane) > 0.1


def test_in_plane_target_gives_plain_in_plane_rotation():
    # limb in the XY plane, target in the XY plane: both world deltas rotate about Z only
    limb = make_limb(R.identity(), R.from_euler("z", 20, degrees=True), R.from_euler("z", -70, degrees=True),
                     np.zeros(3), np.array([0.0, -1.0, 0.0]), np.array([0.0, -1.2, 0.0]))
    t = np.array([0.9, -1.1, 0.0])
    a_lr, b_lr, status = solve(limb, t)
    assert status == OK
    _, c2, a_gr2, b_gr2 = fk(limb, a_lr, b_lr)
    np.testing.assert_allclose(c2, t, atol=1e-9)
    for new, old in ((a_gr2, limb["a_gr"]), (b_gr2, limb["b_gr"])):
        rv = (new * R.from_quat(old).inv()).as_rotvec()
        assert abs(rv[0]) < 1e-9 and abs(rv[1]) < 1e-9 and abs(rv[2]) > 1e-3
    # the knee stays on the side it bent to (the in-plane solution, not its mirror image)
    b2, a, b, c = fk(limb, a_lr, b_lr)[0], limb["a"], limb["b"], limb["c"]
    assert np.cross(b - a, c - a)[2] * np.cross(b2 - a, t - a)[2] > 0


def test_unreachable_target_extends_limb_toward_it():
    limb = random_limb(3)
    lab, lbc = lengths(limb)
    u = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    t = limb["a"] + u * (lab + lbc) * 1.5
    a_lr, b_lr, status = solve(limb, t, eps=0.01)
    assert status & UNREACHABLE and not status & (MISSED & ~UNREACHABLE)
    b2, c2, _, _ = fk(limb, a_lr, b_lr)
    np.testing.assert_allclose(c2, limb["a"] + u * (lab + lbc - 0.01), atol=1e-9)
    assert not two_joint_ik(limb["a"], limb["b"], limb["c"], t, 0.01, limb["a_gr"], limb["b_gr"],
                            limb["a_lr"].copy(), limb["b_lr"].copy())


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("times", [1.01, 2.5])
def test_eps_beyond_the_shorter_bone_gives_a_distance_the_bones_span(seed, times):
    """An eps above the shorter bone empties [||ab|-|bc|| + eps, |ab|+|bc| - eps]: the target
    distance is then |ab|+|bc| - eps, but never below the folded ||ab|-|bc||, with
    unit rotations (beyond twice the shorter bone it used to be a distance no triangle has:
    frames that were not orthonormal, NaN for eps 1e20 on bones of 5e18 and 1; found by a
    review).  Single, batch and reference agree."""
    limb = random_limb(seed)
    lab, lbc = lengths(limb)
    u = np.array([0.2, -0.9, 0.4]) / np.linalg.norm([0.2, -0.9, 0.4])
    t = limb["a"] + u * 0.5 * (lab + lbc)
    eps = times * min(lab, lbc)
    a_lr, b_lr, status = solve(limb, t, eps=eps)
    assert status & UNREACHABLE
    for q in (a_lr, b_lr):
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    _, c2, _, _ = fk(limb, a_lr, b_lr)
    want = max(lab + lbc - eps, abs(lab - lbc))
    np.testing.assert_allclose(c2, limb["a"] + u * want, atol=1e-6 * (lab + lbc))
    ra, rb, _ = ref.solve_limb(*(limb[k].tolist() for k in "abc"), t.tolist(), eps,
                               *(limb[k].tolist() for k in ("a_gr", "b_gr", "a_lr", "b_lr")))
    _, c3, _, _ = fk(limb, ra, rb)
    np.testing.assert_allclose(c3, c2, atol=1e-6 * (lab + lbc))
    f = np.float32
    one = lambda x: np.asarray(x, f)[None].copy()  # noqa: E731
    AL, BL = one(limb["a_lr"]), one(limb["b_lr"])
    two_bone_ik_batch(one(limb["a"]), one(limb["b"]), one(limb["c"]), one(t), eps,
                      one(limb["a_gr"]), one(limb["b_gr"]), AL, BL)
    _, c4, _, _ = fk(limb, AL[0], BL[0])
    np.testing.assert_allclose(c4, c2, atol=1e-4 * (lab + lbc))
    # the review's extreme case: finite, unit
    q = np.array([0, 0, 0, 1], f)
    AL, BL = q[None].copy(), q[None].copy()
    two_bone_ik_batch(np.array([[0, 0, -4.989747594080027e18]], f), np.array([[0, 0, 1]], f),
                      np.zeros((1, 3), f), np.zeros((1, 3), f), 1e20, q[None], q[None], AL, BL)
    assert np.isfinite(AL).all() and np.isfinite(BL).all()
    np.testing.assert_allclose(np.linalg.norm(np.concatenate([AL, BL]), axis=1), 1.0, atol=1e-6)


def test_soften_eases_without_pop():
    limb = random_limb(11)
    lab, lbc = lengths(limb)
    u = np.array([1.0, 0.2, -0.4]) / np.linalg.norm([1.0, 0.2, -0.4])
    reach = []
    for f in np.linspace(0.5, 1.3, 161):
        t = limb["a"] + u * (lab + lbc) * f
        a_lr, b_lr, status = solve(limb, t, eps=0.0, soften=0.2)
        _, c2, _, _ = fk(limb, a_lr, b_lr)
        reach.append(np.linalg.norm(c2 - limb["a"]) / (lab + lbc))
        if f < 0.8 - 1e-9:
            assert not status & SOFTENED and np.linalg.norm(c2 - t) < 1e-9
        if f > 0.8 + 1e-9:
            assert status & SOFTENED
    reach = np.array(reach)
    assert (np.diff(reach) > 0).all()                    # monotonic, never snaps back
    assert np.abs(np.diff(reach)).max() < 0.006          # step 0.005 of the limb: no pop
    assert reach.max() < 1.0


# ---------------------------------------------------------------- invariance
@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), unit3, st.floats(0.001, 0.999), st.floats(0.2, 5.0),
       st.booleans())
def test_invariant_under_translated_rotated_scaled_parent(seed, direction, frac, scale, with_pole):
    rng = np.random.default_rng(seed)
    rots = R.random(4, random_state=seed)
    a0 = rng.normal(size=3)
    ob, oc = rng.normal(size=3), rng.normal(size=3)
    limb = make_limb(rots[0], rots[1], rots[2], a0, ob, oc)
    t = reachable_target(limb, direction, frac, 0.01)
    pole = limb["a"] + rng.normal(size=3) * 2 if with_pole else None
    a1, b1, s1 = solve(limb, t, pole=pole)
    # the same limb under an extra parent: rotated by g, scaled by `scale`, translated by shift
    g, shift = rots[3], rng.normal(size=3) * 10
    xf = lambda p: g.apply(np.asarray(p) * scale) + shift  # noqa: E731
    moved = make_limb(g * rots[0], rots[1], rots[2], xf(a0), ob * scale, oc * scale)
    np.testing.assert_allclose(moved["b"], xf(limb["b"]), atol=1e-9)
    a2, b2, s2 = solve(moved, xf(t), eps=0.01 * scale, pole=None if pole is None else xf(pole))
    assert s1 == s2
    for q1, q2 in ((a1, a2), (b1, b2)):
        assert min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max()) < 1e-7


# ---------------------------------------------------------------- pole
@pytest.mark.parametrize("axis", [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)])
def test_pole_bends_knee_toward_pole(axis):
    axis = np.array(axis, float)
    for seed in range(20):
        limb = random_limb(200 + seed)
        a = limb["a"]
        direction = np.array([0.5, -0.7, 0.3]) + 0.2 * np.random.default_rng(seed).normal(size=3)
        t = reachable_target(limb, direction, 0.5, 0.01)
        pole = a + 10.0 * axis
        a_lr, b_lr, status = solve(limb, t, pole=pole)
        assert status & MISSED == 0
        b2, c2, _, _ = fk(limb, a_lr, b_lr)
        u = (t - a) / np.linalg.norm(t - a)
        knee = (b2 - a) - np.dot(b2 - a, u) * u
        hint = (pole - a) - np.dot(pole - a, u) * u
        knee, hint = knee / np.linalg.norm(knee), hint / np.linalg.norm(hint)
        assert np.dot(knee, hint) > 1 - 1e-9                 # in the pole's half plane
        np.testing.assert_allclose(c2, t, atol=1e-9)


def test_straight_limb_bends_toward_bone_b_local_minus_z():
    # straight limb along -Y, b_gr identity: the hint is world -Z
    limb = make_limb(R.identity(), R.identity(), R.identity(), np.zeros(3),
                     np.array([0.0, -1.0, 0.0]), np.array([0.0, -1.0, 0.0]))
    t = np.array([0.0, -1.5, 0.0])
    a_lr, b_lr, status = solve(limb, t)
    assert status == OK
    b2, c2, _, _ = fk(limb, a_lr, b_lr)
    np.testing.assert_allclose(c2, t, atol=1e-9)
    assert b2[2] < -0.5 and abs(b2[0]) < 1e-9


@pytest.mark.parametrize("seed", range(8))
def test_straight_limb_bends_toward_rotated_bone_b_local_minus_z(seed):
    # a_gr, b_gr and the limb direction all random: the hint is B's -Z, not A's, not world -Z
    rots = R.random(3, random_state=300 + seed)
    limb = make_limb(rots[0], rots[1], rots[2], np.zeros(3), np.array([0.0, -1.0, 0.0]),
                     rots[2].inv().apply([0.0, -1.3, 0.0]))
    a, b, c = limb["a"], limb["b"], limb["c"]
    e = (b - a) / np.linalg.norm(b - a)
    assert np.linalg.norm(np.cross(e, c - b)) < 1e-9            # straight
    t = a + e * 1.6                                              # on the limb line, folds it
    a_lr, b_lr, status = solve(limb, t)
    assert status == OK
    b2, c2, _, _ = fk(limb, a_lr, b_lr)
    np.testing.assert_allclose(c2, t, atol=1e-9)
    hint = R.from_quat(limb["b_gr"]).apply([0.0, 0.0, -1.0])
    hint = hint - np.dot(hint, e) * e
    knee = (b2 - a) - np.dot(b2 - a, e) * e
    assert np.dot(knee / np.linalg.norm(knee), hint / np.linalg.norm(hint)) > 1 - 1e-9


# ---------------------------------------------------------------- weight
def test_weight_zero_changes_nothing_weight_one_reaches():
    limb = random_limb(5, F32)
    t = reachable_target(limb, [0.2, 1.0, -0.3], 0.4, 0.01).astype(F32)
    a_lr, b_lr, status = solve(limb, t, weight=0.0)
    assert a_lr.tobytes() == limb["a_lr"].tobytes() and b_lr.tobytes() == limb["b_lr"].tobytes()
    assert status & PARTIAL_WEIGHT
    a_lr, b_lr, status = solve(limb, t, weight=1.0)
    assert status == OK
    _, c2, _, _ = fk(limb, a_lr, b_lr)
    lab, lbc = lengths(limb)
    assert np.linalg.norm(c2 - t) <= 1e-4 * (lab + lbc)
    # in between: unit length, and the rotation moved part of the way
    full = R.from_quat(a_lr.astype(float)) * R.from_quat(limb["a_lr"].astype(float)).inv()
    ah, bh, status = solve(limb, t, weight=0.5)
    assert status & PARTIAL_WEIGHT
    assert abs(np.linalg.norm(ah) - 1) < 1e-6 and abs(np.linalg.norm(bh) - 1) < 1e-6
    half = R.from_quat(ah.astype(float)) * R.from_quat(limb["a_lr"].astype(float)).inv()
    assert 0.3 * full.magnitude() < half.magnitude() < 0.7 * full.magnitude()


# ---------------------------------------------------------------- agreement between paths
def batch_inputs(n, seed, degenerate=True):
    rng = np.random.default_rng(seed)
    a, b, c, t, p = (rng.normal(size=(n, 3)).astype(F32) for _ in range(5))
    q = [R.random(n, random_state=seed + i).as_quat().astype(F32) for i in range(4)]
    if degenerate:
        c[::7] = b[::7] + (b[::7] - a[::7]) * 0.5         # straight limbs
        t[1::11] = a[1::11]                                # target at root
        t[2::13] = a[2::13] - (c[2::13] - a[2::13])        # target behind the root
        b[3::17] = a[3::17]                                # zero-length bone A
        q[0][4::19] *= 3.0                                 # non-unit rotations
        p[5::23] = t[5::23]                                # pole on the target line
    w = rng.uniform(-0.2, 1.2, n).astype(F32)
    return a, b, c, t, p, q, w


@pytest.mark.parametrize("use_pole", [False, True])
@pytest.mark.parametrize("weight", ["scalar", "array"])
@pytest.mark.parametrize("soften", [0.0, 0.3])
def test_batch_equals_loop_of_single_calls_bitwise(use_pole, weight, soften):
    n = 300
    a, b, c, t, p, q, w = batch_inputs(n, 42)
    wts = w if weight == "array" else 0.75
    al, bl = q[2].copy(), q[3].copy()
    reached = np.zeros(n, bool)
    status = two_bone_ik_batch(a, b, c, t, 0.01, q[0], q[1], al, bl, pole=p if use_pole else None,
                               weight=wts, soften=soften, reached=reached)
    for i in range(n):
        sa, sb = q[2][i].copy(), q[3][i].copy()
        wi = float(w[i]) if weight == "array" else 0.75
        wi = min(max(wi, 0.0), 1.0)
        s = two_joint_ik(a[i], b[i], c[i], t[i], 0.01, q[0][i], q[1][i], sa, sb,
                         pole=p[i] if use_pole else None, weight=wi, soften=soften, return_status=True)
        assert sa.tobytes() == al[i].tobytes() and sb.tobytes() == bl[i].tobytes(), i
        assert s == status[i] and reached[i] == (s & MISSED == 0)


def test_parallel_equals_serial_bitwise():
    n = 5000
    a, b, c, t, p, q, w = batch_inputs(n, 9)
    outs = []
    for par in (False, True):
        al, bl = q[2].copy(), q[3].copy()
        s = two_bone_ik_batch(a, b, c, t, 0.01, q[0], q[1], al, bl, pole=p, weight=w, soften=0.1,
                              parallel=par)
        outs.append((al, bl, s))
    for x, y in zip(outs[0], outs[1]):
        assert x.tobytes() == y.tobytes()


def test_njit_equals_reference():
    rng = np.random.default_rng(3)
    checked = set()
    for k in range(400):
        a, b, c, t, p = (rng.normal(size=3) for _ in range(5))
        q = [R.random(random_state=10 * k + j).as_quat() for j in range(4)]
        if k % 4 == 0:
            c = b + (b - a) * 0.7
        if k % 5 == 0:
            t = a - (c - a) * 0.5
        if k % 9 == 0:
            t = a.copy()
        if k % 13 == 0:
            q[1] = q[1] * 2.5
        pole = p if k % 2 else None
        w = (1.0, 0.6, 0.0)[k % 3]
        soft = 0.25 if k % 4 == 1 else 0.0
        al, bl = q[2].copy(), q[3].copy()
        s = two_joint_ik(a, b, c, t, 0.01, q[0], q[1], al, bl, pole=pole, weight=w, soften=soft,
                         return_status=True)
        ra, rb, rs = ref.solve_limb(a, b, c, t, 0.01, q[0], q[1], q[2], q[3], pole, w, soft)
        assert s == rs
        np.testing.assert_allclose(al, ra, atol=1e-10)
        np.testing.assert_allclose(bl, rb, atol=1e-10)
        checked.add(s)
    assert len(checked) > 5                 # many status combinations were compared


def test_reference_in_place_api():
    limb = random_limb(8)
    t = reachable_target(limb, [1, 0, 0], 0.5, 0.01)
    al, bl = list(limb["a_lr"]), list(limb["b_lr"])
    assert ref.two_joint_ik(limb["a"], limb["b"], limb["c"], t, 0.01, limb["a_gr"], limb["b_gr"], al, bl)
    a_lr, b_lr, _ = solve(limb, t)
    np.testing.assert_allclose(al, a_lr, atol=1e-12)
    rows = [list(x) for x in (limb["a_lr"], limb["b_lr"])]
    st_ = ref.two_bone_ik_batch([limb["a"]], [limb["b"]], [limb["c"]], [t], 0.01, [limb["a_gr"]],
                                [limb["b_gr"]], [rows[0]], [rows[1]])
    assert st_ == [OK]
    np.testing.assert_allclose(rows[1], b_lr, atol=1e-12)


# ---------------------------------------------------------------- degenerate input
def _degenerate_limbs():
    base = make_limb(R.identity(), R.identity(), R.from_euler("x", 40, degrees=True), np.zeros(3),
                     np.array([0.0, -1.0, 0.0]), np.array([0.0, -1.0, 0.0]))
    out = []
    out.append(("target at root", base, base["a"].copy(), None, TARGET_AT_ROOT))
    za = dict(base, b=base["a"].copy())
    out.append(("zero-length bone A", za, np.array([0.5, -1.0, 0.0]), None, ZERO_LENGTH_BONE))
    zb = dict(base, c=base["b"].copy())
    out.append(("zero-length bone B", zb, np.array([0.5, -1.0, 0.0]), None, ZERO_LENGTH_BONE))
    # straight limb along -Y whose B local -Z hint also points along the limb
    par = make_limb(R.identity(), R.identity(), R.from_euler("x", 90, degrees=True), np.zeros(3),
                    np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0]))   # B's -Z is world +Y
    np.testing.assert_allclose(par["c"], [0.0, -2.0, 0.0], atol=1e-12)
    out.append(("straight, hint parallel", par, np.array([0.3, -1.2, 0.2]), None, DEGENERATE_PLANE))
    out.append(("target behind root", base, base["a"] - (base["c"] - base["a"]) * 0.5, None, OK))
    nonunit = dict(base, a_gr=base["a_gr"] * 3.0, b_lr=base["b_lr"] * 0.5)
    out.append(("non-unit quaternions", nonunit, np.array([0.5, -1.0, 0.2]), None, NON_UNIT_QUATERNION))
    zero_q = dict(base, a_gr=np.zeros(4), b_gr=np.zeros(4))
    out.append(("zero quaternions", zero_q, np.array([0.5, -1.0, 0.2]), None, NON_UNIT_QUATERNION))
    t = np.array([0.5, -1.0, 0.2])
    out.append(("pole on target line", base, t, t * 2.0, DEGENERATE_PLANE))
    out.append(("pole at root", base, t, base["a"].copy(), DEGENERATE_PLANE))
    n = np.array([1.0, 0.0, 0.0])            # base limb bends in the YZ plane: normal is +-X
    out.append(("target along plane normal", base, n * 1.2, None, DEGENERATE_PLANE))
    return out


DEGENERATE = _degenerate_limbs()


@pytest.mark.parametrize("dtype", [np.float64, F32])
@pytest.mark.parametrize("case", DEGENERATE, ids=[c[0] for c in DEGENERATE])
def test_degenerate_input_is_finite_with_readable_status(case, dtype):
    name, limb, t, pole, expect = case
    limb = {k: np.ascontiguousarray(v, dtype) for k, v in limb.items()}
    t = np.asarray(t, dtype)
    pole = None if pole is None else np.asarray(pole, dtype)
    a_lr, b_lr, status = solve(limb, t, pole=pole)
    assert np.isfinite(a_lr).all() and np.isfinite(b_lr).all()
    if expect == OK:
        assert status == OK
    else:
        assert status & expect, (name, status_names(status))
    assert all(isinstance(s, str) for s in status_names(status))
    if status & ZERO_LENGTH_BONE:          # nothing to solve: left exactly as it was
        assert a_lr.tobytes() == limb["a_lr"].tobytes() and b_lr.tobytes() == limb["b_lr"].tobytes()
    else:
        assert abs(np.linalg.norm(a_lr) - 1) < 1e-5 and abs(np.linalg.norm(b_lr) - 1) < 1e-5
    if not status & MISSED and not status & NON_UNIT_QUATERNION:
        _, c2, _, _ = fk(limb, a_lr, b_lr)
        lab, lbc = lengths(limb)
        assert np.linalg.norm(c2 - t) <= 1e-4 * (lab + lbc)
    # the batch never raises on the same limb, and agrees
    b = {k: np.ascontiguousarray(np.asarray(v, F32)[None]) for k, v in limb.items()}
    tt = np.ascontiguousarray(np.asarray(t, F32)[None])
    pp = None if pole is None else np.ascontiguousarray(np.asarray(pole, F32)[None])
    s = two_bone_ik_batch(b["a"], b["b"], b["c"], tt, 0.01, b["a_gr"], b["b_gr"], b["a_lr"], b["b_lr"], pole=pp)
    assert np.isfinite(b["a_lr"]).all() and np.isfinite(b["b_lr"]).all()
    assert s[0] & expect if expect != OK else s[0] == OK, status_names(s[0])


@pytest.mark.parametrize("dtype, scale", [(F32, 1e19), (F32, 1e-12), (np.float64, 1e150),
                                          (np.float64, 1e-12)])
@pytest.mark.parametrize("which", ["a_gr", "b_gr", "a_lr", "b_lr"])
def test_far_from_unit_quaternions_are_used_normalised(which, dtype, scale):
    # finite quaternions of any norm whose square is a normal float: never NaN, never a zero
    # output, and the same rotations as for the unit-length input (the squared norms used to
    # overflow / underflow inside the kernel: NaN in float32 from |a_gr| ~ 3e9)
    limb = random_limb(21, dtype)
    t = reachable_target(limb, [0.3, -0.5, 0.8], 0.5, 0.01).astype(dtype)
    a0, b0, s0 = solve(limb, t)
    scaled = dict(limb, **{which: (limb[which] * dtype(scale)).astype(dtype)})
    assert np.isfinite(scaled[which]).all()
    a_lr, b_lr, s = solve(scaled, t)
    assert s == s0 | NON_UNIT_QUATERNION, status_names(s)
    tol = 1e-5 if dtype == F32 else 1e-12
    for q, q0 in ((a_lr, a0), (b_lr, b0)):
        assert np.isfinite(q).all() and abs(np.linalg.norm(q) - 1) < tol
        assert min(np.abs(q - q0).max(), np.abs(q + q0).max()) < tol


def test_target_at_root_with_zero_eps_and_equal_bones_folds_onto_root():
    limb = make_limb(R.identity(), R.identity(), R.from_euler("x", 40, degrees=True), np.zeros(3),
                     np.array([0.0, -1.0, 0.0]), np.array([0.0, -1.0, 0.0]))
    a_lr, b_lr, status = solve(limb, limb["a"].copy(), eps=0.0)
    assert status & TARGET_AT_ROOT and not status & MISSED
    _, c2, _, _ = fk(limb, a_lr, b_lr)
    assert np.linalg.norm(c2 - limb["a"]) < 1e-9


@pytest.mark.parametrize("parallel", [False, True])
def test_batch_non_finite_limb_is_left_unchanged_and_not_reached(parallel):
    # a NaN target (a failed raycast) used to report OK / TARGET_AT_ROOT, reached=True, and
    # write a folded or identity pose; now the limb is kept and flagged, the others unaffected
    n = 40
    a, b, c, t, p, q, w = batch_inputs(n, 13, degenerate=False)
    fields = dict(a=a, b=b, c=c, t=t, pole=p, a_gr=q[0], b_gr=q[1], a_lr=q[2], b_lr=q[3])
    clean = {k: v.copy() for k, v in fields.items()}
    bad_rows = {}
    for i, (k, v) in enumerate(fields.items()):
        for j, bad in enumerate((np.nan, np.inf, -np.inf)):
            row = 3 * i + j
            v[row, row % v.shape[1]] = bad
            bad_rows[row] = k
    big = max(bad_rows) + 1
    t[big] = a[big] + F32(1e20)                 # finite, but its squared distance overflows
    bad_rows[big] = "t (overflow)"

    def run(d):
        al, bl = d["a_lr"].copy(), d["b_lr"].copy()
        reached = np.ones(n, bool)
        s = two_bone_ik_batch(d["a"], d["b"], d["c"], d["t"], 0.01, d["a_gr"], d["b_gr"], al, bl,
                              pole=d["pole"], weight=w, reached=reached, parallel=parallel)
        return al, bl, s, reached

    al, bl, s, reached = run(fields)
    al0, bl0, s0, _ = run(clean)
    for row, k in bad_rows.items():
        assert s[row] == tb.NON_FINITE and not reached[row], (k, status_names(s[row]))
        assert al[row].tobytes() == fields["a_lr"][row].tobytes(), k
        assert bl[row].tobytes() == fields["b_lr"][row].tobytes(), k
    good = np.setdiff1d(np.arange(n), list(bad_rows))
    assert al[good].tobytes() == al0[good].tobytes() and bl[good].tobytes() == bl0[good].tobytes()
    assert (s[good] == s0[good]).all()


def test_single_call_with_overflowing_squares_is_left_unchanged():
    limb = random_limb(4, F32)
    t = (limb["a"] + F32(1e20)).astype(F32)     # finite input; |t - a|^2 overflows float32
    a_lr, b_lr, status = solve(limb, t)
    assert status == tb.NON_FINITE and status & MISSED
    assert a_lr.tobytes() == limb["a_lr"].tobytes() and b_lr.tobytes() == limb["b_lr"].tobytes()


def test_batch_of_degenerate_limbs_never_raises():
    n = 2000
    a, b, c, t, p, q, w = batch_inputs(n, 77)
    a[::5] = 0.0
    b[::5] = 0.0
    c[::5] = 0.0
    q[1][1::6] = 0.0
    al, bl = q[2].copy(), q[3].copy()
    s = two_bone_ik_batch(a, b, c, t, 0.01, q[0], q[1], al, bl, pole=p, weight=w, soften=0.5)
    assert np.isfinite(al).all() and np.isfinite(bl).all()
    assert (s[::5] & ZERO_LENGTH_BONE).all()


# ---------------------------------------------------------------- bad input
def _single_args(dtype=np.float64):
    limb = random_limb(1, dtype)
    return dict(a=limb["a"], b=limb["b"], c=limb["c"], t=(limb["a"] + limb["c"]) / 2, eps=0.01,
                a_gr=limb["a_gr"], b_gr=limb["b_gr"], a_lr=limb["a_lr"].copy(), b_lr=limb["b_lr"].copy())


def _check_rejected(fn, kwargs, exc, match):
    outs = {k: v.copy() for k, v in kwargs.items() if isinstance(v, np.ndarray)}
    with pytest.raises(exc, match=match):
        fn(**kwargs)
    for k, v in outs.items():               # nothing was written before the error
        assert np.array_equal(kwargs[k], v, equal_nan=True), k


def _readonly(x):
    x = x.copy()
    x.flags.writeable = False
    return x


SINGLE_BAD = [
    ("a", lambda v: v.astype(np.int64), TypeError, "a: expected"),
    ("t", lambda v: list(v), TypeError, "t: expected a numpy array"),
    ("t", lambda v: v.astype(F32), TypeError, "t: expected float64"),
    ("b", lambda v: v[:2].copy(), ValueError, r"b: expected shape \(3,\)"),
    ("a_gr", lambda v: np.repeat(v, 2)[::2], ValueError, "a_gr: expected a C-contiguous"),
    ("a_lr", _readonly, ValueError, "a_lr: the solver writes"),
    ("eps", lambda v: -1.0, ValueError, "eps: expected a number >= 0"),
    ("eps", lambda v: float("nan"), ValueError, "eps: expected a finite"),
    ("c", lambda v: np.array([np.nan, 0, 0]), ValueError, "c: contains NaN"),
]


@pytest.mark.parametrize("name, bad, exc, match", SINGLE_BAD, ids=[f"{m}" for _, _, _, m in SINGLE_BAD])
def test_single_bad_input_raises_before_any_write(name, bad, exc, match):
    kw = _single_args()
    kw[name] = bad(kw[name])
    _check_rejected(two_joint_ik, kw, exc, match)


@pytest.mark.parametrize("extra, exc, match", [
    (dict(weight=1.5), ValueError, "weight: expected a number <= 1"),
    (dict(soften=-0.1), ValueError, "soften: expected a number >= 0"),
    (dict(pole=np.zeros(2)), ValueError, "pole: expected shape"),
])
def test_single_bad_options_raise_before_any_write(extra, exc, match):
    kw = _single_args()
    kw.update(extra)
    _check_rejected(two_joint_ik, kw, exc, match)


def test_single_aliasing_outputs_rejected_before_any_write():
    kw = _single_args()
    kw["a_gr"] = kw["a_lr"]
    _check_rejected(two_joint_ik, kw, ValueError, "a_lr: shares memory with a_gr")
    kw = _single_args()
    both = np.concatenate([kw["a_lr"], kw["b_lr"]])
    kw["a_lr"], kw["b_lr"] = both[:4], both[2:6]
    _check_rejected(two_joint_ik, kw, ValueError, "a_lr: shares memory with b_lr")


def _batch_args(n=8):
    a, b, c, t, p, q, w = batch_inputs(n, 5, degenerate=False)
    return dict(a=a, b=b, c=c, t=t, eps=0.01, a_gr=q[0], b_gr=q[1], a_lr=q[2].copy(), b_lr=q[3].copy(),
                pole=p, weight=w, status=np.full(n, 255, np.uint8), reached=np.zeros(n, bool))


BATCH_BAD = [
    ("a", lambda v: v.astype(np.float64), TypeError, "a: expected float32"),
    ("t", lambda v: v[:, :2].copy(), ValueError, r"t: expected shape \(\*, 3\)"),
    ("b_gr", lambda v: v[:4].copy(), ValueError, "b_gr: has 4 rows but a has 8"),
    ("a_lr", lambda v: np.asfortranarray(v), ValueError, "a_lr: expected a C-contiguous"),
    ("b_lr", _readonly, ValueError, "b_lr: the solver writes"),
    ("pole", lambda v: v.astype(np.float64), TypeError, "pole: expected float32"),
    ("weight", lambda v: v.astype(np.float64), TypeError, "weight: expected float32"),
    ("weight", lambda v: 2.0, ValueError, "weight: expected a number <= 1"),
    ("status", lambda v: v.astype(np.int32), TypeError, "status: expected uint8"),
    ("reached", lambda v: v[:3].copy(), ValueError, "reached: has 3 rows"),
    ("eps", lambda v: -0.5, ValueError, "eps: expected a number >= 0"),
    ("soften", lambda v: 1.5, ValueError, "soften: expected a number <= 1"),
    ("parallel", lambda v: "yes", TypeError, "parallel: expected a bool"),
]


@pytest.mark.parametrize("name, bad, exc, match", BATCH_BAD, ids=[m for _, _, _, m in BATCH_BAD])
def test_batch_bad_input_raises_before_any_write(name, bad, exc, match):
    kw = _batch_args()
    kw[name] = bad(kw.get(name))
    _check_rejected(two_bone_ik_batch, kw, exc, match)


@pytest.mark.parametrize("out, other", [("a_lr", "a_gr"), ("b_lr", "b"), ("status", "weight"),
                                        ("a_lr", "b_lr")])
def test_batch_aliasing_rejected_before_any_write(out, other):
    kw = _batch_args()
    if out == "status":                      # a uint8 view of the weight buffer
        kw["status"] = kw["weight"].view(np.uint8)[:8]
    elif out == "b_lr" and other == "b":     # two views of one buffer
        buf = np.zeros(32, F32)
        kw["b_lr"], kw["b"] = buf.reshape(8, 4), buf[:24].reshape(8, 3)
    else:
        kw[out] = kw[other]
    _check_rejected(two_bone_ik_batch, kw, ValueError, f"{out}: shares memory with {other}")


def test_batch_allocates_status_when_none_and_returns_it():
    kw = _batch_args()
    del kw["status"]
    s = two_bone_ik_batch(**kw)
    assert s.dtype == np.uint8 and s.shape == (8,)
    assert (kw["reached"] == (s & MISSED == 0)).all()


def test_status_names_and_warmup():
    assert status_names(OK) == ["OK"]
    assert status_names(UNREACHABLE | TARGET_AT_ROOT) == ["UNREACHABLE", "TARGET_AT_ROOT"]
    assert status_names(MISSED) == ["UNREACHABLE", "SOFTENED", "ZERO_LENGTH_BONE", "PARTIAL_WEIGHT",
                                    "NON_FINITE"]
    assert status_names(np.uint8(5)) == ["UNREACHABLE", "TARGET_AT_ROOT"]
    # values that are no status (found by a review: 256 read as OK, 1.9 and "1" as UNREACHABLE)
    for bad, exc in ((256, ValueError), (-1, ValueError), (1.9, TypeError), ("1", TypeError)):
        with pytest.raises(exc, match="status"):
            status_names(bad)
    tb.warmup()


# ------------------------------------------------------------------ review
_QI = np.array([0, 0, 0, 1], np.float32)


def _fk_effector(a, b, c, a_lr_new, b_lr_new, a_lr_old=_QI, a_gr=_QI, b_gr=_QI):
    a, b, c = (np.asarray(x, float) for x in (a, b, c))
    agr, bgr = R.from_quat(np.asarray(a_gr, float)), R.from_quat(np.asarray(b_gr, float))
    parent = agr * R.from_quat(np.asarray(a_lr_old, float)).inv()
    ob, oc = agr.inv().apply(b - a), bgr.inv().apply(c - b)
    a2 = parent * R.from_quat(np.asarray(a_lr_new, float))
    b2 = a + a2.apply(ob)
    return b2 + (a2 * R.from_quat(np.asarray(b_lr_new, float))).apply(oc)


def test_float32_reach_with_long_upper_and_short_lower_bone():
    """C on T within 1e-4 of the limb length in float32 for a reachable target with bones of
    1000 and 0.5 m: the cosine rule's x and lab^2 - x^2 cancelled (x rounded past lab), the
    knee height was lost and the effector missed by 0.43 m with status OK (found by a
    review); now within 5e-5 m."""
    a = np.zeros(3, np.float32)
    b = np.array([0, -1000, 0], np.float32)
    c = np.array([0, -1000, 0.5], np.float32)
    t = np.array([480.1263427734375, -633.5170288085938, 606.8934326171875], np.float32)
    al, bl = _QI.copy(), _QI.copy()
    st = tb.two_joint_ik(a, b, c, t, 0.0, _QI, _QI, al, bl, return_status=True)
    assert st & tb.MISSED == 0          # claims reached
    miss = np.linalg.norm(_fk_effector(a, b, c, al, bl) - t)
    assert miss <= 1e-4 * 1000.5, miss


@pytest.mark.parametrize("s", [1e-10, 1e-12, 1e-14])
def test_float32_tiny_limb_reaches(s):
    """Bones of 1e-10 .. 1e-14 m in float32 (squared above the 1e-30 taken for zero): the
    rotations were once reset to identity with status OK, then (a first fix) refused as
    NON_FINITE; with the bend plane taken from the unit bones they solve (found by reviews)."""
    a = np.zeros(3, np.float32)
    b = np.array([0, -s, 0], np.float32)
    c = (b + np.array([np.sin(np.pi / 6), -np.cos(np.pi / 6), 0]) * s).astype(np.float32)
    u = np.array([0.3, -0.9, 0.1]) / np.linalg.norm([0.3, -0.9, 0.1])
    t = (u * s).astype(np.float32)
    al, bl = _QI.copy(), _QI.copy()
    st = tb.two_joint_ik(a, b, c, t, 0.0, _QI, _QI, al, bl, return_status=True)
    miss = np.linalg.norm(_fk_effector(a, b, c, al, bl) - t) / (2 * s)
    assert st == tb.OK and miss <= 1e-4, (tb.status_names(st), miss, al, bl)


@pytest.mark.parametrize("s", [1e-6, 1e-8, 1e-10])
def test_float32_small_nearly_straight_limbs_reach_targets_near_the_plane_normal(s):
    """Small limbs bent 1e-5 .. 1e-3 rad (just past "straight"), targets near the bend-plane
    normal: the normal from ab x bc (|n|^2 ~ 1e-34 at 1e-6 m) made |m|^2 a float32
    subnormal, so the frames were not orthonormal: the target missed by 5e-3 of the limb
    with status OK, or NON_FINITE (46 in 8,000 at 1e-6 m, ~half the batch at 1e-8 and 1e-10;
    found by a review).  Every one reached now, batch and single call alike."""
    rng = np.random.default_rng(int(-np.log10(s)))
    n = 400
    e1 = rng.normal(size=(n, 3))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    side = np.cross(e1, rng.normal(size=(n, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    bend = 10 ** rng.uniform(-5, -3, n)
    e2 = e1 * np.cos(bend)[:, None] + side * np.sin(bend)[:, None]
    l1, l2 = rng.uniform(1.0, 1.4, n) * s, rng.uniform(1.0, 1.4, n) * s
    a = rng.normal(size=(n, 3)) * s
    b = a + e1 * l1[:, None]
    c = b + e2 * l2[:, None]
    normal = np.cross(e1, e2)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    u = normal + rng.normal(size=(n, 3)) * 10 ** rng.uniform(-7, -3, (n, 1))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    t = a + u * rng.uniform(np.abs(l1 - l2) + 0.2 * s, l1 + l2 - 0.2 * s)[:, None]
    A, B, C, T = (x.astype(np.float32) for x in (a, b, c, t))
    q = np.tile(_QI, (n, 1))
    al, bl = q.copy(), q.copy()
    st = tb.two_bone_ik_batch(A, B, C, T, 0.0, q, q, al, bl)
    assert not (st & tb.NON_FINITE).any() and not (st & tb.MISSED).any(), np.unique(st)
    for i in range(n):
        miss = np.linalg.norm(_fk_effector(A[i], B[i], C[i], al[i], bl[i]) - T[i]) / (l1[i] + l2[i])
        assert miss <= 1e-4, (i, miss)
    for i in range(0, n, 40):                    # the single call: the same bits
        a1, b1 = _QI.copy(), _QI.copy()
        tb.two_joint_ik(A[i], B[i], C[i], T[i], 0.0, _QI, _QI, a1, b1)
        assert np.array_equal(a1, al[i]) and np.array_equal(b1, bl[i])


@pytest.mark.parametrize("long_first", [True, False])
@pytest.mark.parametrize("ratio", [100.0, 1000.0])
def test_float32_batch_reaches_with_very_unequal_bones(long_first, ratio):
    """The batch, float32, bones of ratio 100:1 and 1000:1 in either order, random reachable
    targets: every effector within 1e-4 of the limb length by forward kinematics."""
    rng = np.random.default_rng(int(ratio) + long_first)
    n = 500
    l1, l2 = (ratio, 1.0) if long_first else (1.0, ratio)
    a = np.zeros((n, 3), np.float32)
    b = np.tile(np.array([0, -l1, 0], np.float32), (n, 1))
    c = (b + np.array([0, 0, l2], np.float32)).astype(np.float32)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    d = rng.uniform(abs(l1 - l2) * 1.0001, (l1 + l2) * 0.9999, n)
    t = (u * d[:, None]).astype(np.float32)
    q = np.tile(_QI, (n, 1))
    al, bl = q.copy(), q.copy()
    status = tb.two_bone_ik_batch(a, b, c, t, 0.0, q, q, al, bl)
    limb = l1 + l2
    for i in range(n):
        miss = np.linalg.norm(_fk_effector(a[i], b[i], c[i], al[i], bl[i]) - t[i])
        assert miss <= 1e-4 * limb, (i, miss, tb.status_names(status[i]))


def test_two_joint_ik_takes_read_only_inputs():
    """A read-only a, b, c, t, a_gr, b_gr or pole failed inside numba's typing (no argument
    named; found by a review): read-only inputs are legitimate (a frozen pose)."""
    for dt in (np.float32, np.float64):
        args = dict(a=np.zeros(3, dt), b=np.array([0, -1, 0.1], dt), c=np.array([0, -2, 0], dt),
                    t=np.array([0.5, -1.5, 0], dt), a_gr=np.array([0, 0, 0, 1], dt),
                    b_gr=np.array([0, 0, 0, 1], dt), pole=np.array([0, -1, 2], dt))
        al0, bl0 = np.array([0, 0, 0, 1], dt), np.array([0, 0, 0, 1], dt)
        want_a, want_b = al0.copy(), bl0.copy()
        k = dict(args)
        tb.two_joint_ik(k.pop("a"), k.pop("b"), k.pop("c"), k.pop("t"), 0.01, k.pop("a_gr"),
                        k.pop("b_gr"), want_a, want_b, pole=k.pop("pole"))
        for v in args.values():
            v.flags.writeable = False
        al, bl = al0.copy(), bl0.copy()
        assert tb.two_joint_ik(args["a"], args["b"], args["c"], args["t"], 0.01, args["a_gr"],
                               args["b_gr"], al, bl, pole=args["pole"])
        assert np.array_equal(al, want_a) and np.array_equal(bl, want_b)
