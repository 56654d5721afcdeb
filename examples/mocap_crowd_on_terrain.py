"""Motion capture on real ground: a crowd playing CMU clip 01_01, feet adapted to the terrain.

    python examples/mocap_crowd_on_terrain.py [characters] [frames]

Motion: CMU motion capture 01_01 (``/usr/share/assimp/models/BVH/01_01.bvh``, Debian package
assimp-testmodels), read by :func:`meep_ik.bvh.read_bvh` and scaled to metres (1 unit = 0.0564
m), played at 60 fps.  Ground: the USGS Jacksboro fault elevation model that ships with
matplotlib, cells rescaled to 0.5 m (heights alike).  Every character plays the clip from its
own start frame, with its own heading; the clip's travel moves its root, the clip's floor
lies on the ground under its hips.  One :class:`meep_ik.Crowd` frame per video frame places
the feet; the contact figures at the frames where the clip's foot is planted compare:

* the clip as it is (no IK): feet hover over dips and sink into bumps;
* Meep's recipe (2BIK + 1BSA on both feet, offset = the planted ankle height): downhill
  feet out of the window hover, penetrating feet pushed along the normal slide;
* ``Adaptation()``, the crowd's default: ground-relative placement, hips, foot locks,
  ground-relative feet.
"""
import os
import sys

import numpy as np
from matplotlib import cbook

from meep_ik import Adaptation, Terrain
from meep_ik.adaptation import contact_quality
from meep_ik.bvh import read_bvh
from meep_ik.demo import play_on_terrain

CMU_BVH = "/usr/share/assimp/models/BVH/01_01.bvh"
CMU_UNIT = 0.0564            # metres per BVH unit in the CMU clips


def main(characters=16, frames=240, out=print):
    if not os.path.exists(CMU_BVH):
        sys.exit(f"{CMU_BVH} not found: install the Debian package assimp-testmodels "
                 "(apt-get install -y assimp-testmodels)")
    clip = read_bvh(CMU_BVH, scale=CMU_UNIT)
    rig = clip.skeleton
    step = max(1, round(1 / 60 / clip.frame_time))          # 120 fps clip played at 60 fps
    # the hips' travel goes to the root; the hips keep their height above the floor
    lp = clip.local_positions.copy()
    travel = lp[:, 0, [0, 2]].astype(np.float64)
    lp[:, 0, [0, 2]] = 0.0
    feet = [rig.bone_by_type(f"foot-{s}") for s in ("left", "right")]
    wp, _ = rig.forward_kinematics(np.ascontiguousarray(lp[::10]),
                                   np.ascontiguousarray(clip.local_rotations[::10]))
    ankle = float(np.percentile(wp[:, feet, 1], 5))         # planted ankle over the floor

    dem = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float32)
    heights = (dem - dem.min()) * np.float32(0.5 / 74.5)    # 74.5 m cells -> 0.5 m, heights alike
    terrain = Terrain.from_heightfield(heights, spacing=0.5)
    extent = (20.0, 0.5 * (min(heights.shape) - 1) - 20.0)
    out(f"CMU 01_01: {len(rig)} joints, {clip.n_frames} frames at {clip.fps:.0f} fps, played "
        f"at 60 fps; planted ankle {ankle * 100:.1f} cm over the floor")
    out(f"crowd: {characters} characters on the Jacksboro DEM (0.5 m cells), {frames} frames, "
        "each from its own start frame and heading")
    figures = {}
    for label, ad, opts in (("clip as it is (no IK)", Adaptation.off(),
                             dict(two_bone=False, one_bone=False)),
                            ("Meep's 2BIK + 1BSA", None, dict(offset=ankle)),
                            ("adapted (Adaptation())", Adaptation(), {})):
        src, res, floors, dt = play_on_terrain(rig, lp, clip.local_rotations, travel, terrain,
                                               characters, frames, ad, 60.0, extent,
                                               step=step, **opts)
        q = contact_quality(terrain, src, res, floors, step * clip.frame_time)
        figures[label] = q
        out(f"  {label:<24s} {q}")
        out(f"  {'':<24s} Crowd.update: {dt * 1e3:.2f} ms per frame")
    return figures


if __name__ == "__main__":
    figs = main(*(int(a) for a in sys.argv[1:3]))
    after = figs["adapted (Adaptation())"]
    if not (after.sole_p95 < 0.01 and after.placed >= 0.99):
        sys.exit("CHECK FAILED: planted feet off the ground")
