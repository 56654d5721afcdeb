"""Terrain adaptation of the crowd frame: hips, foot locking, ground-relative feet.

The real CMU walk (assimp-testmodels' 01_01.bvh) played by a crowd over the real elevation
model (matplotlib's Jacksboro DEM at 0.5 m cells) and over procedural slopes, measured at
the frames where the source foot is planted; flat ground against the animation; each
option against the frame without it; the frame against itself (parallel / serial, mesh /
height grid, one / many, add / remove); bad options.
"""
import dataclasses
import functools
import math
import os
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from meep_ik import Adaptation, Crowd, Terrain
from meep_ik.skeleton import Skeleton, humanoid_skeleton

CMU_BVH = "/usr/share/assimp/models/BVH/01_01.bvh"
CMU_UNIT = 0.0564
STEP = 2                    # the 120 fps clip played at 60 fps
DT = STEP / 120
UP = np.array([0.0, 1.0, 0.0])
needs_cmu = pytest.mark.skipif(not os.path.exists(CMU_BVH),
                               reason="assimp-testmodels (the CMU clip) is not installed")


@functools.lru_cache(None)
def cmu():
    from meep_ik.bvh import read_bvh
    return read_bvh(CMU_BVH, scale=CMU_UNIT)


@functools.lru_cache(None)
def dem():
    from matplotlib import cbook
    h = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float32)
    h = (h - h.min()) * np.float32(0.5 / 74.5)
    return Terrain.from_heightfield(h, spacing=0.5), (20.0, 0.5 * (min(h.shape) - 1) - 20.0)


@functools.lru_cache(None)
def slope(degrees, backend="heightfield"):
    """A plane rising along +x at ``degrees``, 100 m square."""
    n, sp = 201, 0.5
    x = np.arange(n)[:, None] * sp + 0.0 * np.arange(n)[None, :]
    h = (math.tan(math.radians(degrees)) * x).astype(np.float32)
    return Terrain.from_heightfield(h, spacing=sp, backend=backend), (40.0, 60.0)


def ground_under(terrain, p):
    """Ground point and normal straight under each point of ``p`` (..., 3)."""
    flat = p.reshape(-1, 3)
    g = terrain.raycast(flat + [0.0, 100.0, 0.0], np.tile(-UP, (len(flat), 1)))
    assert g.hit.all()
    return g.point.reshape(p.shape), g.normal.reshape(p.shape)


def walk(terrain, extent, adaptation=Adaptation(), m=8, frames=180, seed=7, **kw):
    """``m`` characters playing the CMU walk from their own start frames and headings; the
    root travel of the clip moves the root (its floor on the ground under the hips).
    Returns per frame (F, m, L, 3) source / output ankles (world, FK of the animated and
    output poses), hip heights, the results, and the crowd."""
    clip = cmu()
    rig = clip.skeleton
    rng = np.random.default_rng(seed)
    c = Crowd(rig, m, terrain=terrain, adaptation=adaptation, **kw)
    start = rng.integers(0, clip.n_frames - STEP * frames - 1, m)
    yaw = rng.uniform(-np.pi, np.pi, m)
    origin = rng.uniform(extent[0], extent[1], (m, 2))
    cy, sy = np.cos(yaw), np.sin(yaw)
    c.root_rotations[:] = np.c_[np.zeros(m), np.sin(yaw / 2), np.zeros(m), np.cos(yaw / 2)]
    feet = c.leg_bones[:, 2]
    rec = {k: [] for k in ("src", "out", "hip_src", "hip_out", "root", "drop", "planted",
                           "lockw", "placed", "foot_src", "foot_out", "normal")}
    for f in range(frames):
        k = start + STEP * f
        d = clip.local_positions[k, 0] - clip.local_positions[start, 0]
        x = origin[:, 0] + cy * d[:, 0] + sy * d[:, 2]
        z = origin[:, 1] - sy * d[:, 0] + cy * d[:, 2]
        g, _ = ground_under(terrain, np.c_[x, np.zeros(m), z])
        lp = clip.local_positions[k].copy()
        lp[:, 0, [0, 2]] = 0.0
        c.animated_positions[:] = lp
        c.animated_rotations[:] = clip.local_rotations[k]
        c.root_positions[:] = np.c_[x, g[:, 1], z]
        c.update(DT)
        rp, rr = c.root_positions, c.root_rotations
        ps, qs = rig.forward_kinematics(c.animated_positions, c.animated_rotations, rp, rr,
                                        dtype=np.float64)
        po, qo = rig.forward_kinematics(c.pose_positions, c.pose_rotations, rp, rr,
                                        dtype=np.float64)
        r = c.results
        rec["src"].append(ps[:, feet])
        rec["out"].append(po[:, feet])
        rec["foot_src"].append(qs[:, feet])
        rec["foot_out"].append(qo[:, feet])
        rec["hip_src"].append(ps[:, 0, 1])
        rec["hip_out"].append(po[:, 0, 1])
        rec["root"].append(rp.copy())
        rec["drop"].append(r.hip_drop.copy())
        rec["planted"].append(r.planted.copy())
        rec["lockw"].append(r.lock_weight.copy())
        rec["placed"].append(r.two_bone_written & (r.two_bone_weight >= 1.0))
        rec["normal"].append(r.normal.copy())
    return {k: np.array(v) for k, v in rec.items()}, c


def source_planted(rec):
    """Foot-frames where the source foot is planted: the ankle within 2 cm of its lowest
    height above the floor and slower than 0.2 m/s in the ground plane (F, m, L)."""
    h = rec["src"][..., 1] - rec["root"][:, :, None, 1]
    v = np.full(h.shape, np.inf)
    v[1:] = np.linalg.norm(np.diff(rec["src"][..., [0, 2]], axis=0), axis=-1) / DT
    return (h <= h.min(axis=0, keepdims=True) + 0.02) & (v <= 0.2)


def sole_error(rec, terrain):
    """The output ankle's height over the ground under it, along the ground normal, minus
    the source ankle's height over its floor (F, m, L): 0 for a foot placed as animated."""
    g, n = ground_under(terrain, rec["out"])
    h = rec["src"][..., 1] - rec["root"][:, :, None, 1]
    return np.einsum("fmlc,fmlc->fml", rec["out"] - g, n) - h


def phases(mask):
    """(character, leg, first, end) of every run of True along the frame axis of (F, m, L)."""
    F, m, L = mask.shape
    out = []
    for i in range(m):
        for leg in range(L):
            f = 0
            while f < F:
                if mask[f, i, leg]:
                    g = f
                    while g < F and mask[g, i, leg]:
                        g += 1
                    out.append((i, leg, f, g))
                    f = g
                else:
                    f += 1
    return out


def phase_slide(path, mask):
    """The most a point's ground-plane position moves from the start of each run of
    ``mask`` (``path`` (F, m, L, 3)), per run."""
    return np.array([np.linalg.norm(path[f:g, i, leg][:, [0, 2]] - path[f, i, leg, [0, 2]],
                                    axis=1).max() for i, leg, f, g in phases(mask)])


def hip_jerk(y):
    """Largest third difference of a height track (F, m), metres per frame^3."""
    return np.abs(np.diff(y, 3, axis=0)).max()


def quat_angle(q, r):
    d = np.abs(np.sum(q * r, axis=-1))
    return 2 * np.arccos(np.clip(d, -1.0, 1.0))


def contact_figures(terrain, extent, adaptation=Adaptation(), **kw):
    rec, c = walk(terrain, extent, adaptation, **kw)
    planted = source_planted(rec)
    err = np.abs(sole_error(rec, terrain))[planted]
    placed = (rec["placed"] & (np.abs(sole_error(rec, terrain)) < 0.01))[planted]
    locked = rec["lockw"] >= 1.0
    return rec, planted, err, placed, locked


# ------------------------------------------------------------------ real motion, real ground

@needs_cmu
@pytest.mark.parametrize("ground", ["dem", 0, 10, 20, 30])
def test_planted_feet_on_real_and_sloped_ground(ground):
    terrain, extent = dem() if ground == "dem" else slope(ground)
    rec, planted, err, placed, locked = contact_figures(terrain, extent)
    assert planted.sum() > 500
    assert np.percentile(err, 95) < 0.01                  # sole on the ground, p95 < 1 cm
    assert placed.mean() >= 0.99                          # >= 99% placed at full weight
    slide = phase_slide(rec["out"], locked)
    assert len(slide) > 20 and slide.max() <= 1e-3        # a locked foot moves <= 1 mm
    # the hips' vertical jerk: the source's, plus that of the drop (bounded: the drop is a
    # critically damped follower, at most 1 m/s)
    assert hip_jerk(rec["hip_out"]) <= hip_jerk(rec["hip_src"]) + 0.02
    assert np.abs(np.diff(rec["drop"], axis=0)).max() <= 1.0 * DT + 1e-12
    assert (rec["drop"] >= 0).all()


@needs_cmu
def test_flat_ground_at_the_mocap_floor_is_the_animation():
    terrain, extent = slope(0)
    rec, c = walk(terrain, extent, Adaptation(lock=None))
    assert np.abs(rec["out"] - rec["src"]).max() <= 1e-5
    assert np.abs(rec["hip_out"] - rec["hip_src"]).max() <= 1e-5
    assert quat_angle(rec["foot_out"], rec["foot_src"]).max() <= 1e-4
    assert rec["drop"].max() <= 1e-9
    np.testing.assert_allclose(c.pose_rotations, c.animated_rotations, atol=1e-5)
    np.testing.assert_allclose(c.pose_positions, c.animated_positions, atol=1e-5)


@needs_cmu
def test_flat_ground_locking_moves_only_planted_feet_by_the_clips_own_slide():
    terrain, extent = slope(0)
    rec, _ = walk(terrain, extent)
    moved = np.linalg.norm((rec["out"] - rec["src"])[..., [0, 2]], axis=-1)
    lockw = rec["lockw"]
    assert np.abs(rec["out"] - rec["src"])[lockw == 0].max() <= 1e-5
    assert moved.max() > 1e-3                             # the locks did hold feet back
    # a locked foot is held at its landing point: it is off the animation by no more than
    # how far the clip's own foot slid since then
    for i, leg, f, g in phases(lockw > 0):
        own = np.linalg.norm(rec["src"][f:g, i, leg][:, [0, 2]] - rec["src"][f, i, leg, [0, 2]],
                             axis=1)
        assert (moved[f:g, i, leg] <= own + 1e-5).all()


# ------------------------------------------------------------------ each option earns its place

@needs_cmu
def test_without_hips_downhill_feet_do_not_reach():
    terrain, extent = dem()
    _, _, err, placed, _ = contact_figures(terrain, extent, Adaptation(hips=False))
    assert np.percentile(err, 95) > 0.01 or placed.mean() < 0.99


@needs_cmu
def test_without_locking_planted_feet_skate():
    terrain, extent = dem()
    rec, planted, *_ = contact_figures(terrain, extent, Adaptation(lock=None))
    assert phase_slide(rec["out"], planted).max() > 5e-3


@needs_cmu
@pytest.mark.parametrize("deg", [10, 25])
def test_ground_relative_feet_keep_the_clips_rotation_tilted_onto_the_slope(deg):
    terrain, extent = slope(deg)
    rec, c = walk(terrain, extent, Adaptation(lock=None), m=4, frames=40)
    n = rec["normal"]
    # expected: the tilt from up onto the normal, times the animated world rotation
    axis = np.cross(UP, n)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    ang = np.arcsin(np.clip(s, 0, 1))
    tilt = np.concatenate([axis / s * np.sin(ang / 2), np.cos(ang / 2)], axis=-1)
    q = rec["foot_src"]
    v, w = tilt[..., :3], tilt[..., 3:]
    want = np.concatenate([w * q[..., :3] + q[..., 3:] * v + np.cross(v, q[..., :3]),
                           w * q[..., 3:] - np.sum(v * q[..., :3], -1, keepdims=True)], -1)
    assert quat_angle(rec["foot_out"], want).max() < 2e-3
    # without it, the foot turns with the shin; Meep's alignment loses the heel-toe roll
    for feet in (None, "align"):
        other, _ = walk(terrain, extent, Adaptation(lock=None, feet=feet), m=4, frames=40)
        assert quat_angle(other["foot_out"], want).max() > math.radians(3)


def one_standing(terrain, adaptation, x=50.0, z=50.0, bend=0.0, **kw):
    """One humanoid standing at (x, z) on the ground (knees bent by ``bend`` radians)."""
    sk = humanoid_skeleton()
    c = Crowd(sk, 1, terrain=terrain, adaptation=adaptation, **kw)
    g, _ = ground_under(terrain, np.array([[x, 0.0, z]]))
    c.root_positions[:] = g
    if bend:
        q = sk.rest_rotations.copy()
        for name, a in (("LeftUpLeg", -bend), ("LeftLeg", 2 * bend), ("LeftFoot", -bend),
                        ("RightUpLeg", -bend), ("RightLeg", 2 * bend), ("RightFoot", -bend)):
            q[sk.index(name)] = [math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)]
        c.animated_rotations[:] = q
    return c, sk


def world(c, sk, pose=True):
    lp, lr = ((c.pose_positions, c.pose_rotations) if pose
              else (c.animated_positions, c.animated_rotations))
    return sk.forward_kinematics(lp, lr, c.root_positions, c.root_rotations, dtype=np.float64)


def ledge(drop, x_edge=10.025):
    """Flat ground at 0 for x < x_edge, ``drop`` metres lower beyond (a 5 cm ramp between
    the grid points either side), 20 m square."""
    n, sp = 401, 0.05
    x = np.arange(n)[:, None] * sp + 0.0 * np.arange(n)[None, :]
    return Terrain.from_heightfield(np.where(x < x_edge, 0.0, -drop).astype(np.float32),
                                    spacing=sp)


def test_hip_speed_and_smoothing_on_a_step_down():
    terrain = ledge(0.3)
    out = {}
    for name, ad in (("limited", Adaptation(lock=None, hip_speed=0.6, hip_smoothing=0.0)),
                     ("free", Adaptation(lock=None, hip_speed=100.0, hip_smoothing=0.0)),
                     ("smooth", Adaptation(lock=None, hip_speed=100.0, hip_smoothing=0.1))):
        c, sk = one_standing(terrain, ad, x=9.9, z=10.0, bend=0.3)   # feet before the ledge
        c.update(DT)
        assert c.results.hip_drop[0] == 0.0
        c.root_positions[:, 0] += 0.1                     # now the left foot is beyond it
        seq = []
        for _ in range(8):
            c.update(DT)
            seq.append(float(c.results.hip_drop[0]))
        out[name] = np.array(seq)
    assert out["free"][0] == pytest.approx(0.3, abs=1e-6)
    steps = np.diff(np.r_[0.0, out["limited"]])
    assert steps.max() <= 0.6 * DT + 1e-12 and out["limited"][-1] > 0.05
    # smoothed: it gets there too, but only a reach-forced part at once (the hip must go
    # low enough for the foot to reach without the knee damping)
    assert out["smooth"][0] < out["free"][0] and out["smooth"][-1] > 0.2


def test_knee_damping_approaches_full_extension_softly():
    # no hips: the ground falls away under a standing character; the ankle follows it down,
    # the leg straightening; the damped leg never snaps straight
    ext = {}
    for soften in (0.0, 0.05):
        reach = []
        for depth in np.linspace(0.0, 0.2, 21):
            terrain = ledge(float(depth), x_edge=0.0)     # all ground at -depth
            c, sk = one_standing(terrain, Adaptation(lock=None, hips=False, knee_soften=soften),
                                 x=10.0, z=10.0, bend=0.25)
            c.root_positions[:, 1] = 0.0                  # the floor stays at 0
            c.update(DT)
            p, _ = world(c, sk)
            reach.append(np.linalg.norm(p[0, sk.index("LeftFoot")] - p[0, sk.index("LeftUpLeg")]))
        ext[soften] = np.array(reach)
    limb = 2 * 0.44 * 0.99768 * math.hypot(1.0, 0.03 / (0.44 * 0.99768)) - 1e-3
    assert ext[0.0].max() == pytest.approx(limb, abs=1e-4)            # snaps straight
    assert ext[0.05].max() < limb - 2e-3                              # stays soft
    assert (np.diff(ext[0.05]) >= -1e-7).all()                         # and monotone


def kinked(deg=20.0):
    """A ridge along x = 50: up at ``deg`` before it, down after."""
    n, sp = 201, 0.5
    x = np.arange(n)[:, None] * sp + 0.0 * np.arange(n)[None, :]
    t = math.tan(math.radians(deg))
    return Terrain.from_heightfield((t * (25.0 - np.abs(x - 50.0))).astype(np.float32),
                                    spacing=sp)


def test_foot_rate_limits_the_tilt_across_a_ridge():
    terrain = kinked(20.0)
    seqs = {}
    for rate in (2.0, 1000.0):
        c, sk = one_standing(terrain, Adaptation(lock=None, foot_rate=rate), x=49.6)
        _, q = world(c, sk)
        c.update(DT)
        prev = world(c, sk)[1][0, sk.index("LeftFoot")]
        turns = []
        for _ in range(12):
            c.root_positions[:, 0] += 0.1
            g, _ = ground_under(terrain, c.root_positions.copy())
            c.root_positions[:, 1] = g[:, 1]
            c.update(DT)
            now = world(c, sk)[1][0, sk.index("LeftFoot")]
            turns.append(quat_angle(now, prev))
            prev = now
        seqs[rate] = np.array(turns)
    assert seqs[1000.0].max() > math.radians(30)          # the normal flips by 40 degrees
    assert seqs[2.0].max() <= 2.0 * DT + 1e-6


def test_plant_channels_lock_the_feet_they_name():
    terrain, _ = slope(10)
    c, sk = one_standing(terrain, Adaptation(lock="channels"))
    foot = sk.index("LeftFoot")
    c.plant_channels[:] = [[True, False]]
    c.update(DT)
    start = world(c, sk)[0][0, [foot, sk.index("RightFoot")]]
    for _ in range(10):                                   # the animation slides both feet
        c.animated_positions[:, 0, 0] += 0.01
        c.update(DT)
    now = world(c, sk)[0][0, [foot, sk.index("RightFoot")]]
    assert np.linalg.norm((now - start)[0, [0, 2]]) <= 1e-5          # held
    assert np.linalg.norm((now - start)[1, [0, 2]]) == pytest.approx(0.1, abs=1e-4)
    assert c.results.planted.tolist() == [[True, False]]
    c.plant_channels[:] = False                            # released: blends back out
    w = []
    for _ in range(8):
        c.update(DT)
        w.append(c.results.lock_weight[0, 0])
    assert w[0] == pytest.approx(1.0 - DT / 0.1) and w[-1] == 0.0


def test_auto_lock_blends_in_and_lets_go_when_the_leg_cannot_reach():
    terrain, _ = slope(0)
    c, sk = one_standing(terrain, Adaptation(lock_blend=0.05), bend=0.2)
    w = []
    for _ in range(5):
        c.update(DT)
        w.append(c.results.lock_weight.copy())
    w = np.array(w)
    assert w[0].tolist() == [[0.0, 0.0]]                  # the first frame has no speed yet
    np.testing.assert_allclose(w[1:4, 0, 0], [DT / 0.05, 2 * DT / 0.05, 1.0])
    assert c.results.planted.all()
    # the character is carried away, its feet still in the pose: the locks let go
    c.root_positions[:, 0] += 2.0
    c.update(DT)
    assert not c.results.planted.any()
    assert np.all(c.results.lock_weight < 1.0)
    assert np.isfinite(c.pose_rotations).all()


def test_a_cut_or_out_of_view_starts_the_state_again():
    terrain, _ = slope(0)
    c, sk = one_standing(terrain, Adaptation())
    for _ in range(8):
        c.update(DT)
    assert c.results.planted.all() and (c.results.lock_weight == 1.0).all()
    c.update(None)
    assert (c.results.lock_weight == 0.0).all() and not c.results.planted.any()
    for _ in range(6):
        c.update(DT)
    c.in_view[:] = False
    c.update(DT)
    c.in_view[:] = True
    c.update(DT)
    assert (c.results.lock_weight == 0.0).all()


# ------------------------------------------------------------------ the frame against itself

def adapted_scene(m, terrain, seed=0, **kw):
    """``m`` humanoids standing about on the DEM, each walking its own random small steps."""
    rng = np.random.default_rng(seed)
    sk = humanoid_skeleton()
    c = Crowd(sk, m, terrain=terrain, **kw)
    xz = rng.uniform(30.0, 120.0, (m, 2))
    yaw = rng.uniform(-np.pi, np.pi, m)
    c.root_rotations[:] = np.c_[np.zeros(m), np.sin(yaw / 2), np.zeros(m), np.cos(yaw / 2)]
    return c, sk, rng, xz


def step_scene(c, rng, xz, terrain, f):
    m = len(c)
    xz += rng.normal(0, 0.01, xz.shape) + 0.01 * (f % 3 == 0)
    g, _ = ground_under(terrain, np.c_[xz[:, 0], np.zeros(m), xz[:, 1]])
    c.root_positions[:] = g
    sk = c.skeleton
    q = np.tile(sk.rest_rotations, (m, 1, 1))
    q[..., :3] += rng.normal(0, 0.08, q[..., :3].shape).astype(np.float32)
    c.animated_rotations[:] = q / np.linalg.norm(q, axis=-1, keepdims=True)


def run_frames(c, terrain, seed, frames=6, dt=DT):
    rng = np.random.default_rng(seed)
    xz = rng.uniform(30.0, 120.0, (len(c), 2))
    outs = []
    for f in range(frames):
        step_scene(c, rng, xz, terrain, f)
        c.update(dt)
        outs.append((c.pose_positions.copy(), c.pose_rotations.copy(),
                     c.results.hip_drop.copy(), c.results.lock_weight.copy()))
    return outs


def test_parallel_equals_serial_bits():
    terrain, _ = dem()
    a, *_ = adapted_scene(700, terrain)
    b, *_ = adapted_scene(700, terrain, parallel=True)
    for x, y in zip(run_frames(a, terrain, 3), run_frames(b, terrain, 3)):
        for u, v in zip(x, y):
            assert np.array_equal(u, v)


def test_mesh_ground_equals_height_grid():
    hf, _ = dem()
    mesh = Terrain.from_heightfield(hf._heights, spacing=0.5, backend="embree")
    a, *_ = adapted_scene(40, hf)
    b, *_ = adapted_scene(40, mesh)
    # (Embree traces float32 rays from a recentred origin: a few 1e-5 apart)
    for x, y in zip(run_frames(a, hf, 5), run_frames(b, mesh, 5)):
        for u, v in zip(x, y):
            np.testing.assert_allclose(u, v, atol=1e-4)


def test_crowd_of_one_equals_row_of_many():
    terrain, _ = dem()
    many, *_ = adapted_scene(9, terrain)
    outs = run_frames(many, terrain, 11)
    rng = np.random.default_rng(11)
    xz = rng.uniform(30.0, 120.0, (9, 2))
    ones = [adapted_scene(1, terrain)[0] for _ in range(9)]
    for f in range(len(outs)):
        step_scene(many, rng, xz, terrain, f)              # the same inputs as run_frames
        for i, one in enumerate(ones):
            for name in ("animated_positions", "animated_rotations", "root_positions",
                         "root_rotations"):
                getattr(one, name)[:] = getattr(many, name)[i]
            one.update(DT)
            assert np.array_equal(one.pose_rotations[0], outs[f][1][i])
            assert np.array_equal(one.pose_positions[0], outs[f][0][i])


def test_remove_keeps_the_others_state():
    terrain, _ = dem()
    a, *_ = adapted_scene(6, terrain)
    b, *_ = adapted_scene(6, terrain)
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    xa = rng_a.uniform(30.0, 120.0, (6, 2))
    xb = rng_b.uniform(30.0, 120.0, (6, 2))
    for f in range(4):
        step_scene(a, rng_a, xa, terrain, f)
        step_scene(b, rng_b, xb, terrain, f)
        a.update(DT)
        b.update(DT)
    b.remove([1, 4])
    keep = [0, 2, 3, 5]
    a.update(DT)
    for name in ("animated_positions", "animated_rotations", "root_positions", "root_rotations"):
        getattr(b, name)[:] = getattr(a, name)[keep]
    b.update(DT)
    assert np.array_equal(b.pose_rotations, a.pose_rotations[keep])
    assert np.array_equal(b.results.hip_drop, a.results.hip_drop[keep])
    new = b.add(1)
    assert b.results.lock_weight[new].tolist() == [[0.0, 0.0]]


def _peaks(c, terrain, frames=5):
    run_frames(c, terrain, 1, frames=3)
    peaks = []
    tracemalloc.start()
    try:
        start, _ = tracemalloc.get_traced_memory()
        for _ in range(frames):
            base, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            c.update(DT)
            peaks.append(tracemalloc.get_traced_memory()[1] - base)
        left = tracemalloc.get_traced_memory()[0] - start
    finally:
        tracemalloc.stop()
    return peaks, left


def test_no_allocation_per_steady_frame():
    """What a steady frame allocates (numba's dispatch, the options tuple) does not grow
    with the crowd: one (3000,) float64 array more would add 24 kB."""
    terrain, _ = dem()
    small, big = adapted_scene(40, terrain)[0], adapted_scene(3000, terrain)[0]
    (ps, ls), (pb, lb) = _peaks(small, terrain), _peaks(big, terrain)
    assert max(pb) <= 32_768 and abs(min(pb) - min(ps)) <= 8192, (ps, pb)
    assert ls <= 16_384 and lb <= 16_384, (ls, lb)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), dt=st.sampled_from([0.0, 1e-4, DT, 0.25]),
       lock=st.sampled_from(["auto", None]), feet=st.sampled_from(["ground", "align", None]))
def test_finite_input_gives_finite_unit_output(seed, dt, lock, feet):
    terrain = kinked(35.0)
    c, sk, rng, xz = adapted_scene(12, terrain, adaptation=Adaptation(lock=lock, feet=feet))
    xz[:] = rng.uniform(45.0, 55.0, xz.shape)
    for f in range(4):
        step_scene(c, rng, xz, terrain, f)
        c.root_positions[:, 1] += rng.uniform(-0.5, 0.5, len(c))     # floors off the ground
        c.update(dt)
        assert np.isfinite(c.pose_positions).all() and np.isfinite(c.pose_rotations).all()
        np.testing.assert_allclose(np.linalg.norm(c.pose_rotations, axis=-1), 1.0, atol=1e-5)
        assert (c.results.hip_drop >= 0).all()


# ------------------------------------------------------------------ bad options

def test_bad_options_raise():
    with pytest.raises(ValueError, match="lock"):
        Adaptation(lock="always")
    with pytest.raises(ValueError, match="feet"):
        Adaptation(feet="flat")
    with pytest.raises(TypeError, match="hips"):
        Adaptation(hips="yes")
    with pytest.raises(ValueError, match="hip_speed"):
        Adaptation(hip_speed=-1.0)
    with pytest.raises(ValueError, match="plant_speed"):
        Adaptation(plant_speed=math.inf)
    with pytest.raises(ValueError, match="release_height"):
        Adaptation(plant_height=0.1, release_height=0.05)
    with pytest.raises(ValueError, match="knee_soften"):
        Adaptation(knee_soften=1.5)
    sk = humanoid_skeleton()
    with pytest.raises(TypeError, match="adaptation"):
        Crowd(sk, adaptation="on")
    with pytest.raises(ValueError, match="knee_soften"):
        Crowd(sk, soften=0.1)                                # the adapted frame's is elsewhere
    Crowd(sk, soften=0.1, adaptation=None)
    c = Crowd(sk, 1, terrain=slope(0)[0])
    with pytest.raises(ValueError, match="dt"):
        c.update(-DT)
    # two legs that are separate roots have no pelvis to lower
    parents = np.array([-1, 0, 1, -1, 3, 4])
    pos = np.array([[0.1, 1, 0], [0, -0.45, 0], [0, -0.45, 0]] * 2, np.float32)
    two = Skeleton([f"b{i}" for i in range(6)], parents, pos)
    with pytest.raises(ValueError, match="hips=False"):
        Crowd(two, legs=(2, 5))
    Crowd(two, legs=(2, 5), adaptation=Adaptation(hips=False))


def test_dataclass_replace_and_repr():
    a = dataclasses.replace(Adaptation(), lock=None)
    assert a.lock is None and "lock=None" in repr(a)
    assert Adaptation.off() == Adaptation(hips=False, lock=None, feet=None, knee_soften=0.0,
                                          toes=False)


# ------------------------------------------------------------------ the pure-Python reference

def assert_matches_reference(c, dt, ref):
    """``ref`` (the reference of the frame ``c.update(dt)`` just ran) against the crowd
    (results of characters out of view keep older values in the crowd: not compared)."""
    r = c.results
    st = c._t["state"]
    v = np.asarray(c.in_view)
    np.testing.assert_allclose(c.pose_rotations, ref.rotations, atol=5e-5)
    np.testing.assert_allclose(c.pose_positions, ref.positions, atol=1e-5)
    assert np.array_equal(r.hit[v], ref.hit[v])
    np.testing.assert_allclose(r.point[v], ref.point[v], atol=1e-9)
    np.testing.assert_allclose(r.hip_drop, ref.hip_drop, atol=1e-9)
    assert np.array_equal(r.two_bone_written[v], ref.two_bone_written[v])
    assert np.array_equal(r.one_bone_written[v], ref.one_bone_written[v])
    for k, x in ref.state.items():
        np.testing.assert_allclose(getattr(st, k)[:len(c)], x, atol=1e-9, err_msg=k)


@needs_cmu
@pytest.mark.parametrize("options", [{}, dict(feet="align", lock="channels", lean=0.5),
                                     dict(hip_smoothing=0.0, knee_soften=0.0, feet=None,
                                          toes=False)])
def test_equals_the_reference_frame_on_the_walk(options):
    from meep_ik.reference.adaptation import adapted_frame

    terrain, extent = dem()
    clip = cmu()
    rig = clip.skeleton
    m = 4
    c = Crowd(rig, m, terrain=terrain, adaptation=Adaptation(**options))
    rng = np.random.default_rng(2)
    start = rng.integers(0, clip.n_frames - 400, m)
    xz = rng.uniform(extent[0], extent[1], (m, 2))
    for f in range(40):
        k = start + STEP * f
        lp = clip.local_positions[k].copy()
        d = lp[:, 0, [0, 2]] - clip.local_positions[start, 0][:, [0, 2]]
        lp[:, 0, [0, 2]] = 0.0
        g, _ = ground_under(terrain, np.c_[xz[:, 0] + d[:, 0], np.zeros(m), xz[:, 1] + d[:, 1]])
        c.animated_positions[:] = lp
        c.animated_rotations[:] = clip.local_rotations[k]
        c.root_positions[:] = g
        c.plant_channels[:] = rng.random((m, 2)) < 0.8
        c.in_view[:] = f % 17 != 5 or np.arange(m) != 1
        dt = None if f == 20 else DT
        ref = adapted_frame(c, dt)
        c.update(dt)
        assert_matches_reference(c, dt, ref)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), feet=st.sampled_from(["ground", "align"]))
def test_equals_the_reference_on_rough_ground(seed, feet):
    from meep_ik.reference.adaptation import adapted_frame

    terrain = kinked(30.0)
    c, sk, rng, xz = adapted_scene(6, terrain, seed=seed % 1000,
                                   adaptation=Adaptation(feet=feet, foot_rate=3.0, lean=0.7))
    xz[:] = rng.uniform(48.0, 52.0, xz.shape)
    c.one_bone.strength = rng.uniform(0.0, 1.0, (6, 2))
    c.two_bone.limit = rng.uniform(0.1, 3.5, (6, 2))
    for f in range(5):
        step_scene(c, rng, xz, terrain, f)
        c.root_positions[:, 1] += rng.uniform(-0.2, 0.2, 6)
        ref = adapted_frame(c, DT)
        c.update(DT)
        assert_matches_reference(c, DT, ref)


# ------------------------------------------------------------------ the ECS layer

def ecs_scene(m, terrain, adaptation, seed=3):
    from meep_ik.ecs import IKConstraint, InverseKinematics, InverseKinematicsSystem, Mesh, World

    world = World(terrain=terrain)
    system = world.add_system(InverseKinematicsSystem(adaptation=adaptation))
    sk = humanoid_skeleton()
    meshes = []
    for _ in range(m):
        ik = InverseKinematics([IKConstraint(f"foot-{side}", solver)
                                for side in ("left", "right") for solver in ("2BIK", "1BSA")])
        mesh = Mesh(sk)
        meshes.append(mesh)
        world.create_entity(mesh, ik)
    return world, system, meshes, sk


def test_ecs_with_adaptation_equals_the_crowd_and_keeps_state_over_a_replan():
    from meep_ik.ecs import IKConstraint, InverseKinematics, Mesh

    terrain, _ = dem()
    ad = Adaptation()
    m = 5
    world, system, meshes, sk = ecs_scene(m, terrain, ad)
    c = Crowd(sk, m, terrain=terrain, adaptation=ad)
    rng = np.random.default_rng(9)
    xz = rng.uniform(30.0, 120.0, (m, 2))
    q = np.tile(sk.rest_rotations, (m, 1, 1))
    q[..., :3] += rng.normal(0, 0.05, q[..., :3].shape).astype(np.float32)
    c.animated_rotations[:] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    for f in range(12):
        xz[:, 0] += 0.002                                   # slow: the feet plant and lock
        g, _ = ground_under(terrain, np.c_[xz[:, 0], np.zeros(m), xz[:, 1]])
        c.root_positions[:] = g
        for i, mesh in enumerate(meshes):
            mesh.animated.local_rotations[:] = c.animated_rotations[i]
            mesh.position = tuple(g[i])
        world.update(DT)
        c.update(DT)
        for i, mesh in enumerate(meshes):
            assert np.array_equal(mesh.pose.local_rotations, c.pose_rotations[i])
            assert np.array_equal(mesh.pose.local_positions, c.pose_positions[i])
        if f == 7:
            # a structural change (a new entity): the system plans again; the others keep
            # their hips and locks (a restart would blend the locks in again: other poses)
            assert (c.results.lock_weight == 1.0).all()
            extra = Mesh(sk, position=(60.0, 0.0, 60.0))
            world.create_entity(extra, InverseKinematics([IKConstraint("foot-left", "2BIK")]))
    assert system.frame.reports["2BIK"].written[:-1].all()


def test_ecs_adaptation_errors():
    from meep_ik.ecs import (IKConstraint, InverseKinematics, InverseKinematicsSystem, Mesh,
                             SolverRegistry, TwoBoneInverseKinematicsSolver, World)

    with pytest.raises(TypeError, match="adaptation"):
        InverseKinematicsSystem(adaptation=True)
    terrain = slope(0)[0]
    world, system, meshes, sk = ecs_scene(2, terrain, Adaptation())
    with pytest.raises(ValueError, match="dt"):
        world.update(-1.0)

    class Custom(TwoBoneInverseKinematicsSolver):
        pass

    reg = SolverRegistry()
    reg.register("2BIK", Custom())
    w2 = World(terrain=terrain)
    w2.add_system(InverseKinematicsSystem(registry=reg, adaptation=Adaptation()))
    w2.create_entity(Mesh(sk), InverseKinematics([IKConstraint("foot-left", "2BIK")]))
    with pytest.raises(ValueError, match="adaptation"):
        w2.update(DT)
    reg2 = SolverRegistry()
    reg2.register("2BIK", TwoBoneInverseKinematicsSolver(soften=0.1))
    w3 = World(terrain=terrain)
    w3.add_system(InverseKinematicsSystem(registry=reg2, adaptation=Adaptation()))
    w3.create_entity(Mesh(sk), InverseKinematics([IKConstraint("foot-left", "2BIK")]))
    with pytest.raises(ValueError, match="knee_soften"):
        w3.update(DT)


def crease(deg=30.0, x0=10.0):
    """Flat ground up to x = x0, rising at ``deg`` beyond: a crease across +x, 20 m square,
    5 cm cells."""
    n, sp = 401, 0.05
    x = np.arange(n)[:, None] * sp + 0.0 * np.arange(n)[None, :]
    h = math.tan(math.radians(deg)) * np.maximum(x - x0, 0.0)
    return Terrain.from_heightfield(h.astype(np.float32), spacing=sp)


@pytest.mark.parametrize("toes", [True, False])
def test_heel_and_toe_contacts_rest_a_foot_across_a_crease(toes):
    """A foot facing +x with its heel before a crease and its toe beyond it: with toe
    contacts the foot lies on both (the toe at its rest height over the rising ground);
    without, it lies on the ankle's flat ground and the toe sinks into the slope."""
    terrain = crease(30.0)
    yaw = math.pi / 2                                     # the humanoid faces +z: turned to +x
    sk = humanoid_skeleton()
    c = Crowd(sk, 1, terrain=terrain, adaptation=Adaptation(lock=None, hips=False, toes=toes))
    c.root_rotations[:] = [0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)]
    c.root_positions[:] = [9.96, 0.0, 10.0]               # ankles 4 cm before the crease
    c.update(DT)
    p, q = world(c, sk)
    heel, toe = p[0, sk.index("LeftFoot")], p[0, sk.index("LeftToeBase")]
    g_heel, _ = ground_under(terrain, heel[None])
    g_toe, _ = ground_under(terrain, toe[None])
    rest_p, _ = sk.forward_kinematics()
    toe_height = rest_p[sk.index("LeftToeBase"), 1]
    assert toe[0] > 10.05                                 # the toe is beyond the crease
    if toes:
        assert abs((toe - g_toe[0])[1] - toe_height) < 0.01
        assert (heel - g_heel[0])[1] > 0.9 * rest_p[sk.index("LeftFoot"), 1]
    else:
        assert (toe - g_toe[0])[1] < toe_height - 0.02   # sinks into the rising ground


@pytest.mark.parametrize("lean", [0.0, 0.5])
def test_lean_into_the_slope(lean):
    """Uphill the upper body leans forward into the slope by ``lean`` x its angle (the
    humanoid faces +z; the slope rises along +x: turned to face +x)."""
    terrain, _ = slope(20)
    sk = humanoid_skeleton()
    c = Crowd(sk, 1, terrain=terrain, adaptation=Adaptation(lock=None, lean=lean, foot_rate=1e3))
    yaw = math.pi / 2
    c.root_rotations[:] = [0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)]
    g, _ = ground_under(terrain, np.array([[50.0, 0.0, 50.0]]))
    c.root_positions[:] = g
    for _ in range(3):
        c.update(DT)
    spine, head = sk.index("Spine"), sk.index("Head")
    p_out, _ = world(c, sk)
    p_in, _ = world(c, sk, pose=False)
    d_out = p_out[0, head] - p_out[0, spine]
    d_in = p_in[0, head] - p_in[0, spine]
    tilt = math.degrees(math.atan2(d_out[0], d_out[1]) - math.atan2(d_in[0], d_in[1]))
    assert tilt == pytest.approx(20.0 * lean, abs=0.05)    # forward (+x) = uphill
    # the legs do not move with the upper body
    feet = [sk.index("LeftFoot"), sk.index("RightFoot")]
    ref = Crowd(sk, 1, terrain=terrain, adaptation=Adaptation(lock=None))
    ref.root_rotations[:], ref.root_positions[:] = c.root_rotations, c.root_positions
    for _ in range(3):
        ref.update(DT)
    np.testing.assert_allclose(world(ref, sk)[0][0, feet], p_out[0, feet], atol=1e-6)


def test_settings_the_adapted_frame_does_not_read_raise():
    sk = humanoid_skeleton()
    c = Crowd(sk, 3, terrain=slope(0)[0])
    c.update(DT)
    c.two_bone.distance_max[1, 0] = 0.3
    with pytest.raises(ValueError, match=r"character 1, leg 0 .*two_bone.*distance_min"):
        c.update(DT)
    c.two_bone.distance_max = 0.1
    c.one_bone.offset[2, 1] = 0.06
    with pytest.raises(ValueError, match=r"character 2, leg 1 .*one_bone.*offset differs"):
        c.update(DT)
    c.two_bone.offset[2, 1] = 0.06                        # the same lift on both: fine
    c.update(DT)
    c.in_view[1] = False
    c.two_bone.distance_min[1, 1] = 0.05                  # out of view: not read
    c.update(DT)


@pytest.mark.parametrize("deg", [15, 30])
def test_placement_moves_feet_straight_up_or_down(deg):
    """A foot below or above a slope is moved to it with no sideways component (Meep's frame
    moves a penetrating foot along the normal: downhill by d sin cos)."""
    terrain, _ = slope(deg)
    sk = humanoid_skeleton()
    c = Crowd(sk, 5, terrain=terrain, adaptation=Adaptation(lock=None, hips=False, toes=False))
    x = np.linspace(48.0, 52.0, 5)
    g, _ = ground_under(terrain, np.c_[x, np.zeros(5), np.full(5, 50.0)])
    c.root_positions[:] = g + [0.0, 0.0, 0.0]
    c.root_positions[:, 1] += np.linspace(-0.15, 0.15, 5)          # floors off the ground
    c.update(DT)
    feet = [sk.index("LeftFoot"), sk.index("RightFoot")]
    p_out, _ = world(c, sk)
    p_in, _ = world(c, sk, pose=False)
    moved = p_out[:, feet] - p_in[:, feet]
    assert np.abs(moved[..., 1]).max() > 0.05                      # they did move
    assert np.abs(moved[..., [0, 2]]).max() <= 1e-5               # straight up or down


def test_plant_thresholds_decide_which_feet_lock():
    """A foot slower than plant_speed and low enough plants; one faster does not, nor one
    higher than plant_height above its lowest."""
    terrain, _ = slope(0)
    sk = humanoid_skeleton()
    c = Crowd(sk, 3, terrain=terrain, adaptation=Adaptation(plant_height=0.03, plant_speed=0.3))
    c.root_positions[:] = [[10.0, 0.0, 10.0], [20.0, 0.0, 10.0], [30.0, 0.0, 10.0]]
    c.update(DT)
    lift = np.zeros(3, np.float32)
    for f in range(4):
        c.root_positions[1, 0] += 0.4 * DT                          # 0.4 m/s: too fast
        c.root_positions[0, 0] += 0.2 * DT                          # 0.2 m/s: plants
        if f == 0:
            lift[2] = 0.05                                          # 5 cm up: too high
        c.animated_positions[2, 0, 1] = sk.rest_positions[0, 1] + lift[2]
        c.update(DT)
    assert c.results.planted.tolist() == [[True, True], [False, False], [False, False]]
