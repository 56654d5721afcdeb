"""Distributed crowds on a local Ray (``meep_ik.distributed``): the same poses, bit for bit,
as in one process; a killed actor replaced with every character kept; add / remove,
parameters, rebalancing, errors by global index; the terrain through Ray's object store."""
import numpy as np
import pytest

ray = pytest.importorskip("ray")

from meep_ik import Adaptation, Crowd, Terrain  # noqa: E402
from meep_ik.demo import procedural_heights, walk_clip  # noqa: E402
from meep_ik.distributed import DistributedCrowd  # noqa: E402
from meep_ik.skeleton import humanoid_skeleton  # noqa: E402

SK = humanoid_skeleton()
TER = Terrain.from_heightfield(procedural_heights(120, 120), spacing=0.5)
LP, LR, _ = walk_clip(SK, 90)


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    """One Ray on this machine only (loopback, 2 CPUs) for the module, shut down after."""
    ray.init(_node_ip_address="127.0.0.1", num_cpus=2, include_dashboard=False,
             log_to_driver=False)
    yield
    ray.shutdown()


def places(m, seed=0):
    rng = np.random.default_rng(seed)
    xz = rng.uniform(5.0, 55.0, (m, 2))
    g = TER.raycast(np.c_[xz[:, 0], np.full(m, 100.0), xz[:, 1]], np.tile([0.0, -1, 0], (m, 1)))
    yaw = rng.uniform(-np.pi, np.pi, m)
    return g.point, np.c_[0 * yaw, np.sin(yaw / 2), 0 * yaw, np.cos(yaw / 2)]


def step_both(dc, local, f, clip, rp, rr):
    m = len(local)
    frames = (np.arange(m) * 7 + f) % len(LP)
    if clip:
        dc.clip_frames[:] = frames
    else:
        dc.animated_positions[:] = LP[frames]
        dc.animated_rotations[:] = LR[frames]
    local.animated_positions[:] = LP[frames]
    local.animated_rotations[:] = LR[frames]
    for c in (dc, local):
        c.root_positions[:] = rp + [0.01 * f, 0.0, 0.0]
        c.root_rotations[:] = rr
    dc.update(1 / 60)
    local.update(1 / 60)


@pytest.mark.parametrize("clip, adaptation", [(True, Adaptation()), (False, None)])
def test_same_bits_as_in_process(clip, adaptation):
    m = 301
    rp, rr = places(m)
    with DistributedCrowd(SK, m, shards=2, terrain=TER, clip=(LP, LR) if clip else None,
                          fetch="all", adaptation=adaptation) as dc:
        local = Crowd(SK, m, terrain=TER, adaptation=adaptation)
        for f in range(5):
            step_both(dc, local, f, clip, rp, rr)
            assert np.array_equal(dc.pose_rotations, local.pose_rotations)
            assert np.array_equal(dc.pose_positions, local.pose_positions)
        assert dc.shards == [(0, 150), (150, 301)]


def test_a_killed_actor_is_replaced_and_no_character_is_lost():
    m = 200
    rp, rr = places(m, 1)
    with DistributedCrowd(SK, m, shards=2, terrain=TER, clip=(LP, LR), fetch="all") as dc:
        local = Crowd(SK, m, terrain=TER)
        for f in range(6):
            if f == 3:
                ray.kill(dc._actors[1])                  # a worker lost mid-run
                a, b = dc.shards[1]
                local.reset_adaptation(np.arange(a, b))  # its state starts again
            step_both(dc, local, f, True, rp, rr)
            assert np.array_equal(dc.pose_rotations, local.pose_rotations)
            assert np.array_equal(dc.pose_positions, local.pose_positions)
        assert dc.replaced == 1 and len(dc) == m


def test_add_remove_params_rebalance_and_fetch():
    m = 120
    rp, rr = places(m, 2)
    with DistributedCrowd(SK, m, shards=2, terrain=TER, fetch="in_view") as dc:
        local = Crowd(SK, m, terrain=TER)
        step_both(dc, local, 0, False, rp, rr)
        dc.remove(np.arange(0, m, 3))
        local.remove(np.arange(0, m, 3))
        dc.add(5)
        local.add(5)
        local.reset_adaptation()                       # re-sharding starts every state
        rp2, rr2 = places(len(local), 3)
        dc.set_param("two_bone", "strength", 0.5, rows=slice(10, 20))
        local.two_bone.strength[10:20] = 0.5
        dc.rebalance(shards=3)
        local.reset_adaptation()
        assert len(dc.shards) == 3 and dc.shards[-1][1] == len(local)
        hidden = np.zeros(len(local), bool)
        hidden[::4] = True
        before = dc.pose_rotations[hidden].copy()
        dc.in_view[:] = ~hidden
        local.in_view[:] = ~hidden
        step_both(dc, local, 1, False, rp2, rr2)
        assert np.array_equal(dc.pose_rotations[~hidden], local.pose_rotations[~hidden])
        assert np.array_equal(dc.pose_rotations[hidden], before)   # not fetched: kept
        dc.fetch = None
        keep = dc.pose_rotations.copy()
        step_both(dc, local, 2, False, rp2, rr2)
        assert np.array_equal(dc.pose_rotations, keep)
        dc.in_view[:] = True
        local.in_view[:] = True
        mask = np.zeros(len(local), bool)
        mask[[3, 50, len(local) - 1]] = True
        dc.fetch = mask                                   # only these come back
        step_both(dc, local, 3, False, rp2, rr2)
        assert np.array_equal(dc.pose_rotations[mask], local.pose_rotations[mask])
        assert np.array_equal(dc.pose_rotations[~mask], keep[~mask])
        with pytest.raises(ValueError, match="fetch"):
            dc.fetch = mask[:-1]
            dc.update(1 / 60)


def test_errors_name_the_character_in_the_whole_crowd():
    m = 100
    rp, rr = places(m, 4)
    with DistributedCrowd(SK, m, shards=2, terrain=TER) as dc:
        dc.root_positions[:] = rp
        dc.root_rotations[:] = rr
        dc.animated_rotations[77, SK.index("LeftLeg")] = np.nan
        with pytest.raises(ValueError, match=r"character 77: animated pose"):
            dc.update(1 / 60)
        dc.animated_rotations[77, SK.index("LeftLeg")] = [0, 0, 0, 1]
        dc.update(1 / 60)
        with pytest.raises(ValueError, match="solver / name"):
            dc.set_param("two_bone", "stiffness", 1.0)
    with pytest.raises(ValueError, match="shards"):
        DistributedCrowd(SK, 1, shards=0, terrain=TER)
    with DistributedCrowd(SK, 4, shards=1, terrain=TER, clip=(LP, LR)) as dc:
        dc.clip_frames[2] = 500
        with pytest.raises(ValueError, match="character 2: clip_frames: 500"):
            dc.update(1 / 60)


def test_terrain_round_trip_through_the_object_store():
    back = ray.get(ray.put(TER))
    mesh = Terrain.from_heightfield(procedural_heights(40, 40), spacing=0.5, backend="embree")
    back_mesh = ray.get(ray.put(mesh))
    o = np.c_[np.linspace(1, 18, 50), np.full(50, 50.0), np.linspace(2, 17, 50)]
    d = np.tile([0.1, -1.0, 0.05], (50, 1))
    for a, b in ((TER, back), (mesh, back_mesh)):
        ha, hb = a.raycast(o, d), b.raycast(o, d)
        assert np.array_equal(ha.point, hb.point) and np.array_equal(ha.hit, hb.hit)
