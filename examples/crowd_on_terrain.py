"""A crowd's feet on real terrain: contact raycasts, two-bone legs, one-bone foot alignment.

    python examples/crowd_on_terrain.py [characters]

Ground: the USGS Jacksboro fault elevation model that ships with matplotlib, cells rescaled to
0.5 m (heights alike), so slopes are walkable but far from flat.  Every character has two legs
(hip A, knee B, ankle C) in a straight-down rest pose with the hips 0.9 m above the ground
under them.  One frame for the whole crowd is three batched steps:

1. ``terrain_contacts``: ray 1 from each hip toward its ankle, ray 2 back along the normal;
   contact point lifted by the ankle height, influence from the hover distance.
2. ``two_bone_ik_batch``: each leg reaches its contact point, the knee bent toward a pole in
   front of the character, blended by the contact influence.
3. ``align_bones``: each foot's local up axis turned onto the ground normal.

It prints how far the solved ankles are from their contacts (forward kinematics of the
written local rotations) and how well the feet meet the ground.
"""
import sys
import time

import numpy as np
from matplotlib import cbook

from meep_ik import Terrain, align_bones, terrain_contacts, two_bone_ik_batch

f32 = np.float32


def q_mul(a, b):
    """Hamilton product of (n, 4) x, y, z, w arrays (b applied first)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def q_rotate(q, v):
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def q_conj(q):
    return q * np.array([-1, -1, -1, 1], q.dtype)


def main(characters=2000):
    dem = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(f32)
    heights = (dem - dem.min()) * f32(0.5 / 74.5)
    ground = Terrain.from_heightfield(heights, spacing=0.5)
    rng = np.random.default_rng(3)

    n = 2 * characters                                  # legs
    thigh, shin, ankle_height = 0.45, 0.45, 0.08
    # characters spread over the DEM (heights[i, k] is at x = 0.5 i, z = 0.5 k), hips 0.2 m apart
    size_x, size_z = 0.5 * (heights.shape[0] - 1), 0.5 * (heights.shape[1] - 1)
    xz = rng.uniform([5.0, 5.0], [size_x - 5.0, size_z - 5.0], (characters, 2)).astype(f32)
    xz = np.repeat(xz, 2, axis=0)
    xz[0::2, 0] -= 0.1
    xz[1::2, 0] += 0.1
    down = np.tile(np.array([0, -1, 0], f32), (n, 1))
    above = np.column_stack([xz[:, 0], np.full(n, 500.0, f32), xz[:, 1]]).astype(f32)
    under = ground.raycast(above, down)                 # ground height under each hip
    hip_y = under.point[:, 1] + f32(0.9)
    A = np.column_stack([xz[:, 0], hip_y, xz[:, 1]]).astype(f32)
    B = A - np.array([0, thigh, -0.02], f32)            # knees a little forward: a bend plane
    C = A - np.array([0, thigh + shin, 0], f32)
    pole = A + np.array([0, -0.4, 1.0], f32)            # knees point forward (+Z)
    ident = np.tile(np.array([0, 0, 0, 1], f32), (n, 1))
    a_gr, b_gr = ident.copy(), ident.copy()             # rest pose: world = identity
    a_lr, b_lr = ident.copy(), ident.copy()
    feet = ident.copy()
    up = np.array([0, 1, 0], f32)

    parent = q_mul(a_gr, q_conj(a_lr))                 # world rotation of each hip's parent

    def frame():
        # IK post-processes the animated pose: start every frame from it (here: the rest pose)
        a_lr[:], b_lr[:], feet[:] = ident, ident, ident
        c = terrain_contacts(ground, A, C, f32(thigh + shin), offset=ankle_height, distance=(0.0, 0.1))
        s = two_bone_ik_batch(A, B, C, c.point, 0.001, a_gr, b_gr, a_lr, b_lr, pole=pole, weight=c.influence)
        align_bones(feet, up, c.normal, strength=1.0, influence=c.influence, limit=0.6 * np.pi)
        return c, s

    t0 = time.perf_counter()
    frame()                                             # first frame: loads the kernels
    t1 = time.perf_counter()
    contacts, status = frame()
    dt = time.perf_counter() - t1

    # forward kinematics of the local rotations that were written
    A_w = q_mul(parent, a_lr)
    B_w = q_mul(A_w, b_lr)
    B2 = A + q_rotate(A_w, q_rotate(q_conj(a_gr), B - A))
    C2 = B2 + q_rotate(B_w, q_rotate(q_conj(b_gr), C - B))
    placed = contacts.hit & (contacts.influence > 0.999)
    err = np.linalg.norm(C2 - contacts.point, axis=1)
    foot_up = q_rotate(feet.astype(float), np.broadcast_to(up, (n, 3)).astype(float))
    nrm = contacts.normal.astype(float)       # angle via atan2 in float64: arccos of a float32 dot
    tilt = np.degrees(np.arctan2(np.linalg.norm(np.cross(foot_up, nrm), axis=1), np.sum(foot_up * nrm, axis=1)))
    slope = np.degrees(np.arccos(np.clip(contacts.normal[:, 1], -1, 1)))

    print(f"{characters} characters, {n} legs on the Jacksboro DEM ({heights.shape[0]} x {heights.shape[1]} samples "
          f"of 0.5 m): one frame in {dt * 1e3:.2f} ms ({dt / n * 1e9:.0f} ns per leg; "
          f"the first frame, loading the kernels, {(t1 - t0) * 1e3:.0f} ms)")
    print(f"  contacts: {int(contacts.hit.sum())} hits; full influence on {int(placed.sum())} legs; "
          f"ground slope under the feet: median {np.median(slope[contacts.hit]):.1f} deg, max {slope[contacts.hit].max():.1f} deg")
    reached = placed & ((status & 1) == 0)
    print(f"  legs reaching their contact: {int(reached.sum())}; ankle-to-contact error by forward kinematics: "
          f"median {np.median(err[reached]) * 1e3:.4f} mm, max {err[reached].max() * 1e3:.4f} mm")
    print(f"  feet on the ground normal: median tilt {np.median(tilt[placed]):.2e} deg, max {tilt[placed].max():.2e} deg")
    return err[reached], tilt[placed], contacts, feet


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 2000)
