"""Crowd: struct-of-arrays characters of one rig, foot IK solved a whole frame at a time.

Checked against the pure-Python reference frame (``meep_ik.reference.crowd``), against the
per-entity ECS (``meep_ik.ecs``), and against itself (one vs many, parallel vs serial,
heightfield vs mesh ground, add / remove, out of view, no drift, no allocation per frame).
"""
import math
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from meep_ik import Terrain
from meep_ik import crowd as _crowd
from meep_ik.ecs import (
    IKConstraint,
    InverseKinematics,
    InverseKinematicsSystem,
    Mesh,
    OneBoneSurfaceAlignmentSolver,
    Pose,
    SolverRegistry,
    TwoBoneInverseKinematicsSolver,
    World,
)
from meep_ik.reference.crowd import crowd_frame
from meep_ik.skeleton import BoneMapping, Skeleton, humanoid_skeleton

F = np.float32
SK = humanoid_skeleton()
N = len(SK)
ANKLE = 0.06                   # the humanoid's ankle height: the offset of both solvers
LEG_BONES = {name: SK.index(name) for name in
             ("LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot")}
THIGHS_SHINS = [LEG_BONES[b] for b in ("LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg")]
FEET = [LEG_BONES["LeftFoot"], LEG_BONES["RightFoot"]]
PARAM_FIELDS = ("offset", "distance_min", "distance_max", "strength", "limit")


def Crowd(*args, **kw):
    """Meep's frame (no terrain adaptation): what the reference and the ECS compute
    (``tests/test_adaptation.py`` covers the adapted frame)."""
    kw.setdefault("adaptation", None)
    return _crowd.Crowd(*args, **kw)


# ------------------------------------------------------------------ ground

def _grid(nx=48, spacing=0.25):
    x = np.arange(nx)[:, None] * spacing + 0.0 * np.arange(nx)[None, :]
    z = np.arange(nx)[None, :] * spacing + 0.0 * np.arange(nx)[:, None]
    return x, z, spacing


def slope_heights():
    """A constant slope rising along +x (11 degrees): planar ground."""
    x, _, sp = _grid()
    return (0.2 * x).astype(F), sp


def bumpy_heights():
    """Rolling hills on a gentle slope: uneven ground."""
    x, z, sp = _grid()
    return (0.1 * x + 0.15 * np.sin(1.3 * x) * np.cos(0.9 * z)).astype(F), sp


def flat_heights():
    x, _, sp = _grid()
    return (0.0 * x + 0.25).astype(F), sp


def heightfield(kind):
    h, sp = {"slope": slope_heights, "bumpy": bumpy_heights, "flat": flat_heights}[kind]()
    return Terrain.from_heightfield(h, sp)


SLOPE = heightfield("slope")
BUMPY = heightfield("bumpy")
FLAT = heightfield("flat")


def ground_y(terrain, x, z):
    n = len(x)
    hits = terrain.raycast(np.c_[x, np.full(n, 100.0), z], np.tile([0.0, -1.0, 0.0], (n, 1)))
    assert hits.hit.all()
    return hits.point[:, 1]


# ------------------------------------------------------------------ scenes

def small_rotations(rng, shape, sigma):
    """Unit float32 quaternions (x, y, z, w) of random small rotations (angle ~ sigma)."""
    v = rng.normal(scale=sigma, size=shape + (3,))
    ang = np.linalg.norm(v, axis=-1, keepdims=True)
    axis = v / np.where(ang > 0, ang, 1.0)
    q = np.concatenate([axis * np.sin(ang / 2), np.cos(ang / 2)], axis=-1)
    return q.astype(F)


def scene(rng, m, terrain, sigma=0.08, hover=0.12):
    """Per-character inputs: animated pose near rest, root on the ground with random yaw.

    The root's y is the ground height under it plus a uniform ``[-hover, hover]``, so the
    ankles (6 cm above the root's y at rest) sit within the 2BIK window (0.3 of the limb)."""
    x = rng.uniform(2.0, 9.5, m)
    z = rng.uniform(2.0, 9.5, m)
    y = ground_y(terrain, x, z) + rng.uniform(-hover, hover, m)
    yaw = rng.uniform(-math.pi, math.pi, m)
    root_r = np.c_[np.zeros(m), np.sin(yaw / 2), np.zeros(m), np.cos(yaw / 2)]
    root_r /= np.linalg.norm(root_r, axis=1, keepdims=True)
    lr = small_rotations(rng, (m, N), sigma)
    lp = np.broadcast_to(SK.rest_positions, (m, N, 3)).astype(F)
    lp = lp + rng.normal(scale=0.002, size=lp.shape).astype(F)     # a little stretch
    return dict(animated_positions=lp, animated_rotations=lr, root_positions=np.c_[x, y, z],
                root_rotations=root_r)


def readme_params(crowd):
    """The README's ECS constraints: offset 0.06, distance (0, 0.3), both solvers."""
    for table in (crowd.two_bone, crowd.one_bone):
        table.offset = ANKLE
        table.distance_max = 0.3


def make_crowd(terrain, m, seed=0, parallel=False, **kw):
    rng = np.random.default_rng(seed)
    c = Crowd(SK, m, terrain=terrain, parallel=parallel)
    readme_params(c)
    for k, v in scene(rng, m, terrain if terrain is not None else FLAT, **kw).items():
        setattr(c, k, v)
    return c


def copy_rows(src, dst, rows):
    """Every input table of ``src`` rows ``rows`` into ``dst`` (as many rows)."""
    for name in ("animated_positions", "animated_rotations", "root_positions",
                 "root_rotations", "in_view"):
        getattr(dst, name)[:] = getattr(src, name)[rows]
    for s, d in ((src.two_bone, dst.two_bone), (src.one_bone, dst.one_bone)):
        for f in PARAM_FIELDS:
            getattr(d, f)[:] = getattr(s, f)[rows]
    dst.one_bone.axis[:] = src.one_bone.axis[rows]
    dst.one_bone.default_axis[:] = src.one_bone.default_axis[rows]


def snapshot(c):
    """A copy of every table and result of ``c``."""
    out = {name: getattr(c, name).copy() for name in (
        "animated_positions", "animated_rotations", "root_positions", "root_rotations",
        "in_view", "pose_positions", "pose_rotations")}
    for tname, table in (("two_bone", c.two_bone), ("one_bone", c.one_bone)):
        for f in PARAM_FIELDS:
            out[f"{tname}.{f}"] = getattr(table, f).copy()
    out["one_bone.axis"] = c.one_bone.axis.copy()
    out["one_bone.default_axis"] = c.one_bone.default_axis.copy()
    for f, a in zip(c.results._fields, c.results):
        out[f"results.{f}"] = a.copy()
    return out


def assert_same_bits(a, b, what=""):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype, (what, k)
        assert a[k].tobytes() == b[k].tobytes(), f"{what}: {k} differs"


def rotation_error(q, r):
    """Per rotation: max abs component difference, q and -q counted equal."""
    q, r = np.asarray(q, np.float64), np.asarray(r, np.float64)
    return np.minimum(np.abs(q - r).max(-1), np.abs(q + r).max(-1))


def quat_angle(q, r):
    q, r = np.asarray(q, np.float64), np.asarray(r, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    d = np.clip(np.abs((q * r).sum(-1)), 0.0, 1.0)
    return 2.0 * np.arccos(d)


def rotate(q, v):
    """Rotate (..., 3) v by unit (..., 4) q (x, y, z, w)."""
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


# ------------------------------------------------------------------ the reference

@pytest.mark.parametrize("kind", ["slope", "bumpy"])
@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_crowd_equals_reference_frame(kind, seed):
    """The njit frame against the pure-Python one, leg by leg: rotations within 1e-5 (as
    rotations), the same written flags, contacts and weights."""
    terrain = heightfield(kind)
    c = make_crowd(terrain, 8, seed)
    c.update(1 / 60)
    ref = crowd_frame(c)
    res = c.results
    assert res.two_bone_written.sum() >= 14            # most of the 16 legs do IK
    assert res.one_bone_written.sum() >= 8
    np.testing.assert_array_equal(res.hit, ref.hit)
    np.testing.assert_array_equal(res.two_bone_written, ref.two_bone_written)
    np.testing.assert_array_equal(res.one_bone_written, ref.one_bone_written)
    np.testing.assert_allclose(res.point, ref.point, atol=1e-9)
    np.testing.assert_allclose(res.normal, ref.normal, atol=1e-9)
    np.testing.assert_allclose(res.two_bone_weight, ref.two_bone_weight, atol=1e-6)
    np.testing.assert_allclose(res.one_bone_weight, ref.one_bone_weight, atol=1e-5)
    np.testing.assert_allclose(res.two_bone_influence, ref.two_bone_influence, atol=1e-9)
    np.testing.assert_allclose(res.one_bone_influence, ref.one_bone_influence, atol=1e-5)
    assert rotation_error(c.pose_rotations, ref.rotations).max() <= 1e-5
    np.testing.assert_array_equal(c.pose_positions, ref.positions.astype(F))
    # the IK really moved the legs: the output is not the animated pose there
    moved = quat_angle(c.pose_rotations, c.animated_rotations)
    assert (moved[:, THIGHS_SHINS].max(axis=1) > 1e-3).mean() >= 0.5


def random_parameters(c, rng):
    """Per character and leg: offsets, windows, strengths (a third at 1), limits (half of
    them small, so they bind), explicit 1BSA axes for ~40% of the legs."""
    shape = (len(c), len(c.legs))
    for t in (c.two_bone, c.one_bone):
        t.offset = rng.uniform(0.0, 0.1, shape)
        lo = rng.uniform(0.0, 0.1, shape)
        t.distance_min = lo
        t.distance_max = lo + rng.uniform(0.0, 0.4, shape)
        t.strength = np.where(rng.random(shape) < 0.3, 1.0, rng.uniform(0.0, 1.0, shape))
        t.limit = np.where(rng.random(shape) < 0.5, rng.uniform(0.0, 0.3, shape),
                           rng.uniform(0.0, 4.0, shape))
    c.one_bone.default_axis = rng.random(shape) >= 0.4
    c.one_bone.axis = rng.normal(size=shape + (3,)).astype(F)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), bumpy=st.booleans())
def test_crowd_equals_reference_with_random_parameters(seed, bumpy):
    """Random parameter tables, eps and soften, animated rotations off unit length (a
    lerp-blended clip; one zero: identity): still the reference, flags included."""
    rng = np.random.default_rng(seed)
    terrain = BUMPY if bumpy else SLOPE
    c = Crowd(SK, 8, terrain=terrain, eps=rng.uniform(0.0, 0.01),
              soften=rng.uniform(0.0, 0.3))
    for k, v in scene(rng, 8, terrain, sigma=0.15).items():
        setattr(c, k, v)
    random_parameters(c, rng)
    c.animated_rotations = c.animated_rotations * rng.uniform(0.9, 1.1, (8, N, 1)).astype(F)
    c.animated_rotations[0, LEG_BONES["LeftLeg"]] = 0.0
    c.update()
    ref = crowd_frame(c)
    res = c.results
    for f in ("hit", "two_bone_written", "two_bone_clamped", "one_bone_written"):
        np.testing.assert_array_equal(getattr(res, f), getattr(ref, f), err_msg=f)
    assert rotation_error(c.pose_rotations, ref.rotations).max() <= 1e-5
    # bones no leg writes keep the animated bits, unit or not
    others = [b for b in range(N) if b not in THIGHS_SHINS + FEET]
    assert c.pose_rotations[:, others].tobytes() == c.animated_rotations[:, others].tobytes()


def test_tilted_roots_and_up_axis_match_reference():
    """Roots pitched and rolled (model up off world up: the default 1BSA axis is turned with
    them), and a world up that is not +y."""
    rng = np.random.default_rng(4)
    for up in ((0.0, 1.0, 0.0), (0.15, 1.0, 0.05)):
        c = Crowd(SK, 10, terrain=BUMPY, up=up)
        readme_params(c)
        for k, v in scene(rng, 10, BUMPY).items():
            setattr(c, k, v)
        tilt = small_rotations(rng, (10,), 0.15).astype(np.float64)
        q = c.root_rotations.copy()
        tv, tw, qv, qw = tilt[:, :3], tilt[:, 3:], q[:, :3], q[:, 3:]
        prod = np.c_[tw * qv + qw * tv + np.cross(tv, qv),
                     tw * qw - (tv * qv).sum(1, keepdims=True)]
        c.root_rotations = prod / np.linalg.norm(prod, axis=1, keepdims=True)
        c.update()
        ref = crowd_frame(c)
        assert c.results.two_bone_written.sum() >= 15 and c.results.one_bone_written.sum() >= 14
        np.testing.assert_array_equal(c.results.one_bone_written, ref.one_bone_written)
        assert rotation_error(c.pose_rotations, ref.rotations).max() <= 1e-5


def test_far_from_the_origin():
    """The same scene 100 km from the world origin: the same poses (the solves are recentred
    on each hip before any float32 step) and the reference's."""
    h, sp = bumpy_heights()
    near = make_crowd(Terrain.from_heightfield(h, sp), 8, seed=22)
    shift = np.array([1e5, 50.0, -1e5])
    far = Crowd(SK, 8, terrain=Terrain.from_heightfield(h, sp, origin=shift))
    copy_rows(near, far, slice(None))
    far.root_positions += shift
    near.update()
    far.update()
    assert near.results.two_bone_written.sum() >= 14
    np.testing.assert_array_equal(far.results.two_bone_written, near.results.two_bone_written)
    assert rotation_error(far.pose_rotations, near.pose_rotations).max() <= 1e-5
    assert rotation_error(far.pose_rotations, crowd_frame(far).rotations).max() <= 1e-5


def test_reference_on_mesh_ground():
    """The reference frame on Embree ground (the same rays, traced by Embree) agrees too."""
    h, sp = bumpy_heights()
    mesh = Terrain.from_heightfield(h, sp, backend="embree")
    c = make_crowd(mesh, 10, seed=5)
    c.update()
    ref = crowd_frame(c)
    assert c.results.two_bone_written.sum() >= 15
    np.testing.assert_array_equal(c.results.two_bone_written, ref.two_bone_written)
    np.testing.assert_array_equal(c.results.one_bone_written, ref.one_bone_written)
    assert rotation_error(c.pose_rotations, ref.rotations).max() <= 1e-5


def test_one_bone_only_and_two_bone_only_legs_match_reference():
    """Legs with one solver: a 1BSA-only leg casts its contact from the knee, normalised by
    the shin; a 2BIK-only leg leaves the foot as animated."""
    c = Crowd(SK, 8, terrain=BUMPY, two_bone=[True, False], one_bone=[False, True])
    readme_params(c)
    rng = np.random.default_rng(11)
    for k, v in scene(rng, 8, BUMPY, hover=0.03).items():
        setattr(c, k, v)
    c.one_bone.distance_max = 0.5
    c.update()
    ref = crowd_frame(c)
    res = c.results
    assert not res.one_bone_written[:, 0].any() and not res.two_bone_written[:, 1].any()
    assert res.two_bone_written[:, 0].sum() >= 6 and res.one_bone_written[:, 1].sum() >= 6
    np.testing.assert_array_equal(res.two_bone_written, ref.two_bone_written)
    np.testing.assert_array_equal(res.one_bone_written, ref.one_bone_written)
    np.testing.assert_allclose(res.point, ref.point, atol=1e-9)
    np.testing.assert_allclose(res.two_bone_influence, ref.two_bone_influence, atol=1e-9)
    np.testing.assert_allclose(res.one_bone_influence[:, 1], ref.one_bone_influence[:, 1],
                               atol=1e-9)
    assert rotation_error(c.pose_rotations, ref.rotations).max() <= 1e-5
    # the untouched bones of each leg keep the animated bits
    lr, pr = c.animated_rotations, c.pose_rotations
    for b in (LEG_BONES["LeftFoot"], LEG_BONES["RightUpLeg"], LEG_BONES["RightLeg"]):
        np.testing.assert_array_equal(pr[:, b], lr[:, b])


def test_nearly_unit_root_rotation_acts_as_its_normalisation():
    c = make_crowd(BUMPY, 8, seed=3)
    c.update()
    unit_pose = c.pose_rotations.copy()
    unit_point = c.results.point.copy()
    c.root_rotations = c.root_rotations * (1.0 + 8e-4)        # accepted: within 1e-3
    c.update()
    assert rotation_error(c.pose_rotations, unit_pose).max() <= 1e-5
    np.testing.assert_allclose(c.results.point, unit_point, atol=1e-5)


# ------------------------------------------------------------------ the ECS

class _RegistryTwoBone(TwoBoneInverseKinematicsSolver):
    """The built-in 2BIK as a subclass: the IK system then solves entity by entity through
    the registry (its per-entity batch path), not on crowd tables."""


class _RegistryOneBone(OneBoneSurfaceAlignmentSolver):
    """The built-in 1BSA likewise (its own contact, cast from the knee)."""


def ecs_world(c, terrain, registry=None):
    """The ECS scene of crowd ``c``: one entity per character, 2BIK + 1BSA per foot with the
    README's constraints; the crowd's root rotations are set to the meshes' (which the
    Mesh stores normalised), so both run on the same bits."""
    world = World(terrain=terrain)
    system = world.add_system(InverseKinematicsSystem(registry=registry))
    meshes = []
    for i in range(len(c)):
        ik = InverseKinematics([IKConstraint(f"foot-{side}", solver, offset=ANKLE,
                                             distance=(0.0, 0.3), registry=registry)
                                for side in ("left", "right") for solver in ("2BIK", "1BSA")],
                               registry=registry)
        mesh = Mesh(SK, Pose(c.animated_positions[i].copy(), c.animated_rotations[i].copy()),
                    position=c.root_positions[i], rotation=c.root_rotations[i])
        c.root_rotations[i] = mesh.rotation
        world.create_entity(mesh, ik)
        meshes.append(mesh)
    return world, system, meshes


def _registry_path():
    reg = SolverRegistry()
    reg.register("2BIK", _RegistryTwoBone(), order=0)
    reg.register("1BSA", _RegistryOneBone(), order=10)
    return reg


@pytest.mark.parametrize("path", ["default", "registry"])
@pytest.mark.parametrize("kind", ["slope", "flat", "bumpy"])
def test_crowd_equals_ecs(kind, path):
    """Crowd == the per-entity ECS for the same scene: the 2BIK-written bones (thighs,
    shins) bit for bit on any ground, with the same written flags and weights; the feet
    (1BSA) within 1e-6 on planar ground (a constant slope, flat ground); every other bone
    the animated one.  ``path``: the ECS with its default solvers (which may run on crowd
    tables internally) and with subclasses of them (which the system solves through the
    registry, entity rows batched per solver, as before crowd tables).

    On uneven ground the feet may differ (up to ~1e-2 here): the ECS's own 1BSA runs its own
    contact step (ray 1 from the moved knee toward the foot, normalised by the shin), while
    the crowd shares one contact per leg (cast from the hip for 2BIK) between both solvers,
    so the surface point and normal the foot is aligned to can be another point of the
    ground.  On a plane every contact has the same normal and plane, hence the same foot.
    """
    terrain = heightfield(kind)
    c = make_crowd(terrain, 12, seed=21 if kind != "bumpy" else 1)
    world, system, meshes = ecs_world(c, terrain, _registry_path() if path == "registry"
                                      else None)
    c.update(1 / 60)
    world.update(1 / 60)
    res = c.results
    assert res.two_bone_written.sum() >= 22 and res.one_bone_written.sum() >= 20
    # report rows: queue order = entities in creation order, left then right
    rep2, rep1 = system.frame.reports["2BIK"], system.frame.reports["1BSA"]
    np.testing.assert_array_equal(rep2.written.reshape(12, 2), res.two_bone_written)
    assert rep2.weight.reshape(12, 2).tobytes() == res.two_bone_weight.tobytes()
    np.testing.assert_array_equal(rep1.written.reshape(12, 2), res.one_bone_written)
    ecs_r = np.stack([m.pose.local_rotations for m in meshes])
    ecs_p = np.stack([m.pose.local_positions for m in meshes])
    assert c.pose_rotations[:, THIGHS_SHINS].tobytes() == ecs_r[:, THIGHS_SHINS].tobytes()
    assert c.pose_positions.tobytes() == ecs_p.tobytes()
    others = [b for b in range(N) if b not in THIGHS_SHINS + FEET]
    assert c.pose_rotations[:, others].tobytes() == ecs_r[:, others].tobytes()
    err = rotation_error(c.pose_rotations[:, FEET], ecs_r[:, FEET])
    if kind in ("slope", "flat"):
        assert err.max() <= 1e-6
    else:
        assert err.max() <= 0.05           # the same foot, aligned to nearby ground


# ------------------------------------------------------------------ self-consistency

def test_crowd_of_one_equals_row_of_many():
    big = make_crowd(BUMPY, 24, seed=7)
    big.two_bone.limit[3] = 0.05                          # some per-row parameters
    big.one_bone.strength[5] = 0.5
    big.one_bone.default_axis[6, 1] = False
    big.one_bone.axis[6, 1] = (0.1, 1.0, 0.2)
    big.update()
    assert big.results.two_bone_written.mean() >= 0.75
    for i in range(len(big)):
        one = Crowd(SK, 1, terrain=BUMPY)
        copy_rows(big, one, [i])
        one.update()
        assert one.pose_rotations.tobytes() == big.pose_rotations[i:i + 1].tobytes(), i
        assert one.pose_positions.tobytes() == big.pose_positions[i:i + 1].tobytes(), i
        for f, a, b in zip(big.results._fields, one.results, big.results):
            assert a.tobytes() == b[i:i + 1].tobytes(), (i, f)


def test_parallel_equals_serial_over_chunks():
    """700 characters: three 256-character chunks, spread over numba's threads."""
    serial = make_crowd(BUMPY, 700, seed=8, parallel=False)
    par = Crowd(SK, 700, terrain=BUMPY, parallel=True)
    copy_rows(serial, par, slice(None))
    par.in_view[::7] = False
    serial.in_view[::7] = False
    serial.update()
    par.update()
    assert serial.results.two_bone_written.mean() >= 0.7
    assert_same_bits(snapshot(serial), snapshot(par), "parallel vs serial")


def test_heightfield_vs_mesh_ground():
    """The same ground as a height grid, the grid traced by Embree, and its triangles as a
    mesh: the same contacts and poses up to the backends' ray precision."""
    h, sp = bumpy_heights()
    hf = Terrain.from_heightfield(h, sp)
    grid_embree = Terrain.from_heightfield(h, sp, backend="embree")
    mesh = Terrain.from_mesh(hf.vertices, hf.faces)
    assert mesh.backend == "embree"
    base = make_crowd(hf, 40, seed=9)
    base.update()
    assert base.results.two_bone_written.mean() >= 0.75
    for ground in (grid_embree, mesh):
        c = Crowd(SK, 40, terrain=ground)
        copy_rows(base, c, slice(None))
        c.update()
        np.testing.assert_array_equal(c.results.hit, base.results.hit)
        np.testing.assert_array_equal(c.results.two_bone_written, base.results.two_bone_written)
        np.testing.assert_array_equal(c.results.one_bone_written, base.results.one_bone_written)
        np.testing.assert_allclose(c.results.point, base.results.point, atol=1e-4)
        assert rotation_error(c.pose_rotations, base.pose_rotations).max() <= 1e-4


def test_mesh_ground_in_several_embree_chunks(monkeypatch):
    """On mesh ground the frame runs chunk by chunk (EMBREE_CHUNK characters): the same bits
    as one chunk."""
    import meep_ik.crowd as crowd_mod

    h, sp = bumpy_heights()
    mesh = Terrain.from_heightfield(h, sp, backend="embree")
    a = make_crowd(mesh, 30, seed=10)
    b = Crowd(SK, 30, terrain=mesh)
    copy_rows(a, b, slice(None))
    a.update()
    monkeypatch.setattr(crowd_mod, "EMBREE_CHUNK", 7)
    b.update()
    assert_same_bits(snapshot(a), snapshot(b), "embree chunks")


def test_out_of_view_untouched():
    c = make_crowd(BUMPY, 12, seed=12)
    c.update()
    before = snapshot(c)
    hidden = np.zeros(12, np.bool_)
    hidden[[1, 4, 5, 11]] = True
    # new animation for everyone, garbage in the hidden characters' output poses
    rng = np.random.default_rng(1)
    c.animated_rotations = small_rotations(rng, (12, N), 0.08)
    c.pose_rotations[hidden] = 7.0
    c.pose_positions[hidden] = -3.0
    hidden_pose_r = c.pose_rotations[hidden].copy()
    hidden_pose_p = c.pose_positions[hidden].copy()
    animated = c.animated_rotations.copy()
    c.in_view = ~hidden
    c.update()
    assert c.pose_rotations[hidden].tobytes() == hidden_pose_r.tobytes()
    assert c.pose_positions[hidden].tobytes() == hidden_pose_p.tobytes()
    assert c.animated_rotations.tobytes() == animated.tobytes()
    for f, a in zip(c.results._fields, c.results):     # results rows of hidden ones: older
        assert a[hidden].tobytes() == before[f"results.{f}"][hidden].tobytes(), f
    # the others are solved as they would be with everyone in view
    all_view = Crowd(SK, 12, terrain=BUMPY)
    copy_rows(c, all_view, slice(None))
    all_view.in_view = True
    all_view.update()
    assert all_view.results.two_bone_written[~hidden].sum() >= 12
    assert c.pose_rotations[~hidden].tobytes() == all_view.pose_rotations[~hidden].tobytes()
    for f, a, b in zip(c.results._fields, c.results, all_view.results):
        assert a[~hidden].tobytes() == b[~hidden].tobytes(), f
    # a hidden character's bad input is not even read
    c.animated_rotations[4, LEG_BONES["LeftLeg"]] = np.nan
    c.update()


def test_no_drift():
    c = make_crowd(BUMPY, 10, seed=13)
    c.update(1 / 60)
    first = snapshot(c)
    c.update(1 / 60)
    assert_same_bits(first, snapshot(c), "second update")
    c.pose_rotations[:] = 0.5                  # the output is rewritten, never read
    c.pose_positions[:] = 9.0
    c.update(1 / 60)
    assert_same_bits(first, snapshot(c), "update over a scribbled pose")


def _traced_peaks(c, frames=6):
    """Per steady frame: the traced peak above what was allocated before it; and what is
    still allocated after all the frames."""
    c.update()                                  # warm-up: scratch, compilation
    peaks = []
    tracemalloc.start()
    try:
        start, _ = tracemalloc.get_traced_memory()
        for _ in range(frames):
            base, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            c.update(1 / 60)
            peaks.append(tracemalloc.get_traced_memory()[1] - base)
        left = tracemalloc.get_traced_memory()[0] - start
    finally:
        tracemalloc.stop()
    return peaks, left


@pytest.mark.parametrize("parallel", [False, True])
def test_no_allocation_per_steady_frame(parallel):
    """A steady frame on a height grid allocates nothing that grows with the crowd.

    tracemalloc sees numpy's allocations (not numba's own, which is fine: the kernels
    allocate nothing either).  A frame's traced peak is numba's dispatch of the kernel calls
    (~30 kB of short-lived Python objects, the same for any crowd; ~25 kB more in some
    parallel frames of several chunks, whatever their number), alike for 40 and 3,000
    characters: one (3000,) float64 array more per frame would add 24 kB to every frame of
    the big crowd, one of its pose tables 1 MB."""
    small = make_crowd(BUMPY, 40, seed=14, parallel=parallel)
    big = make_crowd(BUMPY, 3000, seed=15, parallel=parallel)
    peaks_small, left_small = _traced_peaks(small)
    peaks_big, left_big = _traced_peaks(big)
    assert big.results.two_bone_written.mean() >= 0.7
    assert max(peaks_small) <= 98_304 and max(peaks_big) <= 98_304, (peaks_small, peaks_big)
    assert abs(min(peaks_big) - min(peaks_small)) <= 8192, (peaks_small, peaks_big)
    assert left_small <= 16_384 and left_big <= 16_384, (left_small, left_big)


def test_add_and_remove_characters():
    c = make_crowd(BUMPY, 9, seed=16)
    c.two_bone.strength[2] = 0.7
    c.one_bone.limit[3] = 0.1
    c.one_bone.default_axis[5, 0] = False
    c.one_bone.axis[5, 0] = (0.0, 1.0, 0.3)
    c.in_view[6] = False
    c.update()
    before = snapshot(c)
    gone = [1, 4, 8]
    keep = [i for i in range(9) if i not in gone]
    c.remove(gone)
    assert len(c) == 6
    kept = {k: v[keep] for k, v in before.items()}
    assert_same_bits(kept, snapshot(c), "after remove")
    c.update()
    assert_equals_fresh_crowd(c)
    with pytest.raises(ValueError, match="indices"):
        c.remove([6])
    assert len(c) == 6

    # add: the new rows get the defaults, the old ones keep everything (storage grows)
    mid = snapshot(c)
    idx = c.add(20)
    np.testing.assert_array_equal(idx, np.arange(6, 26))
    now = snapshot(c)
    assert_same_bits(mid, {k: v[:6] for k, v in now.items()}, "after add")
    np.testing.assert_array_equal(c.animated_rotations[6:],
                                  np.broadcast_to(SK.rest_rotations, (20, N, 4)))
    np.testing.assert_array_equal(c.root_rotations[6:], np.tile([0.0, 0, 0, 1], (20, 1)))
    assert c.in_view[6:].all() and c.one_bone.default_axis[6:].all()
    np.testing.assert_array_equal(c.two_bone.distance_max[6:], 0.1)
    np.testing.assert_array_equal(c.two_bone.limit[6:], 0.9 * math.pi)
    rng = np.random.default_rng(2)
    for k, v in scene(rng, 20, BUMPY).items():
        getattr(c, k)[6:] = v
    for table in (c.two_bone, c.one_bone):
        table.offset[6:] = ANKLE
        table.distance_max[6:] = 0.3
    c.update()
    assert c.results.two_bone_written[6:].mean() >= 0.7
    assert_equals_fresh_crowd(c)

    # remove by a bool mask
    mask = np.zeros(len(c), np.bool_)
    mask[::3] = True
    rows = snapshot(c)
    c.remove(mask)
    assert_same_bits({k: v[~mask] for k, v in rows.items()}, snapshot(c), "after mask remove")
    c.update()
    assert_equals_fresh_crowd(c)


def assert_equals_fresh_crowd(c):
    """``c``'s last frame == that of a new crowd given the same rows (out-of-view rows:
    their old output, which neither frame touches)."""
    fresh = Crowd(SK, len(c), terrain=c.terrain)
    copy_rows(c, fresh, slice(None))
    hidden = ~c.in_view
    fresh.pose_rotations[hidden] = c.pose_rotations[hidden]
    fresh.pose_positions[hidden] = c.pose_positions[hidden]
    fresh.update()
    assert c.pose_rotations.tobytes() == fresh.pose_rotations.tobytes()
    assert c.pose_positions.tobytes() == fresh.pose_positions.tobytes()
    for f, a, b in zip(c.results._fields, c.results, fresh.results):
        assert a[~hidden].tobytes() == b[~hidden].tobytes(), f


def test_parameter_edits_take_effect_next_frame():
    c = make_crowd(SLOPE, 6, seed=17, hover=0.08)
    c.update()
    first = c.pose_rotations.copy()
    assert c.results.two_bone_written.all() and c.results.one_bone_written.all()
    lr = c.animated_rotations
    thigh, shin, foot = (LEG_BONES[b] for b in ("LeftUpLeg", "LeftLeg", "LeftFoot"))
    # strength 0 on both solvers of character 2's left leg: that leg is the animated pose
    c.two_bone.strength[2, 0] = 0.0
    c.one_bone.strength[2, 0] = 0.0
    # strength 0 on 2BIK only of character 3's left leg: the foot is still aligned
    c.two_bone.strength[3, 0] = 0.0
    c.update()
    pr, res = c.pose_rotations, c.results
    for b in (thigh, shin, foot):
        assert pr[2, b].tobytes() == lr[2, b].tobytes()
    assert not res.two_bone_written[2, 0] and not res.one_bone_written[2, 0]
    assert res.two_bone_written[2, 1] and res.one_bone_written[2, 1]
    assert pr[2, FEET[1]].tobytes() == first[2, FEET[1]].tobytes()   # the other leg: as before
    for b in (thigh, shin):
        assert pr[3, b].tobytes() == lr[3, b].tobytes()
    assert res.one_bone_written[3, 0] and quat_angle(pr[3, foot], lr[3, foot]) > 1e-3

    # an explicit axis: the foot's local +Z (its toes) turned onto the ground normal
    c.one_bone.default_axis[4, 0] = False
    c.one_bone.axis[4, 0] = (0.0, 0.0, 2.0)                  # any length
    c.one_bone.distance_min[4, 0] = 0.2                      # full influence
    c.one_bone.limit[4, 0] = math.pi
    c.update()
    assert c.results.one_bone_weight[4, 0] == 1.0
    wp, wr = SK.forward_kinematics(c.pose_positions[4], c.pose_rotations[4],
                                   c.root_positions[4], c.root_rotations[4], dtype=np.float64)
    toes = rotate(wr[foot], np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(toes, c.results.normal[4, 0], atol=1e-5)
    ref = crowd_frame(c)
    assert rotation_error(c.pose_rotations, ref.rotations).max() <= 1e-5
    # and back to the default axis: the first frame's foot again
    c.one_bone.default_axis[4, 0] = True
    c.update()
    assert c.pose_rotations[4, foot].tobytes() != lr[4, foot].tobytes()
    c.one_bone.distance_min[4, 0] = 0.0
    c.one_bone.limit[4, 0] = 0.9 * math.pi
    c.update()
    assert c.pose_rotations[4].tobytes() == first[4].tobytes()

    # a small 2BIK limit: every written thigh / shin change cut to it, flagged clamped
    c.two_bone.limit = 0.01
    c.update()
    res = c.results
    assert res.two_bone_clamped[res.two_bone_written].mean() >= 0.5
    turn = quat_angle(c.pose_rotations[:, THIGHS_SHINS], lr[:, THIGHS_SHINS])
    assert turn.max() <= 0.01 + 1e-5
    assert rotation_error(c.pose_rotations, crowd_frame(c).rotations).max() <= 1e-5


# ------------------------------------------------------------------ errors

def _expect_error(c, match):
    before = snapshot(c)
    with pytest.raises(ValueError, match=match):
        c.update()
    after = snapshot(c)
    assert_same_bits(before, after, "after the error")     # nothing written


@pytest.mark.parametrize("case", ["nan_pose", "inf_position", "root_rotation", "root_position",
                                  "strength", "distance", "offset", "limit", "zero_axis",
                                  "nan_axis"])
def test_bad_input_raises_before_writing(case):
    c = make_crowd(BUMPY, 5, seed=18)
    c.update()
    # new animation for character 0, so a frame that wrote anything would change its pose
    c.animated_rotations[0] = small_rotations(np.random.default_rng(3), (N,), 0.2)
    i = 3
    if case == "nan_pose":
        c.animated_rotations[i, LEG_BONES["RightLeg"], 2] = np.nan
        match = r"character 3: animated pose: bone 18 \('RightLeg'\)"
    elif case == "inf_position":
        c.animated_positions[i, SK.index("Hips"), 1] = np.inf      # an ancestor the legs read
        match = r"character 3: animated pose: bone 0 \('Hips'\)"
    elif case == "root_rotation":
        c.root_rotations[i] = (0.0, 0.0, 0.0, 1.01)
        match = r"character 3: root_rotations: expected a unit quaternion"
    elif case == "root_position":
        c.root_positions[i, 0] = np.nan
        match = r"character 3: root_positions contains NaN"
    elif case == "strength":
        c.two_bone.strength[i, 1] = 1.5
        match = r"character 3, leg 1 \('foot-right'\), two_bone \(2BIK\): strength"
    elif case == "distance":
        c.one_bone.distance_min[i, 0] = -0.1
        match = r"character 3, leg 0 \('foot-left'\), one_bone \(1BSA\): distance_min"
    elif case == "offset":
        c.two_bone.offset[i, 0] = np.nan
        match = r"character 3, leg 0 .*two_bone.*offset"
    elif case == "limit":
        c.one_bone.limit[i, 1] = -1.0
        match = r"character 3, leg 1 .*one_bone.*limit"
    elif case == "zero_axis":
        c.one_bone.default_axis[i, 1] = False
        c.one_bone.axis[i, 1] = 0.0
        match = r"character 3, leg 1 \('foot-right'\), one_bone \(1BSA\): axis"
    else:
        c.one_bone.default_axis[i, 0] = False
        c.one_bone.axis[i, 0] = (0.0, np.nan, 1.0)
        match = r"character 3, leg 0 .*axis"
    _expect_error(c, match)


def test_bad_input_in_an_unread_bone_is_ignored():
    """Only the bones the legs read (the chains and their ancestors) are checked and used."""
    c = make_crowd(BUMPY, 4, seed=19)
    c.update()
    first = c.pose_rotations.copy()
    c.animated_rotations[1, SK.index("LeftHand")] = np.nan
    c.update()
    assert np.isnan(c.pose_rotations[1, SK.index("LeftHand")]).all()   # copied, not solved
    keep = [b for b in range(N) if b != SK.index("LeftHand")]
    assert c.pose_rotations[:, keep].tobytes() == first[:, keep].tobytes()


def test_bad_dt():
    c = make_crowd(BUMPY, 2)
    with pytest.raises((TypeError, ValueError), match="dt"):
        c.update(float("nan"))


def test_construction_errors():
    untagged = Skeleton(SK.names, SK.parents, SK.rest_positions, mapping=BoneMapping())
    with pytest.raises(ValueError, match="no bone tagged 'foot-left'"):
        Crowd(untagged)
    with pytest.raises(ValueError, match="legs"):
        Crowd(SK, legs=(99,))
    with pytest.raises(ValueError, match="legs"):
        Crowd(SK, legs=("hips",))                    # no thigh and shin above it
    with pytest.raises(ValueError, match="legs"):
        Crowd(SK, legs=("not-a-bone",))
    with pytest.raises(ValueError, match="legs"):
        Crowd(SK, legs=())
    for flag in (1, None, 0.5):
        with pytest.raises(TypeError, match="two_bone"):
            Crowd(SK, two_bone=flag)
        with pytest.raises(TypeError, match="one_bone"):
            Crowd(SK, one_bone=flag)
    with pytest.raises(ValueError, match="two_bone"):
        Crowd(SK, two_bone=[True])                   # one flag for two legs
    with pytest.raises(ValueError, match="one_bone"):
        Crowd(SK, one_bone=[True, 1])
    # one leg writes what the other reads: the foot (1BSA) above the toe's chain
    with pytest.raises(ValueError, match="writes a bone"):
        Crowd(SK, legs=("foot-left", "toe-left"))
    with pytest.raises(ValueError, match="writes a bone"):
        Crowd(SK, legs=("foot-left", "toe-left"), one_bone=False)   # the shin (2BIK)
    with pytest.raises(ValueError, match="writes a bone"):
        Crowd(SK, legs=("foot-left", "foot-left"))
    with pytest.raises(TypeError, match="skeleton"):
        Crowd("humanoid")
    with pytest.raises(TypeError, match="terrain"):
        Crowd(SK, terrain="ground")
    # independent legs are fine: both toes, or foot and toe on different sides
    Crowd(SK, legs=("toe-left", "toe-right"))
    Crowd(SK, legs=("foot-left", "toe-right"))


def test_legs_as_bone_indices():
    by_type = make_crowd(BUMPY, 6, seed=23)
    by_index = Crowd(SK, 6, legs=(FEET[0], FEET[1]), terrain=BUMPY)
    np.testing.assert_array_equal(by_index.leg_bones, by_type.leg_bones)
    np.testing.assert_array_equal(by_type.leg_bones, [[13, 14, 15], [17, 18, 19]])
    copy_rows(by_type, by_index, slice(None))
    by_type.update()
    by_index.update()
    assert by_type.pose_rotations.tobytes() == by_index.pose_rotations.tobytes()


def test_no_terrain_output_is_animated():
    c = make_crowd(None, 6, seed=20)
    c.pose_rotations[:] = 3.0
    c.update()
    assert c.pose_rotations.tobytes() == c.animated_rotations.tobytes()
    assert c.pose_positions.tobytes() == c.animated_positions.tobytes()
    ref = crowd_frame(c)
    np.testing.assert_array_equal(ref.rotations, c.animated_rotations.astype(np.float64))
    # a terrain taken away between frames
    d = make_crowd(BUMPY, 6, seed=20)
    d.update()
    assert d.results.two_bone_written.any()
    d.terrain = None
    d.update()
    assert d.pose_rotations.tobytes() == d.animated_rotations.tobytes()


def test_counts_are_checked():
    """A crowd size or an add count: TypeError for a non-int, ValueError for a negative one;
    nothing is added."""
    with pytest.raises(TypeError, match="count: expected an int"):
        Crowd(SK, 2.0)
    with pytest.raises(ValueError, match="count: expected an int >= 0, got -1"):
        Crowd(SK, -1)
    c = Crowd(SK, 3)
    with pytest.raises(TypeError, match="n: expected an int"):
        c.add(True)
    with pytest.raises(ValueError, match="n: expected an int >= 0, got -2"):
        c.add(-2)
    assert len(c) == 3
    assert c.add(0).size == 0 and len(c) == 3
