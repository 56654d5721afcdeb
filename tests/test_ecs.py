"""The ECS layer: constraints, solver registry, and InverseKinematicsSystem on crowds."""
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation as R

from meep_ik import Terrain
from meep_ik.ecs import (
    IKConstraint,
    IKSolver,
    InverseKinematics,
    InverseKinematicsSystem,
    Mesh,
    OneBoneSurfaceAlignmentSolver,
    Pose,
    SolveReport,
    SolverRegistry,
    TwoBoneInverseKinematicsSolver,
    World,
    clamp_rotation_delta,
    default_registry,
)
from meep_ik.skeleton import HumanoidBoneType, Skeleton, humanoid_skeleton

F = np.float32
SK = humanoid_skeleton()
ANKLE = 0.06                 # the humanoid's ankle height: the 2BIK / 1BSA offset
LEG = 0.88                   # its thigh + shin
CMU_BVH = "/usr/share/assimp/models/BVH/01_01.bvh"


# ------------------------------------------------------------------ helpers

def fk_scipy(mesh, pose=None):
    """Independent forward kinematics of a mesh's pose (scipy Rotations, bone by bone)."""
    sk = mesh.skeleton
    p = mesh.pose if pose is None else pose
    base_r = R.from_quat(np.asarray(mesh.rotation, np.float64))
    base_p = np.asarray(mesh.position, np.float64)
    wr, wp = [None] * len(sk), np.zeros((len(sk), 3))
    for i, par in enumerate(sk.parents):
        lr = R.from_quat(p.local_rotations[i].astype(np.float64))
        lp = p.local_positions[i].astype(np.float64)
        pr, pp = (base_r, base_p) if par < 0 else (wr[par], wp[par])
        wr[i] = pr * lr
        wp[i] = pp + pr.apply(lp)
    return wp, wr


def angle(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b)))


def hills(nx=48, spacing=0.25):
    x = np.arange(nx)[:, None] * spacing
    z = np.arange(nx)[None, :] * spacing
    h = 0.12 * x + 0.35 * np.sin(0.7 * x) * np.cos(0.5 * z)
    return Terrain.from_heightfield(h.astype(F), spacing)


def plane(slope_deg=15.0, nx=48, spacing=0.25, origin=(0.0, 0.0, 0.0)):
    """A tilted plane rising along +x through ``origin``: normal (-sin, cos, 0)."""
    x = np.arange(nx)[:, None] * spacing + 0 * np.arange(nx)[None, :]
    h = np.tan(np.radians(slope_deg)) * x
    return Terrain.from_heightfield(h.astype(F), spacing, origin=origin)


def dem():
    from matplotlib import cbook

    d = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(F)[:60, :60]
    return Terrain.from_heightfield((d - d.min()) * F(0.5 / 74.5), 0.5)


def ground_y(terrain, x, z):
    r = terrain.raycast(np.array([[x, 1e4, z]]), np.array([[0.0, -1.0, 0.0]]))
    assert r.hit[0]
    return float(r.point[0, 1])


def leg_pose(rng, sk=SK):
    """An animated pose: random knee bends and small foot turns on the rest pose."""
    pose = Pose.rest(sk)
    for side in ("left", "right"):
        t, s, f = (sk.bone_by_type(f"{b}-{side}") for b in ("thigh", "shin", "foot"))
        pose.local_rotations[t] = R.from_euler("x", rng.uniform(-0.3, 0.1)).as_quat()
        pose.local_rotations[s] = R.from_euler("x", rng.uniform(0.0, 0.5)).as_quat()
        pose.local_rotations[f] = R.from_euler("xz", rng.uniform(-0.3, 0.3, 2)).as_quat()
    return pose


def crowd_specs(terrain, n, seed, lo=2.0, hi=10.0, shift=(0.0, 0.0), **fields):
    """n entity specs (mesh kwargs, constraint fields): feet from ~0.25 m deep to hovering."""
    rng = np.random.default_rng(seed)
    specs = []
    for _ in range(n):
        x, z = rng.uniform(lo, hi, 2) + np.asarray(shift)
        y = ground_y(terrain, x, z) + rng.uniform(-0.25, 0.05)
        yaw = R.from_euler("y", rng.uniform(-np.pi, np.pi)).as_quat()
        specs.append(dict(position=(x, y, z), rotation=yaw, animated=leg_pose(rng)))
    f2 = {"offset": ANKLE, "distance": (0.0, 0.3), **fields}
    f1 = {"offset": ANKLE, "distance": (0.0, 0.3), **fields}
    return specs, f2, f1


def build(terrain, specs, f2, f1, registry=None, order=("2BIK", "1BSA"), in_view=None):
    world = World(terrain)
    system = world.add_system(InverseKinematicsSystem(registry=registry))
    meshes = []
    for i, s in enumerate(specs):
        ik = InverseKinematics(registry=registry)
        for side in ("left", "right"):
            for key in order:
                ik.add({"effector": f"foot-{side}", "solver": key, **(f2 if key == "2BIK" else f1)})
        mesh = Mesh(SK, s["animated"].copy(), position=s["position"], rotation=s["rotation"],
                    in_view=True if in_view is None else bool(in_view[i]))
        world.create_entity(mesh, ik)
        meshes.append(mesh)
    return world, system, meshes


def check_feet_on_ground(system, terrain, min_checked=10, normal_of=None):
    """Feet with full 2BIK weight that reached: FK (scipy) puts the ankle on the contact and
    ``offset`` above the ground along the normal; feet with full 1BSA weight: rest-up axis on
    the normal.  ``normal_of(point)``: an independent ground normal (default: a raycast)."""
    r2, r1 = system.frame.reports["2BIK"], system.frame.reports["1BSA"]
    checked = aligned = 0
    for i, p in enumerate(system.queues["2BIK"]):
        if r2.weight[i] < 1.0 or (r2.status[i] & 1):
            continue
        wp, _ = fk_scipy(p.mesh)
        foot = wp[p.bones[2] - p.base]
        assert np.linalg.norm(foot - r2.contacts.point[i]) < 1e-4 * LEG
        n = r2.contacts.normal[i].astype(np.float64) if normal_of is None else normal_of(foot)
        hit = terrain.raycast((foot + n)[None], (-n)[None])      # float64 rays
        assert hit.hit[0] and abs(hit.distance[0] - (1.0 + ANKLE)) < 1e-4 * LEG
        checked += 1
    for i, p in enumerate(system.queues["1BSA"]):
        if r1.weight[i] < 0.9999:
            continue
        wp, wr = fk_scipy(p.mesh)
        c = p.bones[1] - p.base
        up = wr[c].apply([0.0, 1.0, 0.0])            # the humanoid's feet: rest local up = +Y
        n = r1.contacts.normal[i] if normal_of is None else normal_of(wp[c])
        assert angle(up, n) <= 1e-4
        aligned += 1
    assert checked >= min_checked and aligned >= min_checked, (checked, aligned)
    return checked, aligned


# ------------------------------------------------------------------ add() and IKConstraint

def test_add_defaults_are_meeps():
    ik = InverseKinematics()
    c = ik.add({"effector": "foot-left"})
    assert ik.constraints == [c] and isinstance(c, IKConstraint)
    assert c.effector is HumanoidBoneType.FOOT_LEFT
    assert c.solver == "2BIK" and c.offset == 0.0 and c.distance == (0.0, 0.1)
    assert c.strength == 1.0 and c.limit == pytest.approx(0.9 * math.pi) and c.axis is None


def test_add_forms():
    ik = InverseKinematics()
    c = ik.add(effector=HumanoidBoneType.FOOT_RIGHT, solver="1BSA", offset=-0.02,
               distance=[0.1, 0.5], strength=0.25, limit=1, axis=(0, 0, 2))
    assert (c.solver, c.offset, c.distance, c.strength, c.limit) == ("1BSA", -0.02, (0.1, 0.5), 0.25, 1.0)
    np.testing.assert_array_equal(c.axis, np.array([0, 0, 1], F))
    # the seed page's distanceMin / distanceMax spelling
    d = ik.add({"effector": "foot-left", "distanceMin": 0.05, "distanceMax": 0.3})
    assert d.distance == (0.05, 0.3)
    assert ik.add({"effector": "foot-left", "distanceMax": 0.3}).distance == (0.0, 0.3)
    e = ik.add(IKConstraint("hand-left", offset=0.1))
    assert ik.constraints[-1] is e and len(ik) == 4
    assert ik.add(dict(d.as_dict())).as_dict() == d.as_dict()


@pytest.mark.parametrize("fields, exc, match", [
    ({}, ValueError, "'effector' is required"),
    ({"effector": "foot_left"}, ValueError, "effector: unknown humanoid bone type 'foot_left'"),
    ({"effector": 3}, TypeError, "effector: expected a HumanoidBoneType"),
    ({"effector": "foot-left", "solver": "FABRIK"}, ValueError,
     "solver: unknown solver key 'FABRIK'; registered keys are '2BIK', '1BSA'"),
    ({"effector": "foot-left", "solver": None}, TypeError, r"solver: expected a solver key \(str\)"),
    ({"effector": "foot-left", "offset": "5cm"}, TypeError, "offset: expected a number"),
    ({"effector": "foot-left", "offset": math.nan}, ValueError, "offset: expected a finite number"),
    ({"effector": "foot-left", "distance": 0.1}, TypeError, r"distance: expected a pair \(min, max\)"),
    ({"effector": "foot-left", "distance": (0.3, 0.1)}, ValueError, "distance: expected min <= max"),
    ({"effector": "foot-left", "distance": (-0.1, 0.1)}, ValueError, r"distance\[0\]: expected a number >= 0"),
    ({"effector": "foot-left", "distance": (0, 0.1), "distanceMax": 1}, ValueError, "either distance or"),
    ({"effector": "foot-left", "strength": 1.5}, ValueError, "strength: expected a number <= 1"),
    ({"effector": "foot-left", "strength": -0.1}, ValueError, "strength: expected a number >= 0"),
    ({"effector": "foot-left", "limit": -1}, ValueError, "limit: expected a number >= 0"),
    ({"effector": "foot-left", "limit": math.inf}, ValueError, "limit: expected a finite number"),
    ({"effector": "foot-left", "strenght": 1}, ValueError, r"unknown field\(s\) \['strenght'\]"),
    ({"effector": "foot-left", "axis": (0, 0, 0)}, ValueError, "axis: expected a finite non-zero"),
    ({"effector": "foot-left", "axis": (0, 1)}, ValueError, "axis: expected 3 numbers"),
])
def test_add_rejects_bad_fields_and_adds_nothing(fields, exc, match):
    ik = InverseKinematics()
    ik.add({"effector": "foot-left"})
    with pytest.raises(exc, match=match):
        ik.add(fields)
    assert len(ik) == 1


def test_add_argument_errors_and_setters_validate():
    ik = InverseKinematics()
    with pytest.raises(TypeError, match="expected a dict"):
        ik.add(["foot-left"])
    with pytest.raises(TypeError, match=r"\['offset'\] given both"):
        ik.add({"effector": "foot-left", "offset": 1}, offset=2)
    c = ik.add({"effector": "foot-left", "strength": 0.5})
    with pytest.raises(ValueError, match="strength: expected a number <= 1"):
        c.strength = 2.0
    with pytest.raises(ValueError, match="unknown solver key '2bik'"):
        c.solver = "2bik"
    assert c.strength == 0.5 and c.solver == "2BIK"
    c.strength = 0.75
    assert c._row[3] == 0.75           # what the solver reads follows the field


def test_unknown_solver_key_uses_the_components_registry():
    reg = default_registry.copy()
    reg.register("MYIK", OneBoneSurfaceAlignmentSolver())
    assert InverseKinematics(registry=reg).add({"effector": "foot-left", "solver": "MYIK"}).solver == "MYIK"
    with pytest.raises(ValueError, match="unknown solver key 'MYIK'.*register_solver"):
        InverseKinematics().add({"effector": "foot-left", "solver": "MYIK"})


def test_registry_errors_and_order():
    reg = SolverRegistry()
    s2, s1 = TwoBoneInverseKinematicsSolver(), OneBoneSurfaceAlignmentSolver()
    reg.register("1BSA", s1, order=10)
    reg.register("2BIK", s2, order=0)            # registered later, runs first
    assert reg.keys() == ["2BIK", "1BSA"] and reg.get("2BIK") is s2
    assert default_registry.keys() == ["2BIK", "1BSA"]
    with pytest.raises(ValueError, match="'2BIK' is already registered; pass replace=True"):
        reg.register("2BIK", s2)
    with pytest.raises(TypeError, match="solver: expected an IKSolver"):
        reg.register("X", object())
    with pytest.raises(TypeError, match="key: expected a non-empty str"):
        reg.register("", s1)
    with pytest.raises(ValueError, match="unknown solver key 'nope'"):
        reg.get("nope")
    reg.register("1BSA", s1, order=-1, replace=True)
    assert reg.keys() == ["1BSA", "2BIK"]


def test_clamp_rotation_delta():
    rng = np.random.default_rng(5)
    old = R.random(200, random_state=1).as_quat().astype(F)
    new = (R.from_quat(old) * R.from_rotvec(rng.normal(size=(200, 3)))).as_quat().astype(F)
    lim = rng.uniform(0, 2, 200).astype(F)
    out = clamp_rotation_delta(old, new, lim)
    ang = (R.from_quat(old).inv() * R.from_quat(out)).magnitude()
    full = (R.from_quat(old).inv() * R.from_quat(new)).magnitude()
    assert (ang <= lim + 1e-5).all()
    bound = full > lim
    assert bound.sum() > 50
    np.testing.assert_allclose(ang[bound], lim[bound], atol=1e-5)
    np.testing.assert_array_equal(out[~bound], new[~bound])
    # the clamped delta keeps the delta's axis
    ax_full = (R.from_quat(old).inv() * R.from_quat(new)).as_rotvec()[bound]
    ax_out = (R.from_quat(old).inv() * R.from_quat(out)).as_rotvec()[bound]
    keep = lim[bound] > 1e-3
    u = ax_full[keep] / np.linalg.norm(ax_full[keep], axis=1, keepdims=True)
    v = ax_out[keep] / np.linalg.norm(ax_out[keep], axis=1, keepdims=True)
    assert (np.sum(u * v, axis=1) > 1 - 1e-5).all()


# ------------------------------------------------------------------ Mesh and World

def test_mesh_and_pose_validation():
    with pytest.raises(TypeError, match="skeleton: expected a meep_ik.skeleton.Skeleton"):
        Mesh("skeleton")
    with pytest.raises(ValueError, match="rotation: expected a unit quaternion"):
        Mesh(SK, rotation=(0, 0, 0, 2))
    with pytest.raises(ValueError, match="position: contains NaN"):
        Mesh(SK, position=(0, np.nan, 0))
    with pytest.raises(TypeError, match="in_view: expected a bool"):
        Mesh(SK, in_view=1)
    p = Pose.rest(SK)
    with pytest.raises(ValueError, match="shares memory with animated.local_positions"):
        Mesh(SK, p, pose=p)
    with pytest.raises(ValueError, match=r"animated.local_positions: expected shape \(21, 3\)"):
        Mesh(SK, Pose(np.zeros((3, 3), F), np.zeros((3, 4), F)))
    with pytest.raises(TypeError, match="local_positions: expected float32"):
        Pose(np.zeros((3, 3)), np.zeros((3, 4), F))
    m = Mesh(SK)
    np.testing.assert_array_equal(m.pose.local_rotations, SK.rest_rotations)
    assert not np.shares_memory(m.pose.local_rotations, m.animated.local_rotations)
    wp, _ = m.world_pose()
    np.testing.assert_allclose(wp, SK.rest_world()[0], atol=1e-7)


def test_world_container():
    w = World()
    a = w.create_entity(Mesh(SK), InverseKinematics())
    b = w.create_entity(Mesh(SK))
    c = w.create_entity(InverseKinematics())
    assert [e for e, *_ in w.query(InverseKinematics, Mesh)] == [a]
    assert w.get_component(b, InverseKinematics) is None and len(w) == 3
    w.add_component(b, InverseKinematics())
    assert [e for e, *_ in w.query(InverseKinematics, Mesh)] == [a, b]
    w.remove_entity(a)
    assert a not in w and [e for e, *_ in w.query(Mesh)] == [b]
    assert w.remove_component(c, InverseKinematics) is not None
    with pytest.raises(ValueError, match="is not an entity of this world"):
        w.get_component(a, Mesh)
    with pytest.raises(TypeError, match="terrain: expected a meep_ik.Terrain"):
        w.terrain = np.zeros((3, 3))
    with pytest.raises(TypeError, match="update"):
        w.add_system(object())


# ------------------------------------------------------------------ the system on crowds

@pytest.fixture(scope="module")
def hill_terrain():
    return hills()


def test_crowd_on_tilted_plane_feet_on_the_analytic_ground():
    """Ground with a known normal: ankles end ``offset`` above the plane, feet on its normal."""
    slope = 15.0
    ground = plane(slope)
    nrm = np.array([-np.sin(np.radians(slope)), np.cos(np.radians(slope)), 0.0])
    specs, f2, f1 = crowd_specs(ground, 60, seed=1)
    world, system, meshes = build(ground, specs, f2, f1)
    world.update(1 / 60)

    def height_above(p):       # signed distance from the plane y = tan(slope) x
        return float(np.dot(p - np.array([0.0, 0.0, 0.0]), nrm))

    r2 = system.frame.reports["2BIK"]
    placed = 0
    for i, p in enumerate(system.queues["2BIK"]):
        if r2.weight[i] == 1.0 and not r2.status[i] & 1:
            wp, _ = fk_scipy(p.mesh)
            assert abs(height_above(wp[p.bones[2] - p.base]) - ANKLE) < 1e-4 * LEG
            placed += 1
    assert placed >= 40
    check_feet_on_ground(system, ground, min_checked=40, normal_of=lambda _: nrm)


def test_crowd_far_from_the_origin_keeps_its_precision():
    """8 km from the origin a float32 coordinate steps by 0.5 mm; limbs are solved recentred,
    so ankles still land within 1e-4 of the leg length of the ground."""
    slope = 15.0
    origin = (8000.0, 120.0, -6000.0)
    ground = plane(slope, origin=origin)
    nrm = np.array([-np.sin(np.radians(slope)), np.cos(np.radians(slope)), 0.0])
    specs, f2, f1 = crowd_specs(ground, 40, seed=1, shift=(origin[0], origin[2]))
    world, system, _ = build(ground, specs, f2, f1)
    world.update(1 / 60)
    r2 = system.frame.reports["2BIK"]
    placed = 0
    for i, p in enumerate(system.queues["2BIK"]):
        if r2.weight[i] == 1.0 and not r2.status[i] & 1:
            foot = fk_scipy(p.mesh)[0][p.bones[2] - p.base]
            assert abs(np.dot(foot - np.array(origin), nrm) - ANKLE) < 1e-4 * LEG
            placed += 1
    assert placed >= 25
    check_feet_on_ground(system, ground, min_checked=25, normal_of=lambda _: nrm)


@pytest.mark.parametrize("terrain_name", ["hills", "hills-embree", "dem"])
def test_crowd_feet_touch_and_align_with_ground(terrain_name, hill_terrain):
    if terrain_name == "hills-embree":
        pytest.importorskip("embreex")
        h = hill_terrain
        ground = Terrain.from_mesh(h.vertices, h.faces)     # the same triangles, traced by Embree
    else:
        ground = hill_terrain if terrain_name == "hills" else dem()
    hi = 27.0 if terrain_name == "dem" else 10.0
    specs, f2, f1 = crowd_specs(ground, 80, seed=2, hi=hi)
    in_view = np.arange(80) % 4 != 3
    world, system, meshes = build(ground, specs, f2, f1, in_view=in_view)
    hidden = [(m.animated.local_rotations.copy(), m.pose.local_rotations.copy()) for m in meshes]
    for m, v in zip(meshes, in_view):   # an old output pose: the system must not touch it
        if not v:
            m.pose.local_rotations[:] = R.random(len(SK), random_state=3).as_quat()
    before = [m.pose.local_rotations.copy() for m in meshes]
    world.update(1 / 60)
    assert len(system.queues["2BIK"]) == 2 * in_view.sum() == len(system.queues["1BSA"])
    check_feet_on_ground(system, ground, min_checked=60)
    changed = 0
    for m, v, (anim, _), b in zip(meshes, in_view, hidden, before):
        np.testing.assert_array_equal(m.animated.local_rotations, anim)   # IK never writes input
        if not v:
            np.testing.assert_array_equal(m.pose.local_rotations, b)     # not in view: untouched
        else:
            changed += not np.array_equal(m.pose.local_rotations, anim)
    assert changed >= 40


def test_update_twice_equals_once_no_drift(hill_terrain):
    specs, f2, f1 = crowd_specs(hill_terrain, 40, seed=3)
    world, system, meshes = build(hill_terrain, specs, f2, f1)
    world.update(1 / 60)
    once = [m.pose.local_rotations.copy() for m in meshes]
    corrected = sum(not np.array_equal(o, m.animated.local_rotations) for o, m in zip(once, meshes))
    assert corrected >= 30
    for _ in range(3):
        world.update(1 / 60)
    for o, m in zip(once, meshes):
        np.testing.assert_array_equal(m.pose.local_rotations, o)
    # a new animated pose: the output follows it, not the old output
    fresh_world, _, fresh = build(hill_terrain, specs, f2, f1)
    rng = np.random.default_rng(9)
    for m, f in zip(meshes, fresh):
        new = leg_pose(rng)
        m.animated.local_rotations[:] = new.local_rotations
        f.animated.local_rotations[:] = new.local_rotations
    world.update(1 / 60)
    fresh_world.update(1 / 60)
    for m, f in zip(meshes, fresh):
        np.testing.assert_array_equal(m.pose.local_rotations, f.pose.local_rotations)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), strength=st.floats(0.0, 1.0),
       limit=st.floats(0.0, math.pi), offset=st.floats(-0.05, 0.15))
def test_no_drift_and_limit_hold_for_any_settings(hill_terrain, seed, strength, limit, offset):
    specs, f2, f1 = crowd_specs(hill_terrain, 4, seed=seed, strength=strength, limit=limit, offset=offset)
    world, system, meshes = build(hill_terrain, specs, f2, f1)
    world.update(0.0)
    once = [m.pose.local_rotations.copy() for m in meshes]
    world.update(0.0)
    for o, m in zip(once, meshes):
        np.testing.assert_array_equal(m.pose.local_rotations, o)
        # every bone's rotation changed by at most `limit` from the animated pose
        d = (R.from_quat(m.animated.local_rotations.astype(np.float64)).inv()
             * R.from_quat(m.pose.local_rotations.astype(np.float64))).magnitude()
        assert (d <= limit + 2e-5).all()
        if strength == 0.0:
            np.testing.assert_array_equal(m.pose.local_rotations, m.animated.local_rotations)


def test_batch_equals_one_entity_at_a_time(hill_terrain):
    specs, f2, f1 = crowd_specs(hill_terrain, 16, seed=4)
    world, system, meshes = build(hill_terrain, specs, f2, f1)
    world.update(1 / 60)
    for s, m in zip(specs, meshes):
        w1, _, (m1,) = build(hill_terrain, [s], f2, f1)
        w1.update(1 / 60)
        np.testing.assert_array_equal(m1.pose.local_rotations, m.pose.local_rotations)
        np.testing.assert_array_equal(m1.pose.local_positions, m.pose.local_positions)


class Spy(IKSolver):
    """Records when its queue is solved, then runs the real solver."""

    def __init__(self, key, inner, log):
        self.key, self.inner, self.log = key, inner, log
        self.chain_length = inner.chain_length

    def written_bones(self, bones):
        return self.inner.written_bones(bones)

    def solve(self, problems, frame):
        self.log.append((self.key, len(problems), {p.constraint.solver for p in problems}))
        return self.inner.solve(problems, frame)


def test_registry_dispatches_2bik_before_1bsa_whatever_the_add_order(hill_terrain):
    log = []
    reg = SolverRegistry()
    # registered 1BSA first and constraints added 1BSA first: the registry order still rules
    reg.register("1BSA", Spy("1BSA", OneBoneSurfaceAlignmentSolver(), log), order=10)
    reg.register("2BIK", Spy("2BIK", TwoBoneInverseKinematicsSolver(), log), order=0)
    specs, f2, f1 = crowd_specs(hill_terrain, 12, seed=5)
    world, system, _ = build(hill_terrain, specs, f2, f1, registry=reg, order=("1BSA", "2BIK"))
    world.update(1 / 60)
    assert log == [("2BIK", 24, {"2BIK"}), ("1BSA", 24, {"1BSA"})]    # one batched call each
    check_feet_on_ground(system, hill_terrain, min_checked=8)


def test_1bsa_before_2bik_would_leave_feet_tilted(hill_terrain):
    """Why the order matters: aligning first, the leg solve then turns the feet off the normal."""
    def tilt(registry):
        specs, f2, f1 = crowd_specs(hill_terrain, 12, seed=5)
        world, system, _ = build(hill_terrain, specs, f2, f1, registry=registry)
        world.update(1 / 60)
        r1, out = system.frame.reports["1BSA"], []
        for i, p in enumerate(system.queues["1BSA"]):
            if r1.weight[i] >= 0.9999:
                c = p.bones[1] - p.base
                out.append(angle(fk_scipy(p.mesh)[1][c].apply([0.0, 1.0, 0.0]), r1.contacts.normal[i]))
        return np.array(out)

    reg = SolverRegistry()
    reg.register("1BSA", OneBoneSurfaceAlignmentSolver(), order=0)
    reg.register("2BIK", TwoBoneInverseKinematicsSolver(), order=1)
    right, wrong = tilt(None), tilt(reg)
    assert len(right) >= 8 and len(wrong) >= 8
    assert right.max() <= 1e-4                       # 2BIK then 1BSA: flat on the normal
    assert (wrong > 1e-2).sum() >= 4                 # 1BSA then 2BIK: the legs tilt them again


def test_strength_limit_and_no_hit(hill_terrain):
    specs, f2, f1 = crowd_specs(hill_terrain, 20, seed=6)
    # strength 0: the output is the animated pose, bit for bit
    w0, _, m0 = build(hill_terrain, specs, {**f2, "strength": 0.0}, {**f1, "strength": 0.0})
    w0.update(1 / 60)
    for m in m0:
        np.testing.assert_array_equal(m.pose.local_rotations, m.animated.local_rotations)
    # half strength moves a penetrating ankle part of the way
    wh, sh, mh = build(hill_terrain, specs, {**f2, "strength": 0.5}, {**f1, "strength": 0.5})
    wh.update(1 / 60)
    r = sh.frame.reports["2BIK"]
    partial = 0
    for i, p in enumerate(sh.queues["2BIK"]):
        if r.contacts.influence[i] == 1.0 and not r.status[i] & 1:
            c = p.bones[2] - p.base
            start = fk_scipy(p.mesh, p.mesh.animated)[0][c]
            end = fk_scipy(p.mesh)[0][c]
            full = np.linalg.norm(r.contacts.point[i] - start)
            moved = np.linalg.norm(end - start)
            if full > 0.02:
                assert 0.2 * full < moved < 0.8 * full
                partial += 1
    assert partial >= 5
    # a small limit clamps every bone, and binds
    lim = 0.05
    wl, sl, ml = build(hill_terrain, specs, {**f2, "limit": lim}, {**f1, "limit": lim})
    wl.update(1 / 60)
    deltas = np.concatenate([(R.from_quat(m.animated.local_rotations.astype(np.float64)).inv()
                              * R.from_quat(m.pose.local_rotations.astype(np.float64))).magnitude()
                             for m in ml])
    assert deltas.max() <= lim + 2e-5 and (np.abs(deltas - lim) < 2e-5).sum() >= 10
    # no ground under the entity: left exactly as it was
    far = [dict(s, position=(100.0, 0.0, 100.0)) for s in specs[:3]]
    wf, sf, mf = build(hill_terrain, far, f2, f1)
    wf.update(1 / 60)
    assert not sf.frame.reports["2BIK"].written.any()
    for m in mf:
        np.testing.assert_array_equal(m.pose.local_rotations, m.animated.local_rotations)


def test_no_terrain_and_no_entities():
    specs = [dict(position=(0, 0, 0), rotation=(0, 0, 0, 1), animated=leg_pose(np.random.default_rng(0)))]
    world, system, (m,) = build(None, specs, {}, {})
    m.pose.local_rotations[:] = 0.5
    world.update(1 / 60)
    np.testing.assert_array_equal(m.pose.local_rotations, m.animated.local_rotations)
    empty = World(hills(8))
    s = empty.add_system(InverseKinematicsSystem())
    empty.update(1 / 60)
    assert s.queues == {"2BIK": [], "1BSA": []} and s.frame is None


def test_update_errors_name_the_entity_and_write_nothing(hill_terrain):
    specs, f2, f1 = crowd_specs(hill_terrain, 2, seed=7)

    def fresh():
        world, system, meshes = build(hill_terrain, specs, f2, f1)
        meshes[0].pose.local_rotations[:] = 0.5      # sentinel: must survive a failed update
        return world, system, meshes

    world, system, meshes = fresh()
    no_feet = Skeleton(["Hips", "LeftUpLeg", "LeftLeg"], [-1, 0, 1], np.zeros((3, 3)))
    ik = InverseKinematics()
    ik.add({"effector": "foot-left"})
    world.create_entity(Mesh(no_feet), ik)
    with pytest.raises(ValueError, match=r"entity 2, constraint 0 \(effector 'foot-left', solver "
                                         r"'2BIK'\): the skeleton has no bone tagged 'foot-left'"):
        world.update(1 / 60)
    assert (meshes[0].pose.local_rotations == 0.5).all()

    world, system, meshes = fresh()
    ik = InverseKinematics()
    ik.add({"effector": "spine"})
    world.create_entity(Mesh(SK), ik)
    with pytest.raises(ValueError, match="'Spine' has 1 ancestors; a chain of 3 bones needs 2"):
        world.update(1 / 60)

    world, system, meshes = fresh()
    ik = InverseKinematics()
    ik.add({"effector": "foot-left"})
    ik.add({"effector": "toe-left"})          # both would write the shin
    world.create_entity(Mesh(SK), ik)
    with pytest.raises(ValueError, match="entity 2: constraints 0 and 1 .*both write one bone"):
        world.update(1 / 60)
    assert (meshes[0].pose.local_rotations == 0.5).all()

    world, system, meshes = fresh()
    meshes[1].animated.local_rotations = meshes[1].animated.local_rotations.astype(np.float64)
    with pytest.raises(TypeError, match="entity 1: animated.local_rotations: expected float32"):
        world.update(1 / 60)
    assert (meshes[0].pose.local_rotations == 0.5).all()

    world, system, meshes = fresh()
    reg = default_registry.copy()
    reg.register("MYIK", TwoBoneInverseKinematicsSolver())
    ik = InverseKinematics(registry=reg)
    ik.add({"effector": "foot-left", "solver": "MYIK"})
    world.create_entity(Mesh(SK), ik)
    with pytest.raises(ValueError, match="entity 2, constraint 0: solver: unknown solver key 'MYIK'"):
        world.update(1 / 60)

    with pytest.raises(RuntimeError, match="world.add_system"):
        InverseKinematicsSystem().update(1 / 60)
    with pytest.raises(TypeError, match="dt: expected a number"):
        system.update("1/60")
    with pytest.raises(ValueError, match="dt: expected a finite number"):
        system.update(math.nan)


def test_pose_buffers_shared_between_entities(hill_terrain):
    """An output pose array shared with another entity's output or animated pose is refused
    before anything is written; a shared animated pose and slices of one big buffer work."""
    specs, f2, f1 = crowd_specs(hill_terrain, 3, seed=11)

    def fresh():
        world, system, meshes = build(hill_terrain, specs, f2, f1)
        for m in meshes:
            m.pose.local_rotations[:] = 0.5          # sentinel: must survive a refused update
        return world, system, meshes

    world, system, meshes = fresh()
    meshes[2].pose = meshes[0].pose                  # two entities, one output pose
    # (which of the two shared arrays is named first depends on their addresses)
    with pytest.raises(ValueError, match=r"entity 0: pose.local_(positions|rotations): shares memory "
                                         r"with entity 2's pose.local_\1; both get IK results"):
        world.update(1 / 60)
    assert all((m.pose.local_rotations == 0.5).all() for m in meshes)
    meshes[2].in_view = False                        # not written while out of view: fine
    world.update(1 / 60)
    assert not (meshes[0].pose.local_rotations == 0.5).all()
    meshes[2].in_view = True
    with pytest.raises(ValueError, match="both get IK results"):
        world.update(1 / 60)

    world, system, meshes = fresh()
    # one entity's output as another's animation input, partly overlapping (a view)
    meshes[1].animated.local_rotations = meshes[0].pose.local_rotations[:]
    with pytest.raises(ValueError, match=r"entity 0: pose.local_rotations: shares memory with "
                                         r"entity 1's animated.local_rotations; IK writes the first"):
        world.update(1 / 60)
    assert all((m.pose.local_rotations == 0.5).all() for m in meshes)

    world, system, meshes = fresh()
    # two arrays over one memoryview's bytes: neither has an ndarray base to compare
    raw = memoryview(bytearray(len(SK) * 16))
    meshes[0].pose.local_rotations = np.frombuffer(raw, dtype=F).reshape(-1, 4)
    meshes[1].pose.local_rotations = np.frombuffer(raw, dtype=F).reshape(-1, 4)
    with pytest.raises(ValueError, match="entity 0: pose.local_rotations: shares memory with "
                                         "entity 1's pose.local_rotations"):
        world.update(1 / 60)

    # reference: every entity with buffers of its own
    world, system, meshes = build(hill_terrain, specs, f2, f1)
    world.update(1 / 60)
    want = [m.pose.local_rotations.copy() for m in meshes]

    # all output poses carved from one buffer, and one animated pose read by two entities
    world, system, meshes = build(hill_terrain, specs, f2, f1)
    n = len(SK)
    big_p, big_r = np.zeros((3 * n, 3), F), np.zeros((3 * n, 4), F)
    for i, m in enumerate(meshes):
        m.pose = Pose(big_p[i * n:(i + 1) * n], big_r[i * n:(i + 1) * n])
    shared = specs[0]["animated"]
    meshes[0].animated = meshes[2].animated = shared
    world.update(1 / 60)
    got = [m.pose.local_rotations for m in meshes]
    np.testing.assert_array_equal(got[1], want[1])
    assert np.isfinite(big_r).all() and not np.array_equal(got[0], got[2])  # own positions


# ------------------------------------------------------------------ real motion capture

@pytest.mark.skipif(not os.path.exists(CMU_BVH), reason="assimp-testmodels not installed")
def test_cmu_motion_capture_crowd_on_a_slope():
    """Every 25th frame of CMU 01_01 as one character of a crowd, on a 10-degree slope set so
    that the planted feet sink in: after one update they stand on it, flat on its normal."""
    from meep_ik.bvh import read_bvh     # the package's BVH reader

    scale = 0.0564
    clip = read_bvh(CMU_BVH, scale=scale)
    names = clip.names
    sk = Skeleton(names, clip.parents, clip.skeleton.rest_positions)
    lp = np.ascontiguousarray(clip.local_positions[::25])
    lr = np.ascontiguousarray(clip.local_rotations[::25])
    m = len(lp)
    wp, _ = sk.forward_kinematics(lp, lr)
    feet = [sk.bone_by_type("foot-left"), sk.bone_by_type("foot-right")]
    fy = wp[:, feet, 1]
    slope = np.tan(np.radians(10.0))
    # a slope through the feet: planted ankles end up ~2 cm under it
    x0 = wp[:, feet, 0].min() - 2.0
    z0 = wp[:, feet, 2].min() - 2.0
    rel = fy - slope * (wp[:, feet, 0] - x0)
    y0 = np.percentile(rel, 20) + 0.02
    nx = int((wp[:, feet, 0].max() - x0 + 2.0) / 0.25) + 2
    nz = int((wp[:, feet, 2].max() - z0 + 2.0) / 0.25) + 2
    h = y0 + slope * (np.arange(nx)[:, None] * 0.25) + 0 * np.arange(nz)[None, :]
    ground = Terrain.from_heightfield(h.astype(F), 0.25, origin=(x0, 0.0, z0))
    nrm = np.array([-np.sin(np.radians(10.0)), np.cos(np.radians(10.0)), 0.0])

    world = World(ground)
    system = world.add_system(InverseKinematicsSystem())
    meshes = []
    for k in range(m):
        ik = InverseKinematics()
        for side in ("left", "right"):
            ik.add({"effector": f"foot-{side}", "solver": "2BIK", "distance": (0, 0.05)})
            ik.add({"effector": f"foot-{side}", "solver": "1BSA", "distance": (0, 0.05)})
        mesh = Mesh(sk, Pose(lp[k].copy(), lr[k].copy()))
        world.create_entity(mesh, ik)
        meshes.append(mesh)
    world.update(1 / 120)
    r2, r1 = system.frame.reports["2BIK"], system.frame.reports["1BSA"]
    leg = np.linalg.norm(sk.rest_positions[names.index("LeftLeg")]) + \
        np.linalg.norm(sk.rest_positions[names.index("LeftFoot")])
    placed = 0
    for i, p in enumerate(system.queues["2BIK"]):
        if r2.weight[i] == 1.0 and not r2.status[i] & 1:
            foot = fk_scipy(p.mesh)[0][p.bones[2] - p.base]
            height = np.dot(foot - np.array([x0, y0, z0]), nrm)
            assert abs(height) < 1e-4 * leg
            placed += 1
    aligned = 0
    for i, p in enumerate(system.queues["1BSA"]):
        if r1.weight[i] >= 0.9999:
            wr = fk_scipy(p.mesh)[1][p.bones[1] - p.base]
            assert angle(wr.apply([0.0, 1.0, 0.0]), nrm) <= 1e-4     # BVH rest: local up = +Y
            aligned += 1
    assert placed >= 0.15 * 2 * m and aligned >= 0.15 * 2 * m, (placed, aligned, 2 * m)


# ------------------------------------------------------------------ review fixes

def test_dependent_chains_of_one_solver_see_each_others_writes():
    """1BSA on the foot and on the toe: the toe's alignment must use the foot's *new* world
    rotation.  Solved in one batch against the pre-solve pose, the toe ended tilted by the
    foot's correction (0.26 rad on this 15-degree slope)."""
    slope = 15.0
    ground = plane(slope)
    nrm = np.array([-np.sin(np.radians(slope)), np.cos(np.radians(slope)), 0.0])
    world = World(ground)
    system = world.add_system(InverseKinematicsSystem())
    meshes = []
    for k, yaw in enumerate((0.4, -1.1, 2.5)):
        ik = InverseKinematics()
        for side in ("left", "right"):   # toe first: the add order must not matter
            ik.add({"effector": f"toe-{side}", "solver": "1BSA", "distance": (0.15, 1.0)})
            ik.add({"effector": f"foot-{side}", "solver": "1BSA", "distance": (0.15, 1.0)})
        x = 4.0 + 2.0 * k
        m = Mesh(SK, position=(x, ground_y(ground, x, 5.0) - 0.03, 5.0),
                 rotation=R.from_euler("y", yaw).as_quat())
        world.create_entity(m, ik)
        meshes.append(m)
    world.update(1 / 60)
    r1 = system.frame.reports["1BSA"]
    queue = system.queues["1BSA"]
    assert len(queue) == 12 == len(r1.weight)
    full = 0
    for i, p in enumerate(queue):
        assert r1.written[i]
        if r1.weight[i] >= 0.9999:
            wp, wr = fk_scipy(p.mesh)
            c = p.bones[1] - p.base
            assert angle(wr[c].apply([0.0, 1.0, 0.0]), nrm) <= 1e-4, SK.names[c]
            full += 1
    assert full >= 10
    # the feet (wave 0) come before the toes (wave 1) in the queue, rows match the report
    names = [SK.names[p.bones[1] - p.base] for p in queue]
    assert all("Foot" in n for n in names[:6]) and all("Toe" in n for n in names[6:])
    once = [m.pose.local_rotations.copy() for m in meshes]
    world.update(1 / 60)                     # and still no drift
    for o, m in zip(once, meshes):
        np.testing.assert_array_equal(m.pose.local_rotations, o)


def test_mutually_dependent_constraints_are_refused():
    class FirstBone(IKSolver):
        chain_length = 4

        def written_bones(self, bones):
            return bones[:, :1]

        def solve(self, problems, frame):
            return None

    reg = default_registry.copy()
    reg.register("FIRST", FirstBone())
    world = World(hills(8))
    world.add_system(InverseKinematicsSystem(registry=reg))
    ik = InverseKinematics(registry=reg)
    ik.add({"effector": "foot-left", "solver": "FIRST"})   # (hips, thigh, shin, foot) writes hips
    ik.add({"effector": "toe-left", "solver": "FIRST"})    # (thigh, shin, foot, toe) writes thigh
    m = Mesh(SK)
    m.pose.local_rotations[:] = 0.5
    world.create_entity(m, ik)
    with pytest.raises(ValueError, match=r"entity 0: constraints 0 and 1 \(solver 'FIRST', effectors "
                                         r"'foot-left' and 'toe-left'\) each write a bone the "
                                         "other reads"):
        world.update(1 / 60)
    assert (m.pose.local_rotations == 0.5).all()


@pytest.mark.parametrize("what", ["local_positions", "local_rotations"])
def test_non_finite_animated_pose_is_refused_naming_entity_and_bone(hill_terrain, what):
    specs, f2, f1 = crowd_specs(hill_terrain, 3, seed=1)
    world, system, meshes = build(hill_terrain, specs, f2, f1)
    meshes[0].pose.local_rotations[:] = 0.5
    leg = SK.index("LeftLeg")
    getattr(meshes[1].animated, what)[leg, 0] = np.nan
    with pytest.raises(ValueError, match=rf"entity 1: animated.{what}: bone {leg} \('LeftLeg'\) "
                                         "contains NaN or inf"):
        world.update(1 / 60)
    assert (meshes[0].pose.local_rotations == 0.5).all()      # nothing written


def test_clamp_rotation_delta_arguments_and_result():
    old = R.random(3, random_state=1).as_quat().astype(F)
    new = R.random(3, random_state=2).as_quat().astype(F)
    a = clamp_rotation_delta(old, new, 0.25)                       # a scalar limit
    b = clamp_rotation_delta(old, new, np.full(3, 0.25, F))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose((R.from_quat(old).inv() * R.from_quat(a)).magnitude(), 0.25, atol=1e-5)
    loose = clamp_rotation_delta(old, new, 4.0)                     # never binds: equal, not new itself
    np.testing.assert_array_equal(loose, new)
    assert loose is not new and not np.shares_memory(loose, new)
    with pytest.raises(TypeError, match="old: expected a numpy array, float32"):
        clamp_rotation_delta(old.tolist(), new, 0.1)
    with pytest.raises(ValueError, match=r"new: expected shape \(3, 4\)"):
        clamp_rotation_delta(old, new[:2], 0.1)
    with pytest.raises(ValueError, match=r"limit: expected shape \(3,\)"):
        clamp_rotation_delta(old, new, np.full(2, 0.1, F))
    with pytest.raises(ValueError, match="limit: expected values >= 0"):
        clamp_rotation_delta(old, new, -0.1)


def test_2bik_report_says_which_limbs_the_limit_clamped(hill_terrain):
    specs, f2, f1 = crowd_specs(hill_terrain, 20, seed=6)
    lim = 0.05
    world, system, meshes = build(hill_terrain, specs, {**f2, "limit": lim}, f1, order=("2BIK",))
    world.update(1 / 60)
    r = system.frame.reports["2BIK"]
    assert r.clamped.dtype == np.bool_ and r.clamped.shape == r.written.shape
    assert 5 <= r.clamped.sum() < len(r.clamped)
    for i, p in enumerate(system.queues["2BIK"]):
        a, b, c = (j - p.base for j in p.bones)
        d = (R.from_quat(p.mesh.animated.local_rotations[[a, b]].astype(np.float64)).inv()
             * R.from_quat(p.mesh.pose.local_rotations[[a, b]].astype(np.float64))).magnitude()
        assert r.clamped[i] == bool((np.abs(d - lim) < 2e-5).any())
        if r.clamped[i] and r.weight[i] == 1.0:        # clamped: the foot stops short
            foot = fk_scipy(p.mesh)[0][c]
            assert np.linalg.norm(foot - r.contacts.point[i]) > 1e-3


# ------------------------------------------------------------------ the update cache
# The system keeps its checks, chains, queues and row / parameter arrays from one update to
# the next while nothing they were built from changed.  Each test changes one thing between
# two updates and compares with a new world and system holding the same entities (nothing
# cached: the truth); it also checks that the change moved the output, so a cache that
# missed the change would fail it.

def rebuilt(world, system):
    """A new World + InverseKinematicsSystem with the same terrain, registry and up, and the
    same IK entities in the same order: new Mesh objects with copies of the animated poses
    (in_view, position and rotation as they are), new components holding the same
    constraint objects.  Returns (world, system, meshes), meshes in ``world.query`` order."""
    w = World(world.terrain)
    s = w.add_system(InverseKinematicsSystem(registry=system.registry, up=system.up))
    meshes = []
    for _, ik, m in world.query(InverseKinematics, Mesh):
        ik2 = InverseKinematics(registry=ik._registry)
        ik2.constraints.extend(ik.constraints)
        m2 = Mesh(m.skeleton, m.animated.copy(), position=m.position, rotation=m.rotation,
                  in_view=m.in_view)
        w.create_entity(m2, ik2)
        meshes.append(m2)
    return w, s, meshes


def outputs(world):
    return [(m.pose.local_positions.copy(), m.pose.local_rotations.copy())
            for _, _, m in world.query(InverseKinematics, Mesh)]


def assert_matches_fresh(world, system, before=None):
    """``world``'s visible output poses equal a cache-free system's, bit for bit; with
    ``before`` (outputs of the previous update), at least one of them changed."""
    w2, s2, fresh = rebuilt(world, system)
    w2.update(1 / 60)
    got = outputs(world)
    assert len(got) == len(fresh)
    # the same problems: entity by entity, constraint by constraint, rows included
    meshes = [m for _, _, m in world.query(InverseKinematics, Mesh)]
    for key in system.queues:
        assert [(meshes.index(p.mesh), p.index, p.bones) for p in system.queues[key]] == \
            [(fresh.index(p.mesh), p.index, p.bones) for p in s2.queues[key]]
    for (lp, lr), f in zip(got, fresh):
        if f.in_view:
            np.testing.assert_array_equal(lr, f.pose.local_rotations)
            np.testing.assert_array_equal(lp, f.pose.local_positions)
    if before is not None:
        assert any(not np.array_equal(a[1], b[1]) for a, b in zip(before, got)), \
            "the change did not move any output: the test would not see a stale cache"


@pytest.fixture
def cached_crowd(hill_terrain):
    specs, f2, f1 = crowd_specs(hill_terrain, 10, seed=21)
    world, system, meshes = build(hill_terrain, specs, f2, f1)
    world.update(1 / 60)
    world.update(1 / 60)                    # the second update runs from the cache
    return world, system, meshes


def iks_of(world):
    return [ik for _, ik, _ in world.query(InverseKinematics, Mesh)]


@pytest.mark.parametrize("field, value", [("strength", 0.3), ("limit", 0.02), ("offset", 0.15),
                                          ("distance", (0.0, 0.9))])
def test_cache_follows_constraint_parameters(cached_crowd, field, value):
    world, system, _ = cached_crowd
    before = outputs(world)
    for ik in iks_of(world)[::2]:
        for c in ik.constraints:
            setattr(c, field, value)
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    # and back: the cache follows again
    for ik in iks_of(world)[::2]:
        for c in ik.constraints:
            setattr(c, field, getattr(IKConstraint("foot-left", offset=ANKLE, distance=(0, 0.3)),
                                      field))
    world.update(1 / 60)
    for a, b in zip(before, outputs(world)):
        np.testing.assert_array_equal(a[1], b[1])


def test_cache_follows_constraint_effector_solver_and_axis(cached_crowd):
    world, system, _ = cached_crowd
    iks = iks_of(world)
    before = outputs(world)
    iks[0].constraints[1].axis = (0.0, 0.2, 1.0)          # 1BSA on foot-left: another axis
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    before = outputs(world)
    iks[1].constraints[0].effector = "toe-left"             # 2BIK now on (shin, foot, toe)
    iks[1].constraints[1].effector = "toe-right"            # 1BSA on the right toe
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    before = outputs(world)
    iks[2].constraints[0].solver = "1BSA"                   # foot-left: 2BIK -> 1BSA
    iks[2].constraints[1].solver = "2BIK"                   # and 2BIK on the toe
    iks[2].constraints[1].effector = "toe-left"
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    assert len(system.queues["2BIK"]) == len(system.queues["1BSA"]) == 20


def test_cache_follows_constraint_list_edits_made_in_place(cached_crowd):
    """``constraints`` is a plain list: edits to it give no notice, the system compares it."""
    world, system, _ = cached_crowd
    iks = iks_of(world)
    before = outputs(world)
    iks[0].constraints.pop()                                 # 1BSA foot-right gone
    del iks[1].constraints[0]                                # 2BIK foot-left gone
    iks[2].constraints = []                                  # a new, empty list
    iks[3].constraints[0], iks[3].constraints[1] = iks[3].constraints[1], iks[3].constraints[0]
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    assert len(system.queues["2BIK"]) == 20 - 3 and len(system.queues["1BSA"]) == 20 - 3
    before = outputs(world)
    iks[2].constraints.append(IKConstraint("foot-left", offset=ANKLE, distance=(0, 0.3)))
    iks[0].add({"effector": "foot-right", "solver": "1BSA", "strength": 0.5})
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    assert len(system.queues["2BIK"]) == 18 and len(system.queues["1BSA"]) == 18


def test_cache_follows_in_view(cached_crowd):
    world, system, meshes = cached_crowd
    meshes[3].in_view = False
    meshes[7].in_view = False
    hidden_before = meshes[3].pose.local_rotations.copy()
    world.update(1 / 60)
    assert_matches_fresh(world, system)
    assert len(system.queues["2BIK"]) == 16
    # the problems' rows follow the entities' new places in the frame
    n = len(SK)
    visible = [m for m in meshes if m.in_view]
    for p in system.queues["2BIK"]:
        assert p.base == n * visible.index(p.mesh)
        assert p.bones[-1] - p.base == SK.bone_by_type(p.constraint.effector)
    # a hidden mesh is left alone: write to its animated pose, its output must not follow
    meshes[3].animated.local_rotations[:] = R.random(n, random_state=4).as_quat()
    world.update(1 / 60)
    np.testing.assert_array_equal(meshes[3].pose.local_rotations, hidden_before)
    # back in view, with its new animated pose
    before = outputs(world)
    meshes[3].in_view = True
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    assert len(system.queues["2BIK"]) == 18


def test_cache_follows_pose_buffers(cached_crowd):
    world, system, meshes = cached_crowd
    rng = np.random.default_rng(8)
    # values written in place: read every update, no notice needed
    before = outputs(world)
    meshes[0].animated.local_rotations[:] = leg_pose(rng).local_rotations
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    # a new animated Pose, a new animated array, a new output Pose and output array
    before = outputs(world)
    meshes[1].animated = leg_pose(rng)
    meshes[2].animated.local_rotations = leg_pose(rng).local_rotations
    meshes[3].animated.local_positions = meshes[3].animated.local_positions + F(0.02)
    old_pose = meshes[4].pose
    meshes[4].pose = Pose.rest(SK)
    meshes[5].pose.local_rotations = np.zeros((len(SK), 4), F)
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    for m in meshes[1:4]:          # the output follows the new animated buffers
        assert not np.array_equal(m.pose.local_rotations, SK.rest_rotations)
    assert not np.array_equal(meshes[4].pose.local_rotations, SK.rest_rotations)
    old = old_pose.local_rotations.copy()
    meshes[4].animated.local_rotations[:] = leg_pose(rng).local_rotations
    world.update(1 / 60)
    np.testing.assert_array_equal(old_pose.local_rotations, old)   # the old buffer: not written
    # a replaced buffer is checked again (it is not the one that passed)
    meshes[6].animated.local_rotations = meshes[6].animated.local_rotations.astype(np.float64)
    with pytest.raises(TypeError, match="entity 6: animated.local_rotations: expected float32"):
        world.update(1 / 60)
    meshes[6].pose = Pose(meshes[6].animated.local_positions, meshes[6].pose.local_rotations)
    meshes[6].animated.local_rotations = meshes[6].animated.local_rotations.astype(F)
    with pytest.raises(ValueError, match="entity 6: pose.local_positions: shares memory"):
        world.update(1 / 60)
    meshes[6].pose = Pose.rest(SK)
    world.update(1 / 60)
    assert_matches_fresh(world, system)


def test_cache_follows_entities_and_components(cached_crowd, hill_terrain):
    world, system, meshes = cached_crowd
    ents = [e for e, *_ in world.query(InverseKinematics, Mesh)]
    before = outputs(world)
    world.remove_entity(ents[2])
    world.update(1 / 60)
    assert_matches_fresh(world, system)
    assert len(system.queues["2BIK"]) == 18
    specs, f2, f1 = crowd_specs(hill_terrain, 1, seed=22)
    ik = InverseKinematics()
    ik.add({"effector": "foot-left", **f2})
    ik.add({"effector": "foot-left", "solver": "1BSA", **f1})
    world.create_entity(Mesh(SK, specs[0]["animated"].copy(), position=specs[0]["position"],
                             rotation=specs[0]["rotation"]), ik)
    world.update(1 / 60)
    assert_matches_fresh(world, system)
    assert len(system.queues["2BIK"]) == 19
    # another Mesh on an entity (another pose, another place), another IK component
    m = meshes[5]
    world.add_component(ents[5], Mesh(SK, leg_pose(np.random.default_rng(3)),
                                      position=m.position + 0.03, rotation=m.rotation))
    ik = InverseKinematics()
    ik.add({"effector": "foot-right", "offset": ANKLE, "distance": (0, 0.3), "strength": 0.4})
    world.add_component(ents[6], ik)
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    world.remove_component(ents[7], InverseKinematics)
    world.update(1 / 60)
    assert_matches_fresh(world, system)
    assert len(system.queues["2BIK"]) == 19 - 1 - 2
    world.terrain = None                 # read every update: the output is the animated pose
    world.update(1 / 60)
    for _, _, m in world.query(InverseKinematics, Mesh):
        np.testing.assert_array_equal(m.pose.local_rotations, m.animated.local_rotations)


def test_cache_follows_registry_and_up(cached_crowd):
    world, system, _ = cached_crowd
    log = []
    reg = default_registry.copy()
    system.registry = reg
    before = outputs(world)
    reg.register("2BIK", Spy("2BIK", TwoBoneInverseKinematicsSolver(eps=0.05), log),
                 replace=True, order=0)
    world.update(1 / 60)
    assert [k for k, *_ in log] == ["2BIK"]                    # the new solver ran
    assert_matches_fresh(world, system, before)
    before = outputs(world)
    system.up = tuple(np.array([0.2, 1.0, 0.0]) / np.linalg.norm([0.2, 1.0, 0.0]))
    world.update(1 / 60)                                        # another default 1BSA axis
    assert_matches_fresh(world, system, before)


def test_cache_with_an_array_up_and_an_array_in_a_constraint_list(cached_crowd):
    """Found by a review: after an update, ``system.up = np.array(...)`` made the next update
    raise inside the plan's comparison, and an array put in place of a constraint gave
    numpy's ambiguous-truth error instead of the documented TypeError."""
    world, system, _ = cached_crowd
    before = outputs(world)
    system.up = np.array([0.0, 2.0, 0.2])
    assert isinstance(system.up, tuple) and abs(np.linalg.norm(system.up) - 1) < 1e-12
    world.update(1 / 60)
    assert_matches_fresh(world, system, before)
    with pytest.raises(TypeError, match="up: expected 3 numbers"):
        system.up = "up"
    with pytest.raises(TypeError, match="registry: expected a SolverRegistry or None"):
        system.registry = {"2BIK": None}
    ik = iks_of(world)[1]
    keep = ik.constraints[0]
    ik.constraints[0] = np.zeros(3)
    with pytest.raises(TypeError, match="entity 1, constraint 0: expected an IKConstraint, got ndarray"):
        world.update(1 / 60)
    ik.constraints[0] = keep
    world.update(1 / 60)
    assert_matches_fresh(world, system)


def test_a_system_serves_one_world(hill_terrain):
    """Found by a review: adding a system to a second world left it in the first one's
    systems, whose updates then solved the second world's entities."""
    system = InverseKinematicsSystem()
    first, second = World(terrain=hill_terrain), World(terrain=hill_terrain)
    first.add_system(system)
    with pytest.raises(ValueError, match="system: already added to another World"):
        second.add_system(system)
    assert system.world is first and not second.systems
    first.systems.remove(system)                  # taken out of the first: it may move
    assert second.add_system(system) is system and system.world is second


class _SameEffector:                            # a mixin comparing constraints by value
    def __eq__(self, other):
        return getattr(other, "effector", None) == self.effector

    __hash__ = object.__hash__


class _TunedSystem(InverseKinematicsSystem):
    __slots__ = ("budget",)


def test_system_pickles_with_a_subclass_slots_and_drops_caches_of_old_pickles(hill_terrain):
    import copy
    import pickle
    s = _TunedSystem(up=(0.0, 0.0, 2.0))
    s.budget = 42
    for s2 in (copy.copy(s), copy.deepcopy(s), pickle.loads(pickle.dumps(s))):
        assert s2.budget == 42 and s2.up == (0.0, 0.0, 1.0)
    # a pickle made before the caches were left out (and registry / up were plain
    # attributes): loaded now, the caches are dropped all the same
    world = World(terrain=hill_terrain)
    system = world.add_system(InverseKinematicsSystem())
    old = dict(vars(system))
    old["registry"], old["up"] = old.pop("_registry"), old.pop("_up")
    old["_state"] = old["_last"] = "a plan of another process"
    loaded = InverseKinematicsSystem.__new__(InverseKinematicsSystem)
    loaded.__setstate__(old)
    assert loaded._state is None and loaded._last is None
    assert loaded.registry is default_registry and loaded.up == (0.0, 1.0, 0.0)


class _SkinnedMesh(Mesh):
    __slots__ = ("skin",)


def test_a_mesh_subclass_is_the_entitys_mesh(hill_terrain):
    """Components were looked up by exact class: an entity with a SkinnedMesh(Mesh) was
    silently left out of the IK system (found by a review).  A subclass of Mesh fills the
    Mesh slot: solved, found by query(Mesh) and get_component(e, Mesh)."""
    world = World(terrain=hill_terrain)
    system = world.add_system(InverseKinematicsSystem())
    g = hill_terrain.raycast(np.array([[4.0, 50.0, 4.0]]), np.array([[0.0, -1.0, 0.0]]))
    at = (4.0, float(g.point[0, 1]) + 0.05, 4.0)          # feet 5 cm above the ground
    skinned = _SkinnedMesh(SK, position=at)
    plain = Mesh(SK, position=at)
    cons = lambda: InverseKinematics([IKConstraint(f"foot-{s}", k, offset=ANKLE, distance=(0, 0.3))  # noqa: E731
                                      for s in ("left", "right") for k in ("2BIK", "1BSA")])
    e = world.create_entity(skinned, cons())
    world.create_entity(plain, cons())
    world.update(1 / 60)
    assert system.frame.reports["2BIK"].written.all() and len(system.queues["2BIK"]) == 4
    np.testing.assert_array_equal(skinned.pose.local_rotations, plain.pose.local_rotations)
    assert world.get_component(e, Mesh) is skinned and world.get_component(e, _SkinnedMesh) is skinned
    assert [x[0] for x in world.query(_SkinnedMesh)] == [e] and len(world.query(Mesh)) == 2
    other = Mesh(SK)
    world.add_component(e, other)               # one Mesh per entity: it replaces the subclass
    assert world.get_component(e, _SkinnedMesh) is None and world.get_component(e, Mesh) is other
    assert world.remove_component(e, _SkinnedMesh) is None and world.remove_component(e, Mesh) is other
    assert world.get_component(e, "Mesh") is None and world.query(None) == []   # not classes
    # a world pickled when the subclass had a slot of its own: moved to the Mesh slot on load
    import pickle
    old = World(terrain=hill_terrain)
    e = old.create_entity(cons())
    old._entities[e][_SkinnedMesh] = _SkinnedMesh(SK, position=at)     # the earlier layout
    back = pickle.loads(pickle.dumps(old))
    assert list(back._entities[e]) == [InverseKinematics, Mesh]
    assert isinstance(back.get_component(e, Mesh), _SkinnedMesh) and len(back.query(InverseKinematics, Mesh)) == 1


def test_constraint_subclass_may_not_define_eq():
    """Constraints are tracked by identity; a subclass equal by value to another constraint
    passed for it and kept the problems on the old object (found by a review)."""
    with pytest.raises(TypeError, match="may not define __eq__"):
        class ByValue(IKConstraint):
            def __eq__(self, other):
                return isinstance(other, IKConstraint) and self.as_dict() == other.as_dict()

    with pytest.raises(TypeError, match="may not define __eq__"):
        class Mixed(_SameEffector, IKConstraint):   # inherited: refused alike (a review)
            __slots__ = ()

    class Tagged(IKConstraint):
        __slots__ = ("tag",)

    c = Tagged("foot-left", "1BSA")
    c.tag = "left sole"
    assert c != Tagged("foot-left", "1BSA") and c == c


def test_a_constraint_class_given_eq_after_it_was_made_is_refused_by_the_system(hill_terrain):
    """@dataclass adds __eq__ after the class exists (past IKConstraint's own check): the
    system refuses such a constraint, naming it, before anything is written."""
    import dataclasses

    class Later(IKConstraint):
        __slots__ = ()

    with pytest.raises(TypeError, match="may not define __eq__"):
        Later.__eq__ = lambda self, other: True      # what @dataclass(eq=True) does
    with pytest.raises(TypeError, match="may not define __eq__"):
        @dataclasses.dataclass(eq=True)
        class Data(IKConstraint):
            __slots__ = ()
    # forced past the metaclass (type.__setattr__): the system still refuses it when it plans
    type.__setattr__(Later, "__eq__", lambda self, other: True)
    Later.__hash__ = object.__hash__
    world = World(terrain=hill_terrain)
    world.add_system(InverseKinematicsSystem())
    mesh = Mesh(SK, position=(4.0, 1.0, 4.0))
    before = mesh.pose.local_rotations.copy()
    world.create_entity(mesh, InverseKinematics([Later("foot-left", offset=ANKLE)]))
    with pytest.raises(TypeError, match="entity 0, constraint 0: Later defines __eq__"):
        world.update(1 / 60)
    assert np.array_equal(mesh.pose.local_rotations, before)


def test_cache_keeps_no_errors(cached_crowd):
    """A bad state raises on every update while it lasts, and the fix is seen."""
    world, system, meshes = cached_crowd
    ik = iks_of(world)[4]
    sentinel = meshes[0].pose.local_rotations.copy()
    ik.constraints.append(IKConstraint("toe-left"))           # writes the shin, as foot-left
    for _ in range(2):
        with pytest.raises(ValueError, match="entity 4: constraints 0 and 4 .*both write one bone"):
            world.update(1 / 60)
        np.testing.assert_array_equal(meshes[0].pose.local_rotations, sentinel)
    ik.constraints.pop()
    world.update(1 / 60)
    assert_matches_fresh(world, system)
    meshes[2].animated.local_positions[1, 1] = np.inf          # values: checked every update
    for _ in range(2):
        with pytest.raises(ValueError, match=r"entity 2: animated.local_positions: bone 1"):
            world.update(1 / 60)
    meshes[2].animated.local_positions[1] = SK.rest_positions[1]
    world.update(1 / 60)
    assert_matches_fresh(world, system)


def test_frame_world_is_forward_kinematics_bit_for_bit(cached_crowd):
    """IKFrame.world() and the solvers' partial forward kinematics (their chains and the
    ancestors) give the very bits of the reference per-level forward kinematics."""
    from meep_ik.skeleton import _fk

    world, system, meshes = cached_crowd
    for m in meshes:               # rotations that are not unit, and a zero one
        m.animated.local_rotations *= F(1.5)
    meshes[1].animated.local_rotations[0] = 0.0
    world.update(1 / 60)
    f = system.frame
    wp, wr = _fk(f.parents, f._levels, f.local_positions[None].astype(np.float64),
                 f.local_rotations[None].astype(np.float64), f._root_pos[None], f._root_rot[None])
    gp, gr = f.world()
    np.testing.assert_array_equal(gp, wp[0])
    np.testing.assert_array_equal(gr, wr[0].astype(F))
    for _, _, batches in system._state.solves:
        for batch in batches:
            f.changed()
            sp, sr, rows = f._world_of(batch)
            np.testing.assert_array_equal(sp[rows], wp[0][batch.bones])
            np.testing.assert_array_equal(sr[rows], wr[0][batch.bones].astype(F))


class Copying(IKSolver):
    """Hands its inner solver a copy of the problem list: the solver then builds its rows,
    parameters and axes from the problems, and full forward kinematics (no prepared batch)."""

    def __init__(self, inner):
        self.inner, self.chain_length, self.calls = inner, inner.chain_length, 0

    def written_bones(self, bones):
        return self.inner.written_bones(bones)

    def solve(self, problems, frame):
        self.calls += 1
        return self.inner.solve(list(problems), frame)


def test_solvers_give_the_same_bits_without_the_prepared_batches(hill_terrain):
    specs, f2, f1 = crowd_specs(hill_terrain, 24, seed=23)
    reg = default_registry.copy()
    wrapped = {k: Copying(s) for k, s in reg.ordered()}
    for k, s in wrapped.items():
        reg.register(k, s, replace=True, order=reg._order[k])
    # the prepared batches run on the registry's solvers: subclasses keep the system off
    # its crowd tables (which cast one contact per leg; compared below)
    direct = default_registry.copy()
    for k, s in direct.ordered():
        direct.register(k, type("Own" + type(s).__name__, (type(s),), {})(), replace=True,
                        order=direct._order[k])
    world, system, meshes = build(hill_terrain, specs, f2, f1, registry=direct)
    world2, system2, meshes2 = build(hill_terrain, specs, f2, f1, registry=reg)
    world3, system3, meshes3 = build(hill_terrain, specs, f2, f1)
    for ik in iks_of(world)[::3] + iks_of(world2)[::3] + iks_of(world3)[::3]:
        ik.constraints[1].axis = (0.1, 1.0, 0.2)             # some own axes among the defaults
    for w in (world, world2, world3):
        w.update(1 / 60)
    assert system3.frame is not None and system._state.tables is False
    assert system3._state.tables                              # the default: crowd tables
    assert all(s.calls == 1 for s in wrapped.values())
    for m, m2, m3 in zip(meshes, meshes2, meshes3):
        np.testing.assert_array_equal(m.pose.local_rotations, m2.pose.local_rotations)
        # one contact per leg: the feet meet the same ground planes to float32 rounding
        assert np.abs(m.pose.local_rotations - m3.pose.local_rotations).max() <= 1e-6
    for key in ("2BIK", "1BSA"):
        r, r2, r3 = (s.frame.reports[key] for s in (system, system2, system3))
        np.testing.assert_array_equal(r.weight, r2.weight)
        np.testing.assert_array_equal(r.contacts.point, r2.contacts.point)
        np.testing.assert_array_equal(r.written, r3.written)
    np.testing.assert_array_equal(system.frame.reports["2BIK"].contacts.point,
                                  system3.frame.reports["2BIK"].contacts.point)


@settings(max_examples=15, deadline=None)
@given(ops=st.lists(st.tuples(st.sampled_from(["strength", "limit", "axis", "view", "animated",
                                               "values", "pop", "append", "remove", "add"]),
                              st.integers(0, 10**6)), min_size=1, max_size=6))
def test_cache_after_any_sequence_of_edits_equals_a_fresh_system(hill_terrain, ops):
    specs, f2, f1 = crowd_specs(hill_terrain, 8, seed=24)
    world, system, _ = build(hill_terrain, specs, f2, f1)
    world.update(1 / 60)
    rng = np.random.default_rng(0)
    for op, k in ops:
        ents = [e for e, *_ in world.query(InverseKinematics, Mesh)]
        if not ents:
            break
        e = ents[k % len(ents)]
        ik, mesh = world.get_component(e, InverseKinematics), world.get_component(e, Mesh)
        cs = ik.constraints
        if op == "strength" and cs:
            cs[k % len(cs)].strength = (k % 5) / 4
        elif op == "limit" and cs:
            cs[k % len(cs)].limit = (k % 7) / 10
        elif op == "axis" and cs:
            cs[k % len(cs)].axis = None if k % 2 else (0.0, 1.0, 0.3)
        elif op == "view":
            mesh.in_view = not mesh.in_view
        elif op == "animated":
            mesh.animated = leg_pose(rng)
        elif op == "values":
            mesh.animated.local_rotations[:] = leg_pose(rng).local_rotations
        elif op == "pop" and cs:
            cs.pop(k % len(cs))
        elif op == "append":
            side = "left" if k % 2 else "right"
            if not any(c.effector.value == f"foot-{side}" and c.solver == "1BSA" for c in cs):
                cs.append(IKConstraint(f"foot-{side}", "1BSA", offset=ANKLE))
        elif op == "remove":
            world.remove_entity(e)
        elif op == "add":
            s = specs[k % len(specs)]
            new = InverseKinematics()
            new.add({"effector": "foot-left", **f2})
            world.create_entity(Mesh(SK, s["animated"].copy(), position=s["position"],
                                     rotation=s["rotation"]), new)
        world.update(1 / 60)
        assert_matches_fresh(world, system)


# ------------------------------------------------------------- review: placement, up, norms
_SK_REVIEW = humanoid_skeleton()
_FOOT = _SK_REVIEW.bone_by_type("foot-left")


def _angle(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b)))


def _solve_one(terrain, mesh, constraints, **system_kw):
    world = World(terrain)
    system = world.add_system(InverseKinematicsSystem(**system_kw))
    world.create_entity(mesh, InverseKinematics(constraints))
    world.update(1 / 60)
    return system


def _flat_heightfield(h=0.0):
    return Terrain.from_heightfield(np.full((48, 48), h, np.float32), 0.25)


def _z_up_humanoid():
    """The Mixamo humanoid authored Z-up (as Blender / 3ds Max rigs are): model up = +Z."""
    to_z_up = R.from_euler("x", 90, degrees=True)
    sk = _SK_REVIEW
    return Skeleton(sk.names, sk.parents,
                    to_z_up.apply(sk.rest_positions.astype(np.float64)).astype(np.float32))


def test_default_1bsa_axis_keeps_a_flat_foot_flat_under_a_non_yaw_mesh_rotation():
    """A Z-up rig placed in the Y-up world by Mesh.rotation (-90 deg about X), standing in its
    rest pose with flat feet on flat ground: the default 1BSA axis is 'the bone-local direction
    that points world-up in the rest pose (a flat foot on flat ground stays flat)', so the foot
    must not turn.  It was taken in model space (model +Y, here world -Z) and the foot
    turned by ~1.55 rad (found by a review)."""
    sk = _z_up_humanoid()
    to_world = R.from_euler("x", -90, degrees=True)            # model +Z -> world +Y
    mesh = Mesh(sk, position=(5.0, 0.0, 5.0), rotation=to_world.as_quat())
    _, wr0 = mesh.world_pose(animated=True, dtype=np.float64)
    assert _angle(R.from_quat(wr0[_FOOT]).apply([0, 0, 1]), [0, 1, 0]) < 1e-6   # foot is flat
    system = _solve_one(_flat_heightfield(), mesh,
                       [IKConstraint("foot-left", "1BSA", offset=0.06, distance=(0, 0.3))])
    assert system.frame.reports["1BSA"].contacts.hit[0]
    _, wr = mesh.world_pose(dtype=np.float64)
    turned = (R.from_quat(wr0[_FOOT]).inv() * R.from_quat(wr[_FOOT])).magnitude()
    assert turned < 1e-4, f"flat foot on flat ground turned by {turned:.3f} rad"


def test_system_up_axis_other_than_y_still_finds_ground_contacts():
    """InverseKinematicsSystem(up=(0, 0, 1)) in a Z-up world (Z-up ground mesh, Z-up rig,
    feet 4 cm into the ground): contacts must be found and the feet placed.  The contact
    step's ground test was hard-coded to normal.y > 0, so every hit on Z-up ground was
    rejected and nothing was solved (found by a review)."""
    v = np.array([[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]], F)
    ground = Terrain.from_mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))
    mesh = Mesh(_z_up_humanoid(), position=(0.0, 0.0, -0.1))
    cons = [IKConstraint("foot-left", "2BIK", offset=0.06, distance=(0, 0.3)),
            IKConstraint("foot-left", "1BSA", offset=0.06, distance=(0, 0.3))]
    system = _solve_one(ground, mesh, cons, up=(0.0, 0.0, 1.0))
    assert system.frame.reports["2BIK"].contacts.hit.all()
    assert system.frame.reports["2BIK"].written.all()
    wp, _ = mesh.world_pose(dtype=np.float64)
    assert abs(wp[_FOOT, 2] - 0.06) < 1e-4


@pytest.mark.parametrize("norm", [0.99, 2.0])
def test_1bsa_with_a_non_unit_animated_foot_rotation_aligns_or_refuses(norm):
    """Animated local rotations that are not exactly unit (a lerp blend, norm 0.99) are
    accepted by Pose / Mesh and used normalised by forward kinematics and by 2BIK (which
    flags NON_UNIT_QUATERNION and still reaches).  1BSA at full weight must then still align
    the foot within 1e-4 rad (or refuse the pose with a ValueError).  They were misaligned by
    ~2(1 - norm) rad (7e-3 rad at norm 0.99; found by a review): the solver passed them raw
    to align_bones_to_terrain, which takes unit quaternions."""
    anim = Pose.rest(_SK_REVIEW)
    anim.local_rotations[_FOOT] = (R.from_euler("xz", [0.3, 0.2]).as_quat() * norm).astype(F)
    mesh = Mesh(_SK_REVIEW, anim, position=(5.0, -0.1, 5.0))
    try:
        system = _solve_one(_flat_heightfield(), mesh,
                           [IKConstraint("foot-left", "1BSA", offset=0.06, distance=(0, 0.3))])
    except ValueError:
        return
    rep = system.frame.reports["1BSA"]
    assert rep.weight[0] == 1.0
    _, wr = mesh.world_pose(dtype=np.float64)              # FK uses rotations normalised
    err = _angle(R.from_quat(wr[_FOOT]).apply([0, 1, 0]), rep.contacts.normal[0])
    assert err <= 1e-4, f"foot misaligned by {err:.2e} rad"


@pytest.mark.parametrize("scale", [1e-15, 1e-20, 1e20])
def test_2bik_uses_a_far_from_unit_local_rotation_normalised_as_forward_kinematics_does(scale):
    """A shin rotation scaled by 1e-15 or 1e20 places the bones as the unit one does (forward
    kinematics normalises it), so 2BIK must solve that limb the same way: it used to pass
    the rotation raw to the kernel, which takes |q|^2 <= 1e-30 as identity (the ankle then
    missed its contact by 0.13 m) and flags an overflowing |q|^2 as NON_FINITE (the limb was
    not written; found by a review).  Same contact, ankle on it, same solved pose."""
    shin = _SK_REVIEW.index("LeftLeg")
    q = np.array([math.sin(0.15), 0.0, 0.0, math.cos(0.15)])
    ground = Terrain.from_heightfield([[0.1 * i] * 64 for i in range(64)], spacing=0.5)
    got = []
    for s in (1.0, scale):
        anim = Pose.rest(_SK_REVIEW)
        anim.local_rotations[shin] = (q * s).astype(F)
        mesh = Mesh(_SK_REVIEW, anim, position=(4.0, 0.75, 5.0))
        system = _solve_one(ground, mesh, [IKConstraint("foot-left", "2BIK", distance=(5, 5))])
        rep = system.frame.reports["2BIK"]
        assert rep.written[0]
        wp, wr = mesh.world_pose(dtype=np.float64)
        assert np.linalg.norm(wp[_FOOT] - rep.contacts.point[0]) < 1e-5
        got.append(wr)
    np.testing.assert_allclose(got[1], got[0], atol=1e-6)


def test_1bsa_limit_beyond_float32_is_no_limit():
    """IKConstraint takes any finite limit >= 0; 1e39 (inf in float32) used to make the
    1BSA solver raise a ValueError about an inf limit (found by a review).  Any limit >= pi
    is no limit: the same pose as pi."""
    poses = []
    for limit in (math.pi, 1e39):
        mesh = Mesh(_SK_REVIEW, position=(4.0, 0.8, 5.0))
        slope = Terrain.from_heightfield([[0.1 * i] * 64 for i in range(64)], spacing=0.5)
        _solve_one(slope, mesh, [IKConstraint("foot-left", "1BSA", limit=limit)])
        poses.append(mesh.pose.local_rotations.copy())
    np.testing.assert_array_equal(poses[1], poses[0])
    assert not np.array_equal(poses[0], Mesh(_SK_REVIEW).pose.local_rotations)


def test_a_constraints_list_with_other_items_is_a_type_error_naming_the_entity():
    """A dict in InverseKinematics.constraints, or constraints set to None, raised an
    AttributeError / a bare TypeError from inside the system (found by a review): a
    TypeError naming the entity (and the item), nothing written, every frame until it is
    mended, and then the system runs again."""
    world = World(_flat_heightfield())
    world.add_system(InverseKinematicsSystem())
    ik = InverseKinematics([IKConstraint("foot-left")])
    mesh = Mesh(_SK_REVIEW, position=(5.0, 0.1, 5.0))
    world.create_entity(mesh, ik)
    world.update(1 / 60)
    for bad, match in (({"effector": "foot-left"}, r"entity 0, constraint 1: expected an "
                        r"IKConstraint, got dict; ik.add"),
                       (None, r"entity 0: InverseKinematics.constraints is a NoneType")):
        if bad is None:
            ik.constraints = None
        else:
            ik.constraints.append(bad)
        mesh.pose.local_rotations[:] = 0.5
        for _ in range(2):
            with pytest.raises(TypeError, match=match):
                world.update(1 / 60)
        assert (mesh.pose.local_rotations == 0.5).all()
        ik.constraints = [IKConstraint("foot-left")]
        world.update(1 / 60)
        assert not (mesh.pose.local_rotations == 0.5).all()


def test_a_read_only_animated_pose_is_accepted_a_read_only_output_pose_is_not():
    """IK only reads a mesh's animated pose: read-only arrays there (memory-mapped clips) are
    accepted and give the same result; the output pose must be writable (it was the other
    way round for the animated pose, with a message saying the solver writes it)."""
    ground = _flat_heightfield()
    cons = [IKConstraint("foot-left", "2BIK", distance=(0, 0.5)),
            IKConstraint("foot-left", "1BSA", distance=(0, 0.5))]
    ref = Mesh(_SK_REVIEW, position=(5.0, 0.1, 5.0))
    _solve_one(ground, ref, cons)
    lp, lr = _SK_REVIEW.rest_positions.copy(), _SK_REVIEW.rest_rotations.copy()
    lp.setflags(write=False)
    lr.setflags(write=False)
    mesh = Mesh(_SK_REVIEW, Pose(lp, lr), position=(5.0, 0.1, 5.0))
    _solve_one(ground, mesh, cons)
    np.testing.assert_array_equal(mesh.pose.local_rotations, ref.pose.local_rotations)
    with pytest.raises(ValueError, match="pose.local_rotations: the solver writes into this array"):
        Mesh(_SK_REVIEW, pose=Pose(lp.copy(), lr))


def test_system_and_constraint_arguments_are_checked_by_name():
    with pytest.raises(TypeError, match="up: expected 3 numbers"):
        InverseKinematicsSystem(up="abc")
    with pytest.raises(TypeError, match="registry: expected a SolverRegistry"):
        InverseKinematicsSystem(registry={})
    # a finite direction whose norm overflows float64 is still a direction
    c = IKConstraint("foot-left", "1BSA", axis=(1e300, 1e300, 0.0))
    np.testing.assert_allclose(c.axis, [math.sqrt(0.5), math.sqrt(0.5), 0.0], rtol=1e-7)
    # ... also when the norm itself does not fit (1.5e308 twice: refused, and an up axis of
    # 1e308 twice stored as zeros; found by a review), and a tiny one (1e-300) too
    for v in ((1.5e308, 1.5e308, 0.0), (1e-300, 1e-300, 0.0)):
        c = IKConstraint("foot-left", "1BSA", axis=v)
        np.testing.assert_allclose(c.axis, [math.sqrt(0.5), math.sqrt(0.5), 0.0], rtol=1e-7)
        np.testing.assert_allclose(InverseKinematicsSystem(up=v).up,
                                   [math.sqrt(0.5), math.sqrt(0.5), 0.0], rtol=1e-12)
    for bad in ((0.0, 0.0, 0.0), (math.inf, 1.0, 0.0), (math.nan, 1.0, 0.0)):
        with pytest.raises(ValueError, match="up: expected a finite non-zero 3-vector"):
            InverseKinematicsSystem(up=bad)
        with pytest.raises(ValueError, match="axis: expected a finite non-zero direction"):
            IKConstraint("foot-left", "1BSA", axis=bad)


def test_a_replacement_solver_that_compares_equal_still_replaces_the_old_one():
    """The plan compared the registry's solvers with ==: a dataclass solver replaced by an
    equal new instance kept running the old one, and one with an array field made update()
    raise inside the comparison (found by a review).  Solvers are compared by identity."""
    import dataclasses

    @dataclasses.dataclass(eq=True)
    class Gain(IKSolver):
        gain: np.ndarray
        chain_length: int = 1
        calls: list = dataclasses.field(default_factory=list, compare=False)

        def solve(self, problems, frame):
            self.calls.append(float(self.gain[0]))

    reg = default_registry.copy()
    old = reg.register("gain", Gain(np.ones(3)), order=20)
    world = World(_flat_heightfield())
    world.add_system(InverseKinematicsSystem(registry=reg))
    world.create_entity(Mesh(_SK_REVIEW),
                        InverseKinematics([IKConstraint("hips", "gain", registry=reg)], registry=reg))
    world.update(1 / 60)
    new = reg.register("gain", Gain(np.ones(3)), order=20, replace=True)
    world.update(1 / 60)
    assert old.calls == [1.0] and new.calls == [1.0]


def test_replacing_a_solver_without_an_order_keeps_its_place():
    """register(key, solver, replace=True) moved the key after every other solver (2BIK then
    ran after 1BSA: another pose; found by a review); without ``order`` it keeps its place."""
    reg = default_registry.copy()
    before = [k for k, _ in reg.ordered()]
    reg.register("2BIK", TwoBoneInverseKinematicsSolver(parallel=True), replace=True)
    assert [k for k, _ in reg.ordered()] == before
    poses = []
    for registry in (default_registry, reg):
        mesh = Mesh(_SK_REVIEW, position=(5.0, 0.1, 5.0))
        _solve_one(_flat_heightfield(), mesh, [IKConstraint("foot-left", "2BIK", distance=(0, 0.5)),
                                               IKConstraint("foot-left", "1BSA", distance=(0, 0.5))],
                   registry=registry)
        poses.append(mesh.pose.local_rotations.copy())
    np.testing.assert_array_equal(poses[0], poses[1])


def test_reports_without_contacts_concatenate_over_dependency_batches():
    """A custom solver's SolveReport without contacts, on a queue split into batches (foot,
    then toe of one entity), made update() raise in SolveReport.concatenate (found by a
    review)."""
    class Own(IKSolver):
        chain_length = 1

        def solve(self, problems, frame):
            n = len(problems)
            return SolveReport(None, np.ones(n, np.float32), np.zeros(n, bool))

    reg = SolverRegistry()
    reg.register("own", Own())
    world = World(_flat_heightfield())
    system = world.add_system(InverseKinematicsSystem(registry=reg))
    world.create_entity(Mesh(_SK_REVIEW), InverseKinematics(
        [IKConstraint("foot-left", "own", registry=reg), IKConstraint("toe-left", "own", registry=reg)],
        registry=reg))
    world.update(1 / 60)
    rep = system.frame.reports["own"]
    assert rep.contacts is None and rep.weight.shape == (2,)


# ------------------------------------------------------------------ shards and processes

def _crowd(idx, n=300, terrain=None):
    """World of the crowd members ``idx`` (of ``n``, each with its own seeded pose, place and
    lift above the ground), on ``terrain``."""
    rng = np.random.default_rng(3)
    xz = rng.uniform(1.0, 10.0, (n, 2))
    lift = rng.uniform(-0.15, 0.2, n)
    jitter = rng.normal(scale=0.15, size=(n, len(SK), 4)) * [1, 1, 1, 0]
    g = terrain.raycast(np.column_stack([xz[:, 0], np.full(n, 20.0), xz[:, 1]]),
                        np.tile([0.0, -1.0, 0.0], (n, 1)))
    rest = Pose.rest(SK)
    w = World(terrain=terrain)
    w.add_system(InverseKinematicsSystem())
    for i in idx:
        q = rest.local_rotations.astype(np.float64) + jitter[i]
        q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(F)
        ik = InverseKinematics([IKConstraint(f"foot-{s}", so, offset=ANKLE, distance=(0.0, 0.3))
                                for s in ("left", "right") for so in ("2BIK", "1BSA")])
        w.create_entity(Mesh(SK, Pose(rest.local_positions.copy(), q),
                             position=(xz[i, 0], g.point[i, 1] + lift[i], xz[i, 1])), ik)
    return w


def _poses(world):
    return [np.concatenate([m.pose.local_positions.ravel(), m.pose.local_rotations.ravel()])
            for _, m in world.query(Mesh)]


def test_crowd_in_shards_is_the_crowd_in_one_world():
    """Batch == loop of singles at the ECS level: a crowd split over several worlds (one of a
    single entity) gets the same bits as in one world, so a crowd can be spread over
    processes or machines without changing a pose."""
    t = hills()
    whole = _crowd(range(300), terrain=t)
    whole.update(1 / 60)
    rep = whole.systems[0].frame.reports
    assert 150 < rep["2BIK"].written.sum() < 600 and rep["1BSA"].written.sum() > 100
    parts = []
    for r in (range(0, 120), range(120, 121), range(121, 300)):
        w = _crowd(r, terrain=t)
        w.update(1 / 60)
        parts += _poses(w)
    assert all(map(np.array_equal, _poses(whole), parts))


_CHILD_WORLD = r"""
import pickle, sys
import numpy as np
from meep_ik.ecs import Mesh, register_solver, default_registry
from meep_ik.ecs._epoch import EPOCH
world, counters = pickle.loads(sys.stdin.buffer.read())
# the change counters are per process: another process's history can bring them to any
# value, here to those the pickled world's last plan was made at, less the one step below
EPOCH.world, EPOCH.view, EPOCH.buffers, EPOCH.fields, EPOCH.params = counters
EPOCH.buffers -= 1
mesh = world.query(Mesh)[0][1]
mesh.pose = mesh.pose.copy()                 # a new output pose: the counter steps back up
mesh.pose.local_rotations[:] = 0.5
# the unpickled system uses this process's global registry (a solver registered here runs)
calls = []
inner = default_registry.get("1BSA")
class Counting(type(inner)):
    def solve(self, problems, frame):
        calls.append(len(problems))
        return inner.solve(problems, frame)
register_solver("1BSA", Counting(), replace=True)
world.update(1 / 60)
poses = [np.concatenate([m.pose.local_positions.ravel(), m.pose.local_rotations.ravel()])
         for _, m in world.query(Mesh)]
sys.stdout.buffer.write(pickle.dumps((poses, calls)))
"""


def test_world_pickled_after_an_update_solves_in_another_process():
    """A World (its terrain, entities and system) pickles into another process and solves
    there to the same bits.  The system's caches do not travel (found by a review: a world
    pickled after an update, in a process whose change counters met the plan's values,
    ignored a Pose assigned there and wrote the old one), and it uses that process's solver
    registry."""
    import pickle
    import subprocess
    import sys

    from meep_ik.ecs._epoch import EPOCH

    t = hills()
    world = _crowd(range(40), terrain=t)
    # the child runs its 1BSA through a subclass (the registry's solver path, not the crowd
    # tables, which share one contact per leg): so does this process, for the same bits
    inner = default_registry.get("1BSA")
    default_registry.register("1BSA", type("Own", (type(inner),), {})(), replace=True)
    try:
        _pickled_world_checks(world, t, pickle, subprocess, sys, EPOCH)
    finally:
        default_registry.register("1BSA", inner, replace=True)


def _pickled_world_checks(world, t, pickle, subprocess, sys, EPOCH):
    world.update(1 / 60)
    mesh = world.query(Mesh)[0][1]
    mesh.pose = mesh.pose.copy()                 # the plan of the next update: counters moved
    world.update(1 / 60)
    want = _poses(world)
    counters = (EPOCH.world, EPOCH.view, EPOCH.buffers, EPOCH.fields, EPOCH.params)
    blob = pickle.dumps((world, counters))
    p = subprocess.run([sys.executable, "-c", _CHILD_WORLD], input=blob, capture_output=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr.decode()[-3000:]
    got, calls = pickle.loads(p.stdout)
    assert all(map(np.array_equal, want, got))   # entity 0's new pose written, all the same
    assert calls == [80]                         # 40 entities x 2 feet, through the child's solver
    # in this process: a copy is one more world, solving alike, sharing the global registry
    twin = pickle.loads(pickle.dumps(world))
    assert twin.systems[0].registry is default_registry
    assert twin.query(InverseKinematics)[0][1].constraints[0]._registry is default_registry
    twin.update(1 / 60)
    assert all(map(np.array_equal, want, _poses(twin)))


class _TaggedConstraint(IKConstraint):
    __slots__ = ("tag",)


class _NotedConstraint(IKConstraint):           # no __slots__: a __dict__ of its own
    pass


def test_constraint_pickles_with_every_field():
    """Also a subclass's: its own __slots__ name only its new fields, and one without
    __slots__ keeps the rest in a __dict__ (every protocol, copy, deepcopy)."""
    import copy
    import pickle
    kw = dict(offset=0.1, distance=(0.05, 0.2), strength=0.5, limit=1.0, axis=(0.0, 0.0, 2.0))
    c = IKConstraint("foot-left", "1BSA", **kw)
    t = _TaggedConstraint("foot-left", "1BSA", **kw)
    t.tag = "sole"
    d = _NotedConstraint("foot-left", "1BSA", **kw)
    d.note = 3
    for one in (c, t, d):
        copies = [pickle.loads(pickle.dumps(one, protocol=p)) for p in range(6)]
        for c2 in copies + [copy.deepcopy(one), copy.copy(one)]:
            assert type(c2) is type(one) and repr(c2) == repr(c) and c2._row == c._row
            assert getattr(c2, "tag", None) == getattr(one, "tag", None)
            assert getattr(c2, "note", None) == getattr(one, "note", None)
            c2.offset = 0.3                      # a working constraint: setters still check
            with pytest.raises(ValueError, match="strength"):
                c2.strength = 2.0


def test_clamp_rotation_delta_refuses_non_finite_rotations():
    """A NaN row in ``old`` returned ``new`` unclamped, the limit ignored (found by a review)."""
    old = np.tile(np.array([0, 0, 0, 1], F), (3, 1))
    new = np.tile(np.array([0, 0.7071, 0, 0.7071], F), (3, 1))
    for name, bad in (("old", old.copy()), ("new", new.copy())):
        bad[2, 3] = np.nan
        args = (bad, new) if name == "old" else (old, bad)
        with pytest.raises(ValueError, match=f"{name}: contains NaN or inf"):
            clamp_rotation_delta(*args, 0.3)


def test_crowd_tables_output_views_and_a_frame_without_terrain():
    """On crowd tables the output poses are views of table rows; a later frame without
    terrain (the registry path) writes the animated pose into those same arrays."""
    heights = [[0.1 * i] * 64 for i in range(64)]
    world = World(terrain=Terrain.from_heightfield(heights, spacing=0.5))
    system = world.add_system(InverseKinematicsSystem())
    rig = humanoid_skeleton()
    meshes = []
    for i in range(5):
        ik = InverseKinematics([IKConstraint(f"foot-{side}", solver, offset=0.06, distance=(0, 0.3))
                                for side in ("left", "right") for solver in ("2BIK", "1BSA")])
        meshes.append(Mesh(rig, position=(4 + 0.25 * i, 0.8 + 0.05 * i, 5 + i % 10)))
        world.create_entity(meshes[-1], ik)
    world.update(1 / 60)
    assert system._state.tables
    rows = meshes[0].pose.local_rotations
    assert rows.base is not None                          # a view of the table
    assert not np.array_equal(rows, meshes[0].animated.local_rotations)
    world.terrain = None
    world.update(1 / 60)
    for m in meshes:
        np.testing.assert_array_equal(m.pose.local_rotations, m.animated.local_rotations)


def test_an_animated_pose_viewing_another_entitys_table_row_is_still_refused():
    """On crowd tables the output poses are row views of a table; an animated pose made a
    view of such a row (another entity's output) must still be named, not slip through."""
    world = World(_flat_heightfield())
    world.add_system(InverseKinematicsSystem())
    a, b = Mesh(_SK_REVIEW, position=(5.0, 0.1, 5.0)), Mesh(_SK_REVIEW, position=(6.0, 0.1, 5.0))
    for m in (a, b):
        world.create_entity(m, InverseKinematics([IKConstraint("foot-left")]))
    world.update(1 / 60)
    assert a.pose.local_rotations.base is not None          # a view of a table row
    b.animated.local_rotations = a.pose.local_rotations[:]   # another view of that row
    with pytest.raises(ValueError, match="shares memory"):
        world.update(1 / 60)
