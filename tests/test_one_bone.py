"""One-bone surface alignment (1BSA) and the terrain contact step."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation as R

from meep_ik.contact import terrain_contacts
from meep_ik.one_bone import align_bones, align_bones_to_terrain, warmup
from meep_ik.reference import one_bone as ref
from meep_ik.terrain import Terrain

F = np.float32
UP = np.array([0.0, 1.0, 0.0], F)


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def angle(a, b):
    """Angle between vectors, accurate near 0 and pi (float64)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("...i,...i->...", a, b))


def world_axis(q, axis, parents=None):
    r = R.from_quat(np.asarray(q, np.float64))
    if parents is not None:
        r = R.from_quat(np.asarray(parents, np.float64)) * r
    return r.apply(np.array(np.broadcast_to(np.asarray(axis, np.float64), (len(q), 3))))


def correction(before, after, parents=None):
    """World-space delta rotation after * before^-1 (as scipy Rotation)."""
    b = R.from_quat(np.asarray(before, np.float64))
    a = R.from_quat(np.asarray(after, np.float64))
    if parents is not None:
        p = R.from_quat(np.asarray(parents, np.float64))
        b, a = p * b, p * a
    return a * b.inv()


def random_case(n, seed, per_bone_axes=True):
    rng = np.random.default_rng(seed)
    q = unit(rng.normal(size=(n, 4))).astype(F)
    ax = unit(rng.normal(size=(n, 3))).astype(F) if per_bone_axes else UP
    nr = (unit(rng.normal(size=(n, 3))) * rng.uniform(0.5, 2.0, (n, 1))).astype(F)
    return rng, q, ax, nr


def bone_at_angle(phi, n=64, seed=0):
    """Rotations whose world axis makes exactly ``phi`` with a random normal."""
    rng = np.random.default_rng(seed)
    normals = unit(rng.normal(size=(n, 3)))
    axes = unit(rng.normal(size=(n, 3)))
    perp = unit(np.cross(normals, rng.normal(size=(n, 3))))
    target = np.cos(phi) * normals + np.sin(phi) * perp        # world axis wanted
    # q: shortest arc from the local axis to target, then a twist about target
    qs = []
    for i in range(n):
        base = _arc(axes[i], target[i])
        twist = R.from_rotvec(target[i] * rng.uniform(-np.pi, np.pi))
        qs.append((twist * base).as_quat())
    q = np.array(qs)
    assert np.allclose(angle(world_axis(q, axes), normals), phi, atol=1e-9)
    return q.astype(F), axes.astype(F), normals.astype(F)


def _arc(u, v):
    c = np.cross(u, v)
    s = np.linalg.norm(c)
    d = float(np.dot(u, v))
    if s < 1e-12:
        if d > 0:
            return R.identity()
        p = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
        return R.from_rotvec(unit(p) * np.pi)
    return R.from_rotvec(c / s * math.atan2(s, d))


# ------------------------------------------------------------------ exactness
@pytest.mark.parametrize("deg", [0.0, 45.0, 90.0, 135.0, 179.0, 179.9, 180.0])
@pytest.mark.parametrize("parallel", [False, True])
def test_exact_at_every_starting_angle(deg, parallel):
    q, ax, nr = bone_at_angle(math.radians(deg), seed=int(deg))
    out = align_bones(q.copy(), ax, nr, parallel=parallel)
    err = angle(world_axis(out, ax), nr)
    assert err.max() <= 1e-4, err.max()
    np.testing.assert_allclose(np.linalg.norm(out.astype(np.float64), axis=1), 1.0, atol=1e-6)
    # the correction is the shortest arc: its angle is the starting angle
    corr = correction(q, out).magnitude()
    np.testing.assert_allclose(corr, math.radians(deg), atol=2e-4)


def test_opposite_axis_uses_the_documented_perpendicular():
    q = np.array([[0, 0, 0, 1]], F)
    out = align_bones(q.copy(), UP, np.array([[0, -1.0, 0]], F))
    # (world axis least aligned with up = x) x up = +z: a half turn about z
    rv = R.from_quat(out.astype(np.float64)).as_rotvec()[0]
    np.testing.assert_allclose(np.abs(rv), [0, 0, np.pi], atol=1e-6)
    r = ref.align_bone(q[0], UP, (0, -1, 0))
    assert np.allclose(np.abs(R.from_quat(r).as_rotvec()), [0, 0, np.pi])


def test_flat_foot_on_flat_ground_stays_bitwise():
    rng = np.random.default_rng(2)
    twist = R.from_rotvec(np.outer(rng.uniform(-3, 3, 50), [0, 1, 0])).as_quat().astype(F)
    out = align_bones(twist.copy(), UP, np.tile(UP, (50, 1)))
    assert angle(world_axis(out, UP), UP).max() < 1e-6
    assert correction(twist, out).magnitude().max() < 1e-6


# ------------------------------------------------------------------ properties
quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.dot(v, v) > 1e-2)
vecs = st.lists(st.floats(-1, 1, allow_nan=False), min_size=3, max_size=3).filter(
    lambda v: np.dot(v, v) > 1e-2)


@settings(max_examples=150, deadline=None)
@given(quats, vecs, vecs, st.floats(0, 1), st.floats(0, 3.5))
def test_shortest_arc_limit_and_blend(q, axis, normal, w, limit):
    q = unit(q)[None].astype(F)
    axis = unit(axis).astype(F)
    normal = np.asarray(normal, F)[None]
    out = align_bones(q.copy(), axis, normal, strength=w, limit=limit)
    a0 = world_axis(q, axis)[0]
    n = unit(normal[0])
    theta = float(angle(a0, n))
    np.testing.assert_allclose(np.linalg.norm(out[0].astype(np.float64)), 1.0, atol=1e-6)
    assert np.dot(out[0].astype(np.float64), q[0]) >= -1e-6          # shortest path
    corr = correction(q, out)
    got = float(corr.magnitude()[0])
    want = w * min(theta, limit)
    assert got <= min(limit, math.pi) + 2e-5                           # never past the limit
    assert abs(got - want) <= 3e-5, (got, want)                        # clamp, then slerp
    if want > 1e-3 and theta < math.pi - 1e-3:
        # no twist about the normal: the correction axis is perpendicular to a and n
        rv = unit(corr.as_rotvec()[0])
        assert abs(np.dot(rv, a0)) < 1e-3 and abs(np.dot(rv, n)) < 1e-3
    if w == 1.0 and theta <= limit:
        assert float(angle(world_axis(out, axis)[0], n)) <= 1e-4
    # the pure-Python reference agrees
    r = np.array(ref.align_bone(q[0], axis, normal[0], w, limit))
    assert min(np.abs(r - out[0]).max(), np.abs(r + out[0]).max()) <= 2e-5


def test_limit_clamps_to_exactly_the_limit():
    q, ax, nr = bone_at_angle(math.radians(120), n=32, seed=3)
    for lim in (0.1, 0.5, 1.0, 2.0):
        out = align_bones(q.copy(), ax, nr, limit=lim)
        np.testing.assert_allclose(correction(q, out).magnitude(), lim, atol=2e-5)
        # the clamped correction still turns the axis straight toward the normal
        np.testing.assert_allclose(angle(world_axis(out, ax), nr), math.radians(120) - lim, atol=1e-4)
    out = align_bones(q.copy(), ax, nr, limit=3.0)
    assert angle(world_axis(out, ax), nr).max() <= 1e-4


def test_strength_times_influence_blend():
    q, ax, nr = bone_at_angle(math.radians(100), n=16, seed=4)
    infl = np.linspace(0, 1, 16).astype(F)
    out = align_bones(q.copy(), ax, nr, strength=0.5, influence=infl)
    np.testing.assert_allclose(correction(q, out).magnitude(), 0.5 * infl * math.radians(100), atol=2e-5)
    assert np.array_equal(out[0], q[0])                   # weight 0: bit-for-bit unchanged
    s = np.full(16, 0.25, F)
    out2 = align_bones(q.copy(), ax, nr, strength=s, influence=infl * 2 / 2)
    np.testing.assert_allclose(correction(q, out2).magnitude(), 0.25 * infl * math.radians(100), atol=2e-5)


def test_parent_frame_aligns_in_world_space():
    rng, q, ax, nr = random_case(500, 5)
    par = unit(rng.normal(size=(500, 4))).astype(F)
    out = align_bones(q.copy(), ax, nr, parent_rotations=par)
    assert angle(world_axis(out, ax, par), nr).max() <= 1e-4
    # the same as aligning the world rotation and converting back
    world = (R.from_quat(par.astype(np.float64)) * R.from_quat(q.astype(np.float64))).as_quat().astype(F)
    wout = align_bones(world.copy(), ax, nr)
    local = (R.from_quat(par.astype(np.float64)).inv() * R.from_quat(wout.astype(np.float64))).as_quat()
    d = np.minimum(np.abs(local - out).max(1), np.abs(local + out).max(1))
    assert d.max() < 5e-6


# ------------------------------------------------------------------ batch / parallel / reference
def _all_variants(n, seed):
    rng, q, ax, nr = random_case(n, seed)
    par = unit(rng.normal(size=(n, 4))).astype(F)
    w = rng.uniform(0, 1, n).astype(F)
    w[::7] = 0.0
    lim = rng.uniform(0, 3.3, n).astype(F)
    nr[::11] = 0.0                                        # zero normals: untouched
    return q, ax, nr, par, w, lim


@pytest.mark.parametrize("use_parents", [False, True])
@pytest.mark.parametrize("shared_axis", [False, True])
def test_parallel_equals_serial_bitwise_and_inplace_equals_out(use_parents, shared_axis):
    q, ax, nr, par, w, lim = _all_variants(10007, 6)
    if shared_axis:
        ax = ax[0].copy()
    p = par if use_parents else None
    a = align_bones(q, ax, nr, w, None, lim, parent_rotations=p, out=np.empty_like(q))
    b = align_bones(q, ax, nr, w, None, lim, parent_rotations=p, out=np.empty_like(q), parallel=True)
    c = align_bones(q.copy(), ax, nr, w, None, lim, parent_rotations=p)
    d = align_bones(q.copy(), ax, nr, w, None, lim, parent_rotations=p, parallel=True)
    for x in (b, c, d):
        assert np.array_equal(a.view(np.uint32), x.view(np.uint32))
    assert np.array_equal(a[w == 0], q[w == 0])
    assert np.array_equal(a[::11], q[::11])


def test_parallel_flag_is_read_as_a_truth_value_on_every_path():
    """``parallel=np.True_`` (or 1) with a shared coordinate axis raised a TypeError that
    named no argument (the flag indexed a tuple of kernels), in ``align_bones_to_terrain``
    after the contact buffers were written (found by a review); the general path always took
    its truth value.  Now every path does: the same bits as ``parallel=True``."""
    q, ax, nr, par, w, lim = _all_variants(5000, 9)
    up = np.array([0.0, 1.0, 0.0], F)
    want = align_bones(q, up, nr, w, None, lim, out=np.empty_like(q), parallel=True)
    for flag in (np.True_, 1, np.False_, 0):
        got = align_bones(q, up, nr, w, None, lim, out=np.empty_like(q), parallel=flag)
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    t = Terrain.from_heightfield(np.zeros((4, 4), F), 1.0)
    p = np.tile(np.array([1.5, 1.0, 1.5], F), (3, 1))
    b = np.tile(np.array([1.5, 0.0, 1.5], F), (3, 1))
    rot = np.tile(np.array([0.1, 0.0, 0.0, 1.0], F) / np.float32(np.sqrt(1.01)), (3, 1))
    out, c = align_bones_to_terrain(t, rot.copy(), up, p, b, 1.0, parallel=np.True_)
    np.testing.assert_allclose(out, np.tile([0, 0, 0, 1], (3, 1)), atol=1e-6)


def test_batch_equals_loop_of_singles():
    q, ax, nr, par, w, lim = _all_variants(300, 7)
    batch = align_bones(q, ax, nr, w, None, lim, parent_rotations=par, out=np.empty_like(q))
    for i in range(300):
        one = align_bones(q[i:i + 1].copy(), ax[i:i + 1], nr[i:i + 1], float(w[i]), None,
                          float(lim[i]), parent_rotations=par[i:i + 1])
        assert np.array_equal(one[0].view(np.uint32), batch[i].view(np.uint32)), i


def test_njit_matches_reference():
    q, ax, nr, par, w, lim = _all_variants(2000, 8)
    for p in (None, par):
        got = align_bones(q, ax, nr, w, None, lim, parent_rotations=p, out=np.empty_like(q))
        want = np.array(ref.align_bones(q.tolist(), ax.tolist(), nr.tolist(), w.tolist(),
                                        lim.tolist(), None if p is None else p.tolist()))
        d = np.minimum(np.abs(got - want).max(1), np.abs(got + want).max(1))
        assert d.max() < 1e-5


# ------------------------------------------------------------------ bad input
def test_bad_input_rules_leave_buffers_unchanged():
    rng, q, ax, nr = random_case(8, 9)
    out = np.full((8, 4), 7.0, F)
    ro = q.copy()
    ro.flags.writeable = False
    cases = [
        (dict(rotations=q.astype(np.float64), axes=ax, normals=nr), TypeError, "rotations"),
        (dict(rotations=q, axes=ax[:3], normals=nr), ValueError, "axes"),
        (dict(rotations=q, axes=ax, normals=nr[:7]), ValueError, "normals"),
        (dict(rotations=q, axes=ax, normals=np.asfortranarray(nr)), ValueError, "C-contiguous"),
        (dict(rotations=q, axes=ax, normals=nr, strength=np.where(np.arange(8) == 3, np.nan, 1).astype(F)), ValueError, "strength: contains NaN"),
        (dict(rotations=q, axes=ax, normals=nr, strength=1.5), ValueError, "strength"),
        (dict(rotations=q, axes=ax, normals=nr, strength=np.full(8, -0.1, F)), ValueError, "strength"),
        (dict(rotations=q, axes=ax, normals=nr, influence=np.ones(7, F)), ValueError, "influence"),
        (dict(rotations=q, axes=ax, normals=nr, limit=-1.0), ValueError, "limit"),
        (dict(rotations=q, axes=ax, normals=nr, limit=float("nan")), ValueError, "limit"),
        (dict(rotations=q, axes=ax, normals=nr, parent_rotations=q[:4]), ValueError, "parent_rotations"),
        (dict(rotations=ro, axes=ax, normals=nr), ValueError, "read-only"),
        (dict(rotations=q, axes=ax, normals=nr, out=nr), ValueError, "out"),
    ]
    for kw, exc, msg in cases:
        keep = [kw["rotations"].copy(), out.copy()]
        with pytest.raises(exc, match=msg):
            if "out" not in kw and kw["rotations"] is not ro:
                kw = dict(kw, out=out)
            align_bones(**kw)
        np.testing.assert_array_equal(kw["rotations"], keep[0])
        np.testing.assert_array_equal(out, keep[1])
    # partial overlap between out and an input
    big = np.zeros((9, 4), F)
    big[:8] = q
    with pytest.raises(ValueError, match="shares memory"):
        align_bones(big[:8], ax, nr, out=big[1:])
    # zero axis or normal: untouched, never NaN
    z = align_bones(q.copy(), np.zeros(3, F), nr)
    assert np.array_equal(z, q)
    # NaN / inf in a bone's rotation, axis, normal or parent: that bone untouched, others solved
    for field in ("rotations", "axes", "normals", "parents"):
        qq, aa, nn = q.copy(), ax.copy(), nr.copy()
        pp = np.tile(np.array([0, 0, 0, 1], F), (8, 1))
        arr = dict(rotations=qq, axes=aa, normals=nn, parents=pp)[field]
        arr[3, 0] = np.nan
        arr[5, 1] = np.inf
        before = qq.copy()
        res = align_bones(qq, aa, nn, parent_rotations=pp)
        bad = np.array([3, 5])
        np.testing.assert_array_equal(res[bad], before[bad])
        good = np.setdiff1d(np.arange(8), bad)
        assert np.isfinite(res[good]).all()
        assert angle(world_axis(res[good], aa[good]), nn[good]).max() <= 1e-4


# ------------------------------------------------------------------ contact step
def flat(y=0.0, n=40, spacing=0.5):
    return Terrain.from_heightfield(np.full((n + 1, n + 1), y, F), spacing, (-10.0, 0.0, -10.0))


def test_contact_influence_fades_linearly_and_penetration_is_full():
    t = flat()
    heights = np.array([0.5, 0.05, 0.0, -0.3, -0.99, 0.02, 0.08, 0.1, 0.3], F)   # limb 1 m
    n = len(heights)
    bone = np.zeros((n, 3), F)
    bone[:, 0] = np.linspace(-5, 5, n)
    bone[:, 1] = heights
    parent = bone + np.array([0.3, 1.0, 0.0], F)
    parent[:, 1] = np.maximum(parent[:, 1], 0.02)            # parents stay above ground
    c = terrain_contacts(t, parent, bone, 1.0, offset=0.0, distance=(0.02, 0.1))
    assert c.hit.all()
    want = [ref.contact_influence(float(h), 1.0, 0.02, 0.1) for h in heights]
    np.testing.assert_allclose(c.influence, want, atol=1e-5)
    assert c.influence[4] == 1.0                            # 0.99 limb lengths below: corrected
    np.testing.assert_allclose(c.point[:, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(c.point[:, [0, 2]], bone[:, [0, 2]], atol=1e-5)   # ray 2 refines
    np.testing.assert_allclose(c.normal, np.tile(UP, (n, 1)), atol=1e-6)


def test_offset_is_metres_along_the_normal():
    slope = np.tan(0.4)
    x = np.arange(41) * 0.5 - 10
    h = np.repeat((x * slope)[:, None], 41, axis=1).astype(F)
    t = Terrain.from_heightfield(h, 0.5, (-10.0, 0.0, -10.0))
    bone = np.array([[1.0, 1.0 * slope + 0.2, 0.3]], F)
    parent = bone + np.array([[0.0, 0.8, 0.0]], F)
    for off in (0.0, 0.05, 0.3):
        c = terrain_contacts(t, parent, bone, 0.8, offset=off, distance=(0.0, 1.0))
        n = np.array([-np.sin(0.4), np.cos(0.4), 0.0])
        np.testing.assert_allclose(c.normal[0], n, atol=1e-5)
        # point = surface + offset * normal; the surface point lies on the slope
        s = c.point[0] - off * n
        np.testing.assert_allclose(s[1], s[0] * slope, atol=1e-5)
        hover = float(np.dot(bone[0] - s, n)) - off
        np.testing.assert_allclose(c.influence[0], ref.contact_influence(hover, 0.8, 0.0, 1.0), atol=1e-5)


def test_no_hit_leaves_the_bone_untouched_and_backends_agree():
    t = flat()
    q = unit(np.random.default_rng(1).normal(size=(3, 4))).astype(F)
    bone = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 50.0], [1.0, -0.4, 1.0]], F)   # 2nd: off the map
    parent = bone + np.array([0.0, 0.9, 0.1], F)
    res = {}
    for be in ("heightfield", "embree"):
        out, c = align_bones_to_terrain(t, q.copy(), UP, parent, bone, 0.9, distance=(0.0, 0.2),
                                        backend=be)
        res[be] = (out, c)
        np.testing.assert_array_equal(c.hit, [True, False, True])
        np.testing.assert_array_equal(c.influence, [1, 0, 1])
        assert np.array_equal(out[1], q[1])
        assert angle(world_axis(out[[0, 2]], UP), UP).max() <= 1e-4
    for x, y in zip(res["heightfield"][1], res["embree"][1]):
        np.testing.assert_allclose(x, y, atol=1e-5)


def test_feet_on_the_real_dem_align_to_the_ground_normal():
    cbook = pytest.importorskip("matplotlib.cbook")
    e = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float64)
    t = Terrain.from_heightfield(((e - e.min()) * (0.5 / 74.5)).astype(F), 0.5)
    rng = np.random.default_rng(11)
    n = 4000
    lo, hi = t.bounds
    xz = rng.uniform(lo[[0, 2]] + 1, hi[[0, 2]] - 1, (n, 2))
    down = t.raycast(np.stack([xz[:, 0], np.full(n, hi[1] + 1), xz[:, 1]], 1).astype(F),
                     np.tile(np.array([0, -1, 0], F), (n, 1)))
    assert down.hit.all()
    ground = down.point.astype(np.float64)
    bone = ground + np.array([0, 1, 0]) * rng.uniform(-0.4, 0.02, (n, 1))   # feet in / on the ground
    parent = ground + np.array([0.0, 0.45, 0.0])
    q = unit(rng.normal(size=(n, 4))).astype(F)
    out, c = align_bones_to_terrain(t, q.copy(), UP, parent.astype(F), bone.astype(F), 0.45,
                                    distance=(0.05, 0.2))
    assert c.hit.all() and (c.influence == 1).all()
    np.testing.assert_allclose(np.linalg.norm(c.normal.astype(np.float64), axis=1), 1, atol=1e-6)
    assert angle(world_axis(out, UP), c.normal).max() <= 1e-4
    # the contact lies on the ground and its normal is the ground's normal there
    chk = t.raycast((c.point + np.array([0, 1, 0], F)).astype(F), np.tile(np.array([0, -1, 0], F), (n, 1)))
    np.testing.assert_allclose(chk.point, c.point, atol=1e-4)
    same_tri = np.abs(chk.normal - c.normal).max(1) < 1e-4
    assert same_tri.mean() > 0.97          # the rest: contacts on a triangle edge
    # ray 2 runs along the normal through the bone: the contact is near the bone
    assert np.linalg.norm(c.point[:, [0, 2]] - bone[:, [0, 2]], axis=1).max() < 0.45 + 0.4


def test_contacts_only_on_ground_that_faces_up():
    """A ray that meets the ground from below is no foot contact.  A parent under a flat
    ground (ray 1 hits the ground's underside): no contact, bone untouched.  On cliff-like
    ground (the elevation model in raw metres, 0.5 m cells) hips end up inside the rock and
    ray 2 starts inside walls; before the fix ~35% of these contacts had downward normals."""
    t = flat()
    bone = np.array([[0.0, -0.5, 0.0], [1.0, 0.05, 1.0]], F)
    parent = np.array([[0.0, -0.1, 0.0], [1.0, 0.9, 1.0]], F)    # 1st: parent below ground
    q = unit(np.random.default_rng(2).normal(size=(2, 4))).astype(F)
    out, c = align_bones_to_terrain(t, q.copy(), UP, parent, bone, 0.9, distance=(0.0, 0.2))
    np.testing.assert_array_equal(c.hit, [False, True])
    assert np.array_equal(out[0], q[0]) and c.influence[0] == 0
    cbook = pytest.importorskip("matplotlib.cbook")
    e = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float64)
    cliffs = Terrain.from_heightfield((e - e.min()).astype(F), 0.5)
    rng = np.random.default_rng(0)
    n = 5000
    lo, hi = cliffs.bounds
    xz = rng.uniform(lo[[0, 2]] + 2, hi[[0, 2]] - 2, (n, 2))
    g = cliffs.raycast(np.column_stack([xz[:, 0], np.full(n, hi[1] + 10), xz[:, 1]]).astype(F),
                       np.tile(np.array([0, -1, 0], F), (n, 1)))
    feet = (g.point + np.array([0, 0.05, 0], F)).astype(F)
    hips = (feet + np.array([0.0, 0.9, 0.1], F)).astype(F)
    for be in ("heightfield", "embree"):
        c = terrain_contacts(cliffs, hips, feet, 0.9, offset=0.06, distance=(0.0, 0.3), backend=be)
        assert c.hit.mean() > 0.5
        assert (c.normal[c.hit, 1] > 0).all(), np.count_nonzero(c.hit & (c.normal[:, 1] <= 0))


def test_contact_bad_input():
    t = flat()
    p = np.zeros((2, 3), F)
    with pytest.raises(ValueError, match="limb_lengths"):
        terrain_contacts(t, p, p, 0.0)
    with pytest.raises(ValueError, match="distance"):
        terrain_contacts(t, p, p, 1.0, distance=(0.2, 0.1))
    with pytest.raises(TypeError, match="distance"):
        terrain_contacts(t, p, p, 1.0, distance=0.1)
    with pytest.raises(ValueError, match="bone_positions"):
        terrain_contacts(t, p, p[:1], 1.0)
    with pytest.raises(ValueError, match="NaN"):
        terrain_contacts(t, p, np.full((2, 3), np.nan, F), 1.0)


def test_align_bones_to_terrain_checks_everything_before_the_contact_step():
    """Bad alignment arguments must be rejected before the contact step writes ``contacts``."""
    t = flat()
    rng, q, ax, nr = random_case(3, 13)
    bone = np.array([[1, 0.1, 1], [2, 0.1, 2], [3, -0.1, 1]], F)
    parent = bone + UP
    ro = q.copy()
    ro.flags.writeable = False
    cases = [(dict(rotations=q.astype(np.float64)), TypeError, "rotations"),
             (dict(rotations=np.zeros((4, 4), F)), ValueError, "rotations: has 4 rows"),
             (dict(rotations=ro), ValueError, "read-only"),
             (dict(axes=ax[:2]), ValueError, "axes"),
             (dict(strength=2.0), ValueError, "strength"),
             (dict(limit=-1.0), ValueError, "limit"),
             (dict(parent_rotations=q[:2]), ValueError, "parent_rotations"),
             (dict(out=np.empty((3, 4), np.float64)), TypeError, "out")]
    for kw, exc, msg in cases:
        c = (np.full((3, 3), 7, F), np.full((3, 3), 7, F), np.zeros(3, np.bool_), np.full(3, 7, F))
        before = [a.copy() for a in c]
        args = dict(rotations=q.copy(), axes=UP)
        args.update(kw)
        rot_before = args["rotations"].copy()
        with pytest.raises(exc, match=msg):
            align_bones_to_terrain(t, args.pop("rotations"), args.pop("axes"), parent, bone, 1.0,
                                   contacts=c, **args)
        for a, b in zip(c, before):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(kw.get("rotations", q), rot_before)
    # a contacts buffer that is the rotations' memory is refused, not written
    r = q.copy()
    c = (r[:, :3].copy(), np.zeros((3, 3), F), np.zeros(3, np.bool_), r.reshape(-1)[:3])
    with pytest.raises(ValueError, match="contacts.influence: shares memory"):
        align_bones_to_terrain(t, r, UP, parent, bone, 1.0, contacts=c)
    np.testing.assert_array_equal(r, q)
    # limb / offset arrays that alias an output buffer
    infl = np.ones(3, F)
    with pytest.raises(ValueError, match="out.influence: shares memory with limb_lengths"):
        terrain_contacts(t, parent, bone, infl, out=(np.zeros((3, 3), F), np.zeros((3, 3), F),
                                                     np.zeros(3, np.bool_), infl))


def test_warmup_runs():
    warmup()


def test_scalar_delta_kernel_matches_the_batch():
    """``shortest_arc_delta`` (the scalar form other kernels reuse) = the batch (the same
    inline helpers)."""
    from meep_ik._kernels.one_bone import shortest_arc_delta
    rng, q, ax, nr = random_case(200, 12)
    w = rng.uniform(0, 1, 200).astype(F)
    lim = rng.uniform(0, 3.2, 200).astype(F)
    out = align_bones(q, ax, nr, w, None, lim, out=np.empty_like(q))
    a = world_axis(q, ax).astype(F)
    for i in range(200):
        d = shortest_arc_delta(*a[i], *nr[i], w[i], lim[i])
        got = (R.from_quat(np.array(d, np.float64)) * R.from_quat(q[i].astype(np.float64))).as_quat()
        assert min(np.abs(got - out[i]).max(), np.abs(got + out[i]).max()) < 2e-6


# ------------------------------------------------------------------ polynomial math
def test_polynomials_match_the_exact_functions():
    """The float32 polynomials that stand in for atan / sin / cos in the kernel, against
    float64 libm over their whole input range (atan: |z| <= tan(pi/8); sin, cos: [0, pi/2])."""
    from meep_ik._kernels import one_bone as K
    t8 = math.tan(math.pi / 8)
    z = np.linspace(-t8, t8, 2001).astype(F)
    at = np.array([K._atan_small(v) for v in z], np.float64)
    assert np.abs(at - np.arctan(z.astype(np.float64))).max() <= 5e-8      # measured 1.6e-8
    g = np.linspace(0, math.pi / 2, 2001).astype(F)
    sc = np.array([K._sincos(v) for v in g], np.float64)
    g64 = g.astype(np.float64)
    assert np.abs(sc[:, 0] - np.sin(g64)).max() <= 1.5e-7                    # measured 9e-8
    assert np.abs(sc[:, 1] - np.cos(g64)).max() <= 1.5e-7                    # measured 9e-8
    assert np.abs(sc[:, 0] ** 2 + sc[:, 1] ** 2 - 1).max() <= 3e-7           # measured 1.8e-7


def _plane_case():
    """Identity rotations, axis +x, normals in the x-y plane at every angle in [0, pi)
    (and close to pi): the delta is exactly (0, 0, sin(h), cos(h)), h = w min(theta, lim) / 2."""
    th = np.concatenate([np.linspace(0, math.pi, 3601)[:-1], math.pi - np.logspace(-6, -1, 60)])
    n = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], 1).astype(F)
    th = np.arctan2(n[:, 1].astype(np.float64), n[:, 0].astype(np.float64))   # of the f32 normal
    q = np.tile(np.array([0, 0, 0, 1], F), (len(th), 1))
    return th, n, q, np.array([1, 0, 0], F)


@pytest.mark.parametrize("parallel", [False, True])
def test_clamped_slerp_matches_the_exact_formula_over_the_whole_range(parallel):
    """The batch's polynomial atan2 / half-angle / slerp power against the exact float64
    formula for starting angles 0..pi, weights 0..1 and several limits."""
    th, n, q, x = _plane_case()
    for lim in (math.pi, 2.0, 0.5, 0.0):
        for w in list(np.linspace(0, 1, 11)) + [1e-3, 0.999]:
            out = align_bones(q.copy(), x, n, strength=float(w), limit=lim, parallel=parallel)
            h = float(np.float32(w)) * np.minimum(th, np.float32(lim)) / 2
            want = np.stack([0 * h, 0 * h, np.sin(h), np.cos(h)], 1)
            err = np.abs(out.astype(np.float64) - want).max()
            assert err <= 4e-7, (lim, w, err)                               # measured 2.1e-7


def test_scalar_delta_matches_the_exact_formula():
    """``shortest_arc_delta`` (other kernels' entry point) on the same exact cases."""
    from meep_ik._kernels.one_bone import shortest_arc_delta
    th, n, _, _ = _plane_case()
    for i in range(0, len(th), 7):
        for w, lim in ((1.0, math.pi), (0.37, math.pi), (1.0, 1.2), (0.8, 2.5)):
            h = w * min(th[i], float(np.float32(lim))) / 2
            d = shortest_arc_delta(1.0, 0.0, 0.0, *n[i], w, lim)
            assert max(abs(d[0]), abs(d[1]), abs(d[2] - math.sin(h)), abs(d[3] - math.cos(h))) \
                <= 4e-7, (th[i], w, lim, d)


def test_parallel_and_opposite_bones_mixed_into_a_batch():
    """Parallel and opposite bones among ordinary ones, across several blocks:
    the opposite ones turn half a turn about the documented perpendicular, the reference
    agrees everywhere, and parallel == serial bit for bit."""
    rng, q, ax, nr = random_case(1300, 14)
    q[::7] = q[3::11] = (0, 0, 0, 1)                     # world axis = local axis, exactly
    nr[::7] = -2 * ax[::7]                               # exactly opposite
    nr[3::11] = 0.5 * ax[3::11]                          # exactly parallel
    out = align_bones(q, ax, nr, out=np.empty_like(q))
    par = align_bones(q, ax, nr, out=np.empty_like(q), parallel=True)
    assert np.array_equal(out.view(np.uint32), par.view(np.uint32))
    assert angle(world_axis(out, ax), nr).max() <= 1e-4
    want = np.array(ref.align_bones(q.tolist(), ax.tolist(), nr.tolist(), [1.0] * 1300,
                                    [math.pi] * 1300))
    d = np.minimum(np.abs(out - want).max(1), np.abs(out + want).max(1))
    assert d.max() < 1e-5


# ------------------------------------------------------------------ exact-arc path
def _eligible(q, ax, nr, w, lim):
    """Which bones the kernel sends down its exact-arc path (its own test, float32)."""
    from meep_ik._kernels import one_bone as K
    a = world_axis(q, ax).astype(F)
    got = []
    for i in range(len(q)):
        cx, cy, cz, xs, ms, wa = K._arc_axis(*a[i], *nr[i], F(w[i]))
        got.append(K._fast_ok(F(wa), F(xs), F(ms), F(K._limit_cos(F(lim[i])))))
    return np.array(got)


def test_exact_arc_path_never_takes_opposite_bones():
    """``_fast_ok`` does not test ``_nondegenerate``: its limit margin must keep every (near)
    opposite bone off the exact arc, even at the loosest limit (pi).  Swept from 170 degrees
    to exactly opposite (and on to 180 - 1e-9 in float32 steps), over lengths across the
    exact arc's range."""
    from meep_ik._kernels import one_bone as K
    rng = np.random.default_rng(31)
    n = 20000
    a = rng.normal(size=(n, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    p = np.cross(a, rng.normal(size=(n, 3)))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    off = np.concatenate([[0.0], np.geomspace(1e-9, 0.2, n - 1)])     # radians from 180
    nrm = -np.cos(off)[:, None] * a + np.sin(off)[:, None] * p
    la = 10.0 ** rng.uniform(-1.5, 2, n)
    ln = 10.0 ** rng.uniform(-1.5, 2, n)
    a32 = (a * la[:, None]).astype(F)
    n32 = (nrm * ln[:, None]).astype(F)
    cl = K._limit_cos(F(math.pi))
    degenerate = fast = 0
    for i in range(n):
        cx, cy, cz, xs, ms, wa = K._arc_axis(*a32[i], *n32[i], F(1))
        cc = K._dot3(cx, cy, cz, cx, cy, cz)
        deg = K._nondegenerate(cc, ms, xs) == 0
        ok = K._fast_ok(wa, xs, ms, cl)
        assert not (deg and ok), (i, off[i])
        degenerate += deg
        fast += ok
    assert degenerate > 1000 and fast > 1000          # both kinds are in the sweep


def test_exact_arc_path_agrees_with_the_angle_path():
    """Full-weight bones within their limit skip the angle polynomials (exact arc); one ulp
    below full weight takes the angle path: the two agree to float32 rounding, with each
    other and with the exact float64 formula, at every starting angle."""
    rng, q, ax, nr = random_case(3000, 21)
    n = len(q)
    one = np.ones(n, F)
    lim = np.full(n, math.pi, F)
    assert _eligible(q, ax, nr, one, lim).mean() > 0.99          # the path under test is taken
    below = np.full(n, np.nextafter(F(1), F(0)), F)
    assert not _eligible(q, ax, nr, below, lim).any()
    fast = align_bones(q, ax, nr, one, None, lim, out=np.empty_like(q))
    slow = align_bones(q, ax, nr, below, None, lim, out=np.empty_like(q))
    d = np.minimum(np.abs(fast - slow).max(1), np.abs(fast + slow).max(1))
    assert d.max() < 6e-7, d.max()
    assert angle(world_axis(fast, ax), nr).max() <= 1e-4
    want = np.array(ref.align_bones(q.tolist(), ax.tolist(), nr.tolist(), [1.0] * n, [math.pi] * n))
    d = np.minimum(np.abs(fast - want).max(1), np.abs(fast + want).max(1))
    assert d.max() < 1e-5
    np.testing.assert_allclose(np.linalg.norm(fast.astype(np.float64), axis=1), 1.0, atol=3e-7)


def test_mixed_paths_in_one_batch_equal_singles_and_respect_the_limit():
    """Blocks mixing exact-arc and angle bones (weights 1 / 0.5, limits just above and just
    below each bone's angle, parallel and opposite bones): batch == singles (scalar
    arguments) and parallel == serial bit for bit, and no correction passes its limit."""
    rng, q, ax, nr = random_case(1500, 22)
    n = len(q)
    theta = angle(world_axis(q, ax), nr)
    w = np.where(rng.random(n) < 0.7, 1.0, 0.5).astype(F)
    step = rng.choice([-1e-3, -1e-6, 0.0, 1e-6, 1e-3], n)
    lim = np.clip(theta + step, 0, math.pi).astype(F)
    lim[::5] = math.pi
    q[::37] = (0, 0, 0, 1)
    nr[::37] = -ax[::37]                                  # exactly opposite
    nr[5::37] = 3 * ax[5::37]                             # parallel to the local axis ...
    q[5::37] = (0, 0, 0, 1)                               # ... which is the world axis
    path = _eligible(q, ax, nr, w, lim)
    assert 0.2 < path.mean() < 0.9
    out = align_bones(q, ax, nr, w, None, lim, out=np.empty_like(q))
    par = align_bones(q, ax, nr, w, None, lim, out=np.empty_like(q), parallel=True)
    assert np.array_equal(out.view(np.uint32), par.view(np.uint32))
    for i in range(0, n, 3):
        one = align_bones(q[i:i + 1].copy(), ax[i:i + 1], nr[i:i + 1], float(w[i]), None,
                          float(lim[i]))
        assert np.array_equal(one[0].view(np.uint32), out[i].view(np.uint32)), i
    corr = correction(q, out).magnitude()
    assert (corr <= lim.astype(np.float64) + 1e-6).all()
    want = np.array(ref.align_bones(q.tolist(), ax.tolist(), nr.tolist(), w.tolist(), lim.tolist()))
    d = np.minimum(np.abs(out - want).max(1), np.abs(out + want).max(1))
    assert d.max() < 1e-5


def test_shared_axis_equals_per_bone_copies_and_bad_values_leave_bones():
    """A shared (3,) axis gives the bits of the same axis tiled per bone, whatever its length
    (within float32 rounding of a rescaled axis); a zero or non-finite shared axis leaves
    every bone as it was; NaN / inf in one rotation leaves that bone alone."""
    rng, q, _, nr = random_case(600, 23)
    ax = unit(rng.normal(size=3)).astype(F)
    a = align_bones(q, ax, nr, out=np.empty_like(q))
    c = align_bones(q, np.tile(ax, (600, 1)), nr, out=np.empty_like(q))
    assert np.array_equal(a.view(np.uint32), c.view(np.uint32))
    b = align_bones(q, (ax * F(3.7)).astype(F), nr, out=np.empty_like(q))
    d = np.minimum(np.abs(a - b).max(1), np.abs(a + b).max(1))
    assert d.max() < 1e-5
    for bad in (np.zeros(3, F), np.array([np.nan, 1, 0], F), np.array([np.inf, 0, 0], F)):
        out = np.full_like(q, 7.0)
        align_bones(q, bad, nr, out=out)
        assert np.array_equal(out, q)
    qq = q.copy()
    qq[7, 2] = np.nan
    qq[9, 0] = np.inf
    res = align_bones(qq.copy(), ax, nr)
    assert np.array_equal(res[[7, 9]], qq[[7, 9]], equal_nan=True)
    good = np.setdiff1d(np.arange(600), [7, 9])
    assert np.isfinite(res[good]).all()
    assert angle(world_axis(res[good], ax), nr[good]).max() <= 1e-4


def _with_exact_zeros(q, nr):
    """Rotations and normals with exact zero components (identity, quarter and half turns
    about the axes; axis-aligned and zero normals): where a formula that drops terms could
    differ from the general one."""
    h = math.sqrt(0.5)
    special = np.array([(0, 0, 0, 1), (0, 0, 0, -1), (1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0),
                        (h, 0, 0, h), (0, h, 0, h), (0, 0, h, h), (-h, 0, 0, h), (0, 0, -h, h),
                        (0.5, 0.5, 0.5, 0.5), (0.5, -0.5, 0.5, -0.5)], F)
    dirs = np.array([(1, 0, 0), (0, 1, 0), (0, 0, 1), (-1, 0, 0), (0, -1, 0), (0, 0, -1),
                     (0, 0, 0)], F)
    k = 12 * 49
    q[:k] = np.repeat(special, 49, axis=0)
    nr[:k] = np.tile(np.repeat(dirs, 7, axis=0), (12, 1))  # every rotation with every normal
    return q, nr


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (-1, 0, 0), (0, -1, 0),
                                  (0, 0, -1), (0, 2.5, 0), (-0.0, 0, -0.3)])
def test_coordinate_axes_agree_with_the_general_path(axis):
    """A shared axis along a coordinate axis is solved in the bone's own frame (a compile-
    time variant, see ``_kernels.one_bone._local_arc_x``).  Against that axis tiled per bone
    (the general, world-space path), for every kind of bone -- exact arcs, partial weights,
    clamped, opposite, zero normals, exact zeros in rotations and normals: the inactive bones
    are left bit for bit, the others agree to float32 rounding (scaled by 1 / sin(theta),
    the conditioning of an arc near 180 degrees), and batch == singles bit for bit; for the
    y axis also with parents, parallel and in place.  (Only argument kinds that ``warmup``
    compiles for y, and two more per other axis: each coordinate variant compiles for ~5 s.)"""
    from meep_ik._kernels import one_bone as K
    ax = np.array(axis, F)
    assert K.kernel_for(ax, False)[0] in K._COORDINATE_KERNELS[0]
    q, _, nr, par, w, _ = _all_variants(3001, 27)
    q, nr = _with_exact_zeros(q, nr)
    w[::3] = 1.0                      # full-weight bones among partial ones: mixed blocks
    tiled = np.tile(ax, (len(q), 1))
    y_axis = axis[0] == 0 and axis[2] == 0
    for p in ((None, par) if y_axis else (None,)):
        theta = angle(world_axis(q, ax, p), nr)
        for ww, ll in ((w, 0.9 * math.pi), (1.0, math.pi)):
            a = align_bones(q, ax, nr, ww, None, ll, parent_rotations=p, out=np.empty_like(q))
            b = align_bones(q, tiled, nr, ww, None, ll, parent_rotations=p, out=np.empty_like(q))
            idle = (np.broadcast_to(ww, len(q)) == 0) | (nr == 0).all(1)
            assert np.array_equal(a[idle], q[idle]) and np.array_equal(b[idle], q[idle])
            err = np.minimum(np.abs(a - b).max(1), np.abs(a + b).max(1))[~idle]
            tol = 1e-6 + 1e-7 / np.maximum(np.sin(theta[~idle]), 1e-7)
            assert (err <= tol).all(), (err / tol).max()
            assert np.sort(err)[-len(err) // 100] <= 1e-6          # 99% within 1e-6
            if y_axis:
                c = align_bones(q, ax, nr, ww, None, ll, parent_rotations=p,
                                out=np.empty_like(q), parallel=True)
                d = align_bones(q.copy(), ax, nr, ww, None, ll, parent_rotations=p)
                for x in (c, d):
                    assert np.array_equal(a.view(np.uint32), x.view(np.uint32))
    mixed = align_bones(q, ax, nr, w, None, 0.9 * math.pi, out=np.empty_like(q))
    for i in range(0, len(q), 97):
        one = align_bones(q[i:i + 1].copy(), ax, nr[i:i + 1], float(w[i]), None, 0.9 * math.pi)
        assert np.array_equal(one[0].view(np.uint32), mixed[i].view(np.uint32)), i


@pytest.mark.parametrize("axis", [(0, 1, 0), (0, 0, -1), (0.6, 0, 0.8)])
@pytest.mark.parametrize("per_bone", [False, True])
def test_opposite_up_to_rounding_turns_about_the_rule_axis(axis, per_bone):
    """Normals opposite the world axis up to float32 rounding (computed in float64, then
    rounded) are opposite for the kernel: every one turns by a half turn about ``e x a``
    (``e`` the world axis least aligned with the world axis ``a``), on the local-frame path
    of a coordinate axis as on the general path.  With the degeneracy threshold at
    ``|a x n|^2 <= 1e-14 |a|^2 |n|^2`` instead of 1e-13, 6.5% of these bones (local frame)
    and up to 0.3% (general path) turned about an axis made of rounding noise (tried)."""
    n = 20000
    q = unit(np.random.default_rng(31).normal(size=(n, 4))).astype(F)
    ax = np.array(axis, F)
    a = world_axis(q, ax)
    nr = (-a).astype(F)
    out = align_bones(q, np.tile(ax, (n, 1)) if per_bone else ax, nr, out=np.empty_like(q))
    rot = correction(q, out).as_rotvec()
    b = np.abs(a)
    use_x = (b[:, 0] <= b[:, 1]) & (b[:, 0] <= b[:, 2])
    use_y = b[:, 1] <= b[:, 2]
    e = np.where(use_x[:, None], [1, 0, 0], np.where(use_y[:, None], [0, 1, 0], [0, 0, 1]))
    rule = unit(np.cross(e, a))
    turn = np.linalg.norm(rot, axis=1)
    assert np.abs(turn - math.pi).max() < 1e-5
    assert np.abs(np.einsum("ij,ij->i", rot / turn[:, None], rule)).min() > 1 - 1e-6
    assert angle(world_axis(out, ax), nr).max() <= 1e-6


def test_only_exact_coordinate_axes_take_the_coordinate_kernels():
    """Only two exact zeros and a third component of magnitude in [1e-3, 1e3] make a
    coordinate axis; a nearly axis-aligned, zero, non-finite, tiny or huge axis takes the
    general path (non-finite and zero axes then leave every bone unchanged)."""
    from meep_ik._kernels import one_bone as K
    assert K.kernel_for(np.array([0, 0, -2], F), False) == (K.align_serial_z, F(-2))
    assert K.kernel_for(np.array([3, -0.0, 0], F), True) == (K.align_parallel_x, F(3))
    assert K.kernel_for(np.array([0, 0.5, 0], F), False) == (K.align_serial_y, F(0.5))
    for other in ([0, 1e-30, 1], [1, 1, 0], [0, 0, 0], [0, np.inf, 0], [np.nan, 0, 0],
                  [1, 2, 3], [0, 9e-4, 0], [-1.1e3, 0, 0], [0, 0, 1e30]):
        a = np.array(other, F)
        assert K.kernel_for(a, False) == (K.align_serial, a)
        assert K.kernel_for(a, True) == (K.align_parallel, a)
    per = np.zeros((4, 3), F)
    assert K.kernel_for(per, False) == (K.align_serial, per)
    rng, q, _, nr = random_case(40, 28)
    for bad in ([0, np.inf, 0], [np.nan, 0, 0], [0, 0, 0]):
        out = align_bones(q.copy(), np.array(bad, F), nr)
        assert np.array_equal(out, q)


def test_tiny_and_huge_coordinate_axes_agree_with_the_per_bone_path():
    """A shared coordinate axis of length 1e-7 or 1e30 (where the general path's bounds on
    the axis length leave bones unchanged) takes the general path, so it does what the same
    axis passed per bone does; the bone-frame variant, which uses only the axis's sign,
    solved them (found by a review)."""
    rng, q, _, nr = random_case(64, 41)
    for c in (1e-7, -1e-7, 1e30):
        ax = np.array([0, c, 0], F)
        a = align_bones(q, ax, nr, out=np.empty_like(q))
        b = align_bones(q, np.tile(ax, (64, 1)), nr, out=np.empty_like(q))
        assert np.array_equal(a, b) and np.array_equal(a, q), c


@pytest.mark.parametrize("axes, normal, w, lim", [
    (np.array([0, 1, 0], F), [0, 2e8, 0], 0.5, math.pi),        # bone frame, partial weight
    (np.array([0, 1, 0], F), [0, 2e8, 0], 1.0, 0.0),            # bone frame, limit 0
    (np.array([[0, 1, 0]], F), [0, 2e8, 0], 0.5, math.pi),      # general path
    (np.array([[0, 2000, 0]], F), [0, 1, 0], 1.0, math.pi),     # long axis: the angle path
    (np.array([[0, 1000, 0]], F), [0, 1, 0], 0.5, math.pi),
    (np.array([[0, 1e-5, 0]], F), [0, 1e-5, 0], 0.5, math.pi),  # short vectors
])
def test_exactly_aligned_long_vectors_stay_finite_and_unturned(axes, normal, w, lim):
    """An exactly aligned bone on the angle path: the arc's axis is zero, and 1 / |axis|
    overflowed to inf once |a|^3 |n| passed ~3.4e8, so 0 * inf made the delta NaN (found by
    a review).  Finite in, finite out, and no turn at all."""
    q = np.array([[0, 0, 0, 1]], F)
    out = align_bones(q, axes, np.array([normal], F), w, None, lim, out=np.empty_like(q))
    assert np.array_equal(out, q), out


@pytest.mark.parametrize("scale", [1e-5, 3e-4, 1e-3, 1e-2])
def test_short_vectors_are_solved_exactly_or_left(scale):
    """Per-bone axes and normals scaled down: each bone is either solved like the unit-length
    one (to float32 rounding) or, once ``|a|^3 |n| <= 1e-12`` (the float32 products would
    leave the normal range), left bit-for-bit unchanged -- never solved wrongly.  Vectors
    of length 1e-5 (squared 1e-10, above the 1e-12 taken for zero) used to be solved with a
    distorted angle (found by a review: 0.48 off)."""
    rng, q, ax, nr = random_case(2000, 42)
    for w, lim in ((0.5, 2.0), (1.0, math.pi)):
        want = align_bones(q, ax, nr, w, None, lim, out=np.empty_like(q))
        got = align_bones(q, (ax * F(scale)).astype(F), (nr * F(scale)).astype(F), w, None, lim,
                          out=np.empty_like(q))
        left = (got == q).all(1)
        err = np.minimum(np.abs(got - want).max(1), np.abs(got + want).max(1))[~left]
        assert err.size == 0 or err.max() < 1e-5, (scale, err.max())
        if scale != 1e-3:                 # (1e-3: |a|^3 |n| ~ 0.5e-12 .. 2e-12, either)
            assert left.all() if scale < 1e-3 else not left.any(), scale


@pytest.mark.parametrize("shared_axis", [False, True, "coordinate"])
def test_vectors_too_long_for_float32_products_leave_the_bone(shared_axis):
    """Finite in, finite out at any magnitude: a rotation of norm 1e4 or a normal of length
    1e12 would overflow the float32 products (|c'|^2 grows as |a|^6 |n|^2), so such a bone is
    left exactly as it was; moderately long ones are still solved.  The same for a shared
    coordinate axis (solved in the bone's frame, with its own bounds)."""
    rng, q, ax, nr = random_case(64, 24)
    if shared_axis == "coordinate":
        ax = np.array([0, 0, -1], F)
    elif shared_axis:
        ax = ax[0].copy()
    q[:8] *= F(1e4)
    nr[8:16] *= F(1e12)
    nr[16:24] *= F(1e3)                                   # long, but in range: solved
    for w, lim in ((1.0, math.pi), (0.5, 2.0)):
        out = align_bones(q, ax, nr, w, None, lim, out=np.empty_like(q))
        assert np.isfinite(out).all()
        assert np.array_equal(out[:16], q[:16])
        axx = ax if shared_axis else ax[16:]
        if w == 1.0:
            assert angle(world_axis(out[16:], axx), nr[16:]).max() <= 1e-4


@pytest.mark.parametrize("shared_axis", [False, True])
def test_limit_holds_for_slightly_non_unit_rotations(shared_axis):
    """Rotations a little off unit length (drifted or decompressed data, |q| - 1 = 1e-4) still
    never get a correction past the limit, on either path."""
    rng, q, ax, nr = random_case(20000, 25)
    if shared_axis:
        ax = ax[0].copy()
    q = (q * F(1 + 1e-4)).astype(F)
    for w, lim in ((1.0, 0.3), (1.0, 1.0), (0.7, 0.3)):
        out = align_bones(q, ax, nr, w, None, lim, out=np.empty_like(q))
        corr = correction(q, out).magnitude()
        assert corr.max() <= w * lim + 1e-6, (w, lim, corr.max() - w * lim)


def test_aligned_bones_need_no_fallback_and_stay_put():
    """Bones already aligned (exactly or to float32 rounding: a second solve, a flat foot on
    flat ground) take the regular paths, not the opposite-vector fallback: a second solve at
    full weight is eligible for the exact arc everywhere and moves nothing measurably."""
    rng, q, ax, nr = random_case(2000, 26)
    once = align_bones(q.copy(), ax, nr)
    one = np.ones(2000, F)
    assert _eligible(once, ax, nr, one, np.full(2000, math.pi, F)).all()
    twice = align_bones(once.copy(), ax, nr)
    assert correction(once, twice).magnitude().max() < 1e-6
    half = align_bones(once.copy(), ax, nr, strength=0.5)
    assert np.isfinite(half).all() and correction(once, half).magnitude().max() < 1e-6


def test_kernel_overloads_used_in_loops_are_inlined():
    """Every ``@overload`` helper of the kernels is ``inline="always"``, except the listed
    per-call ones.  A helper left as a call inside a batch loop when numba's vectoriser runs
    keeps that loop scalar in the process that compiles it, and only a later process that
    loads the disk cache gets the vector code: ``pick3`` (per-bone axes) was not inlined and
    the first process after every cache invalidation ran per-bone 1BSA at ~9.0 instead of
    ~2.8 ns per bone."""
    import pathlib
    import re
    per_call = {("one_bone.py", "rows"), ("one_bone.py", "rows3")}   # outside the loops
    root = pathlib.Path(__file__).resolve().parents[1] / "meep_ik" / "_kernels"
    found = []
    for path in sorted(root.glob("*.py")):
        for m in re.finditer(r"^@overload\((\w+)(.*)\)$", path.read_text(), re.M):
            found.append(m.group(1))
            if (path.name, m.group(1)) not in per_call:
                assert 'inline="always"' in m.group(2), f"{path.name}: {m.group(0)}"
    assert {"pick", "pick3", "world_axis"} <= set(found)


def test_contact_step_up_axis():
    """``terrain_contacts(up=...)``: on Z-up ground (a mesh) with up = +z, a foot above the
    ground finds it, a hit from below is no contact, and items without contact get the up
    axis as normal; with the default +y, the same Z-up ground (its normals along z) gives no
    contact.  A heightfield terrain (heights along y) with an up that has no +y component is
    a ValueError."""
    v = np.array([[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]], np.float64)
    ground = Terrain.from_mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))
    A = np.array([[0.0, 0.0, 0.5], [1.0, 1.0, -0.5], [2.0, 2.0, 0.5]])
    C = np.array([[0.0, 0.1, 0.05], [1.0, 1.0, -0.1], [2.0, 2.0, 0.5]])   # last: A == C
    c = terrain_contacts(ground, A, C, 0.5, distance=(0.0, 0.5), up=(0, 0, 2.0))
    assert c.hit.tolist() == [True, False, True]          # the second meets the ground from below
    np.testing.assert_allclose(c.normal[[0, 2]], [[0, 0, 1], [0, 0, 1]], atol=1e-6)
    np.testing.assert_array_equal(c.normal[1], [0, 0, 1])
    assert c.influence[1] == 0.0 and c.influence[0] > 0.0
    assert not terrain_contacts(ground, A, C, 0.5, distance=(0.0, 0.5)).hit.any()
    hf = Terrain.from_heightfield(np.zeros((4, 4), F), 1.0)
    for bad in ((0, 0, 1), (0, -1, 0), (1, -0.1, 0)):
        with pytest.raises(ValueError, match="up"):
            terrain_contacts(hf, A, C, 0.5, up=bad)
    Ay = np.array([[1.0, 0.5, 1.0], [2.0, 0.3, 2.0]])          # Y-up feet over the heightfield
    Cy = np.array([[1.0, 0.05, 1.1], [2.0, 0.3, 2.0]])
    assert terrain_contacts(hf, Ay, Cy, 0.5, up=(0.2, 1, 0)).hit.all()   # tilted, +y: fine
    for bad, err in (((0, 0, 0), ValueError), ((0, np.nan, 1), ValueError), ("up", TypeError)):
        with pytest.raises(err, match="up"):
            terrain_contacts(ground, A, C, 0.5, up=bad)


def test_terrain_flow_checks_terrain_and_names_contacts_buffers_and_their_overlaps():
    """Found by a review: ``contacts`` buffers sharing memory with a ``strength`` or ``limit``
    array were not refused (the contact step overwrote the caller's strength, and the
    alignment read it), their wrong dtype was reported as ``out.point``, and a terrain that
    is not one raised an AttributeError."""
    t = Terrain.from_heightfield(np.zeros((8, 8), F), 0.5)
    n = 3
    p = np.tile(np.array([1.5, 0.5, 1.5], F), (n, 1))
    b = np.tile(np.array([1.5, 0.05, 1.5], F), (n, 1))
    rot = np.tile(np.array([0.1, 0.0, 0.0, 1.0], F) / np.float32(np.sqrt(1.01)), (n, 1))
    up = np.array([0.0, 1.0, 0.0], F)
    for name in ("strength", "limit"):
        shared = np.full(n, 0.5, F)
        c = (np.empty((n, 3), F), np.empty((n, 3), F), np.empty(n, bool), shared)
        r0 = rot.copy()
        with pytest.raises(ValueError, match=f"contacts.influence: shares memory with {name}"):
            align_bones_to_terrain(t, r0, up, p, b, 0.45, contacts=c, **{name: shared})
        assert (shared == 0.5).all() and np.array_equal(r0, rot)
    c64 = (np.empty((n, 3)), np.empty((n, 3)), np.empty(n, bool), np.empty(n))
    with pytest.raises(TypeError, match="contacts.point: expected float32"):
        align_bones_to_terrain(t, rot.copy(), up, p, b, 0.45, contacts=c64)
    for bad in (None, "ground"):
        with pytest.raises(TypeError, match="terrain: expected a meep_ik.Terrain"):
            align_bones_to_terrain(bad, rot.copy(), up, p, b, 0.45)
        with pytest.raises(TypeError, match="terrain: expected a meep_ik.Terrain"):
            terrain_contacts(bad, p, b, 0.45)


def test_aliasing_and_read_only_errors_name_what_the_caller_passed():
    """In place (no ``out``), a read-only or aliased ``rotations`` was reported as ``out``;
    and align_bones_to_terrain took rotations sharing memory with the contact step's
    positions, which the rotations then overwrote (found by a review)."""
    r = np.array([[0, 0, 0, 1]], F)
    r.flags.writeable = False
    with pytest.raises(ValueError, match="^rotations: .*read-only"):
        align_bones(r, np.array([0, 1, 0], F), np.ones((1, 3), F))
    q = np.array([[0, 0, 0, 1]], F)
    with pytest.raises(ValueError, match="^rotations: shares memory with axes"):
        align_bones(q, q[:, :3].reshape(1, 3), np.ones((1, 3), F))
    t = Terrain.from_heightfield(np.zeros((4, 4), F), 1.0)
    buf = np.zeros(21, F)
    rot = buf[:12].reshape(3, 4)
    pv = buf[9:18].reshape(3, 3)
    rot[:] = [0.1, 0, 0, 0.995]
    pv[:] = [[1, 0.6, 1], [1.2, 0.6, 1.5], [2, 0.6, 0.5]]
    bp = (pv - np.array([0, 0.55, 0], F)).astype(F)
    before = buf.copy()
    with pytest.raises(ValueError, match="rotations: shares memory with parent_positions"):
        align_bones_to_terrain(t, rot, np.array([0, 1, 0], F), pv, bp, 0.55)
    assert np.array_equal(buf, before)
