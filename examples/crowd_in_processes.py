"""A crowd split over worker processes: each worker steps its own shard of the crowd.

    python examples/crowd_in_processes.py [characters] [workers] [frames]

The pattern for a crowd too large for one process (or one machine): cut the crowd into
``World`` shards, pickle each to a worker (a ``Terrain`` travels as its arrays and rebuilds
its Embree scene there; the IK system plans again on its first update there), and let each
worker run its frames.  Here the workers are local processes
(``concurrent.futures.ProcessPoolExecutor``); a cluster scheduler that pickles its task
arguments takes the same shards.

Every character walks along +x over procedural rolling ground, its thighs swinging with its
own phase (its animated pose, changed in place each frame); ``InverseKinematicsSystem``
places and aligns both feet with 2BIK + 1BSA every frame.  IK is per entity, so the result
cannot depend on how the crowd is cut: the script also runs the whole crowd in this process
and checks that every final pose is the same bits.
"""
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from meep_ik import Terrain
from meep_ik.demo import procedural_heights
from meep_ik.ecs import IKConstraint, InverseKinematics, InverseKinematicsSystem, Mesh, Pose, World
from meep_ik.skeleton import humanoid_skeleton

SPEED = 1.2                      # m/s along +x
SWING = np.radians(20.0)         # thigh swing amplitude (radians)
STRIDE = 2 * np.pi * 0.9         # swing phase rate (rad/s)
DT = 1 / 60


class Shard:
    """Crowd members ``members`` (indices into a crowd of ``characters``) in a World of
    their own.  Each member's start and phase come from ``seed`` alone, so any cut of the
    crowd gives the same characters."""

    def __init__(self, terrain, members, characters, seed=11):
        rng = np.random.default_rng(seed)
        lo, hi = terrain.bounds
        start = rng.uniform(lo[[0, 2]] + 3.0, hi[[0, 2]] - 3.0, (characters, 2))
        start[:, 0] = np.minimum(start[:, 0], hi[0] - 3.0 - SPEED * 10.0)  # room for 10 s
        members = np.asarray(members, np.int64)
        self.start, self.phase = start[members], rng.uniform(0, 2 * np.pi, characters)[members]
        self.world = World(terrain=terrain)
        self.world.add_system(InverseKinematicsSystem())
        rig = humanoid_skeleton()
        self.thighs = [rig.bone_by_type(f"thigh-{s}") for s in ("left", "right")]
        self.meshes = []
        for _ in members:
            ik = InverseKinematics([IKConstraint(f"foot-{side}", solver, offset=0.06, distance=(0.0, 0.3))
                                    for side in ("left", "right") for solver in ("2BIK", "1BSA")])
            mesh = Mesh(rig, Pose.rest(rig))     # its own animated pose: written in place below
            self.meshes.append(mesh)
            self.world.create_entity(mesh, ik)
        self.rest = Pose.rest(rig).local_rotations.astype(np.float64)
        self.ik_seconds = 0.0                     # in world.update, after the first frame

    def step(self, frame):
        """Animate frame ``frame`` (positions on the ground, thigh swing), then run IK."""
        t = frame * DT
        n = len(self.meshes)
        x = self.start[:, 0] + SPEED * t
        # one batched raycast for the shard: each character's root (its feet) on the ground
        top = np.full(n, self.world.terrain.bounds[1][1] + 1.0)
        g = self.world.terrain.raycast(np.column_stack([x, top, self.start[:, 1]]),
                                       np.tile([0.0, -1.0, 0.0], (n, 1)))
        a = SWING * np.sin(self.phase + STRIDE * t)
        swing = np.zeros((n, 2, 4))              # about local x, opposite for the two thighs
        swing[:, 0, 0], swing[:, 1, 0] = np.sin(a / 2), np.sin(-a / 2)
        swing[:, :, 3] = np.cos(a / 2)[:, None]
        for i, mesh in enumerate(self.meshes):
            mesh.position = (x[i], g.point[i, 1], self.start[i, 1])
            for k, bone in enumerate(self.thighs):
                mesh.animated.local_rotations[bone] = _mul(self.rest[bone], swing[i, k])
        t0 = time.perf_counter()
        self.world.update(DT)
        self.ik_seconds += time.perf_counter() - t0
        return self.world.systems[0].frame.reports["2BIK"].written.sum()


def _mul(a, b):
    """Hamilton product of two (4,) x, y, z, w quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def run(shard, frames):
    """Run ``frames`` frames of one shard (in whichever process holds it); returns its final
    poses (local rotations, (m, bones, 4) float32), the feet placed in the last frame and
    the seconds IK took a frame (the first frame, which plans and loads kernels, left out)."""
    placed = shard.step(0)
    shard.ik_seconds = 0.0
    for f in range(1, frames):
        placed = shard.step(f)
    return (np.stack([m.pose.local_rotations for m in shard.meshes]), int(placed),
            shard.ik_seconds / max(frames - 1, 1))


def main(characters=400, workers=2, frames=30, out=print):
    terrain = Terrain.from_heightfield(procedural_heights(160, 160), spacing=0.5)
    whole, placed, t_one = run(Shard(terrain, range(characters), characters), frames)
    out(f"one process: {characters} characters x {frames} frames, IK {t_one * 1e3:.1f} ms a "
        f"frame; {placed} of {2 * characters} feet placed in the last frame")

    cuts = np.array_split(np.arange(characters), workers)
    shards = [Shard(terrain, c, characters) for c in cuts]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(workers) as pool:        # each shard is pickled to its worker
        results = list(pool.map(run, shards, [frames] * workers))
    wall = time.perf_counter() - t0
    rot = np.concatenate([r[0] for r in results])
    out(f"{workers} workers: {', '.join(str(len(c)) for c in cuts)} characters, "
        f"IK {max(r[2] for r in results) * 1e3:.1f} ms a frame in the slowest; "
        f"{wall:.2f} s wall in all (process start and kernel loading included)")
    same = np.array_equal(rot, whole)
    out(f"final poses the same bits as in one process: {same}")
    return 0 if same and placed > 0.3 * 2 * characters else 1


if __name__ == "__main__":
    args = [int(a) for a in sys.argv[1:4]]
    rc = main(*args)
    if rc:
        sys.exit("CHECK FAILED: poses differ between one process and the workers, or too few feet placed")
