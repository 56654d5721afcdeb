"""Motion capture on real ground: a crowd playing CMU clip 01_01, feet placed by the ECS layer.

    python examples/mocap_crowd_on_terrain.py [characters] [frames]

Motion: CMU motion capture 01_01 (``/usr/share/assimp/models/BVH/01_01.bvh``, Debian package
assimp-testmodels), read by :func:`meep_ik.bvh.read_bvh` and scaled to metres (1 unit = 0.0564
m).  Ground: the USGS Jacksboro fault elevation model that ships with matplotlib, cells
rescaled to 0.5 m (heights alike).  Every character plays the clip from its own start frame,
with its own heading; each frame ``InverseKinematicsSystem.update`` runs 2BIK + 1BSA on both
feet of the whole crowd, and the output poses are checked by forward kinematics: placed ankles
against their contact points, aligned feet against the ground normal.
"""
import os
import sys
import time

import numpy as np
from matplotlib import cbook

from meep_ik import Terrain
from meep_ik.bvh import read_bvh
from meep_ik.ecs import IKConstraint, InverseKinematics, InverseKinematicsSystem, Mesh, Pose, World
from meep_ik.two_bone import MISSED

CMU_BVH = "/usr/share/assimp/models/BVH/01_01.bvh"
CMU_UNIT = 0.0564            # metres per BVH unit in the CMU clips


def main(characters=50, frames=60, out=print):
    if not os.path.exists(CMU_BVH):
        sys.exit(f"{CMU_BVH} not found: install the Debian package assimp-testmodels "
                 "(apt-get install -y assimp-testmodels)")
    clip = read_bvh(CMU_BVH, scale=CMU_UNIT)
    rig = clip.skeleton
    feet = [rig.bone_by_type(f"foot-{s}") for s in ("left", "right")]
    # the planted ankle height above the mocap floor (y = 0): the 2BIK / 1BSA offset
    sample = slice(None, None, 10)
    wp, _ = rig.forward_kinematics(np.ascontiguousarray(clip.local_positions[sample]),
                                   np.ascontiguousarray(clip.local_rotations[sample]))
    ankle = float(np.percentile(wp[:, feet, 1], 5))

    dem = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float32)
    heights = (dem - dem.min()) * np.float32(0.5 / 74.5)    # 74.5 m cells -> 0.5 m, heights alike
    world = World(terrain=Terrain.from_heightfield(heights, spacing=0.5))
    system = world.add_system(InverseKinematicsSystem())

    rng = np.random.default_rng(7)
    step = max(1, round(1 / 60 / clip.frame_time))          # 120 fps clip played at 60 fps
    start = rng.integers(0, clip.n_frames - step * frames - 1, characters)
    yaw = rng.uniform(-np.pi, np.pi, characters)
    origin = rng.uniform(20.0, 0.5 * (np.array(heights.shape) - 1) - 20.0, (characters, 2))
    rot = np.column_stack([np.zeros(characters), np.sin(yaw / 2), np.zeros(characters), np.cos(yaw / 2)])
    meshes = []
    for i in range(characters):
        ik = InverseKinematics([IKConstraint(f"foot-{side}", solver, offset=ankle, distance=(0.0, 0.1))
                                for side in ("left", "right") for solver in ("2BIK", "1BSA")])
        mesh = Mesh(rig, Pose(*clip.pose(start[i])), rotation=rot[i])
        meshes.append(mesh)
        world.create_entity(mesh, ik)

    # Root placement.  Mesh.position / rotation is the model-to-world transform of the rig's
    # root; the BVH root (Hips) local position is model space and carries the capture's own
    # travel (metres across the studio floor, y = 0 being that floor).  We move the travel into
    # the mesh transform: each frame the hips' local x, z are zeroed (their height above the
    # floor stays) and the mesh origin is put on the terrain straight under the hips, at
    # start + yaw-rotated travel.  So each character walks its own path over the real ground,
    # its mocap floor lying on the ground under its hips, and IK only fixes the feet.
    c, s = np.cos(yaw), np.sin(yaw)
    times, placed_counts, errs, tilts, reached = [], [], [], [], 0
    top = float(heights.max()) + 10.0
    for f in range(frames + 1):
        k = start + step * f
        d = clip.local_positions[k, 0, :] - clip.local_positions[start, 0, :]   # travel since start
        x = origin[:, 0] + c * d[:, 0] + s * d[:, 2]                           # Ry(yaw) applied
        z = origin[:, 1] - s * d[:, 0] + c * d[:, 2]
        ground = world.terrain.raycast(np.column_stack([x, np.full(characters, top), z]),
                                       np.tile([0.0, -1.0, 0.0], (characters, 1)))
        for i, m in enumerate(meshes):
            m.animated.local_positions[:] = clip.local_positions[k[i]]
            m.animated.local_rotations[:] = clip.local_rotations[k[i]]
            m.animated.local_positions[0, [0, 2]] = 0.0
            m.position = (x[i], ground.point[i, 1], z[i])
        t0 = time.perf_counter()
        world.update(1 / 60)
        if f == 0:
            continue                                      # the first update loads the kernels
        times.append(time.perf_counter() - t0)
        # independent check: forward kinematics of each output pose (float64)
        world_poses = {id(m): m.world_pose(dtype=np.float64) for m in meshes}
        r2, r1 = system.frame.reports["2BIK"], system.frame.reports["1BSA"]
        ok = r2.written & (r2.weight > 0.999) & ((r2.status & MISSED) == 0) & ~r2.clamped
        reached += int(r2.written.sum())
        placed_counts.append(int(ok.sum()))
        for i, p in enumerate(system.queues["2BIK"]):
            if ok[i]:
                errs.append(np.linalg.norm(world_poses[id(p.mesh)][0][p.bones[-1] - p.base]
                                           - r2.contacts.point[i]))
        axes = rig.rest_local_axes()
        for i, p in enumerate(system.queues["1BSA"]):
            if r1.written[i] and r1.weight[i] >= 0.9999:
                b = p.bones[-1] - p.base
                q = world_poses[id(p.mesh)][1][b]
                v = axes[b].astype(np.float64)
                up = v + 2 * np.cross(q[:3], np.cross(q[:3], v) + q[3] * v)   # rotate v by q
                tilts.append(np.degrees(np.arccos(np.clip(np.dot(up, r1.contacts.normal[i]), -1, 1))))

    t = np.array(times) * 1e3
    out(f"CMU 01_01: {len(rig)} joints, {clip.n_frames} frames at {clip.fps:.0f} fps; planted ankle "
        f"height {ankle * 100:.1f} cm (the 2BIK / 1BSA offset)")
    out(f"crowd: {characters} characters on the Jacksboro DEM (0.5 m cells), each from its own start "
        f"frame and heading, {frames} frames at 60 fps (clip frames step {step})")
    out(f"InverseKinematicsSystem.update: mean {t.mean():.2f} ms, max {t.max():.2f} ms per frame "
        f"({t.mean() / characters * 1e3:.1f} us per character, 4 constraints each)")
    out(f"feet moved by 2BIK: {reached / frames:.1f} of {2 * characters} per frame; fully placed "
        f"(full weight, reached, unclamped): {np.mean(placed_counts):.1f} per frame, {sum(placed_counts)} in all")
    if errs:
        out(f"  placed ankle vs contact point, FK of the output pose: max {max(errs) * 1e3:.4f} mm")
    if tilts:
        out(f"  fully aligned feet: {len(tilts)}; foot up vs ground normal: max {max(tilts):.4f} deg")
    return np.array(errs), np.array(tilts)


if __name__ == "__main__":
    errs, tilts = main(*(int(a) for a in sys.argv[1:3]))
    if not (len(errs) and len(tilts) and errs.max() < 1e-4 * 0.9 and tilts.max() < np.degrees(1e-3)):
        sys.exit("CHECK FAILED: no placed feet, ankles off their contacts or feet off the normal")
