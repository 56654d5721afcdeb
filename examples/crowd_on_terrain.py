"""A crowd's feet on real terrain: contact raycasts, two-bone legs, one-bone foot alignment.

    python examples/crowd_on_terrain.py [characters]

Ground: the USGS Jacksboro fault elevation model that ships with matplotlib, cells rescaled to
0.5 m (heights alike), so slopes are walkable but far from flat.  The frame itself is
``meep_ik.demo.legs_on_terrain``: every character has two legs (hip, knee, ankle) in a
straight-down rest pose with the hips 0.9 m above the ground; one frame for the whole crowd is
``terrain_contacts`` -> ``two_bone_ik_batch`` -> ``align_bones``, and the solved ankles and
feet are checked by forward kinematics.
"""
import sys

import numpy as np
from matplotlib import cbook

from meep_ik.demo import legs_ok, legs_on_terrain


def main(characters=2000):
    dem = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float32)
    heights = (dem - dem.min()) * np.float32(0.5 / 74.5)    # 74.5 m cells -> 0.5 m, heights alike
    return legs_on_terrain(heights, 0.5, characters, label="the Jacksboro DEM")


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    err, tilt, _, _ = main(n)
    if not legs_ok(err, tilt, 2 * n):
        sys.exit("CHECK FAILED: ankles off their contacts or feet off the ground normal")
