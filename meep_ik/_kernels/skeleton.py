"""Forward-kinematics kernel for the IK system (njit only; ``meep_ik.skeleton`` prepares the
rows and checks nothing else is needed).

``fk_sorted`` walks bones sorted by depth once, each bone after its parent.  Every output
value is the same sequence of float64 operations, in the same order, as the per-level numpy
form it replaces (``skeleton._fk`` on whole levels, ``quat.q_mul`` / ``quat.q_rotate``): no
fastmath, so no fused multiply-add, and the bits are the same.  The numpy form paid ~30
small array operations per depth level, ~0.1-0.2 ms per call whatever the crowd size; this
loop costs ~10 ns per bone.
"""
from ._jit import jit


@jit
def fk_sorted(parent_rows, nroots, lp, lr, root_pos, root_rot, wp, wr):
    """World transforms of K bones sorted by depth.

    ``parent_rows`` (K,) int64: the row of each bone's parent (an earlier row; any value for
    the first ``nroots`` rows, the roots, placed by ``root_pos`` (nroots, 3) and
    ``root_rot`` (nroots, 4) instead).  ``lp`` (K, 3), ``lr`` (K, 4) float64 local
    transforms (``lr`` normalised).  Writes ``wp`` (K, 3) world positions and ``wr`` (K, 4)
    world rotations (x, y, z, w), float64.
    """
    for i in range(lp.shape[0]):
        if i < nroots:
            ax, ay, az, aw = root_rot[i, 0], root_rot[i, 1], root_rot[i, 2], root_rot[i, 3]
            px, py, pz = root_pos[i, 0], root_pos[i, 1], root_pos[i, 2]
        else:
            j = parent_rows[i]
            ax, ay, az, aw = wr[j, 0], wr[j, 1], wr[j, 2], wr[j, 3]
            px, py, pz = wp[j, 0], wp[j, 1], wp[j, 2]
        bx, by, bz, bw = lr[i, 0], lr[i, 1], lr[i, 2], lr[i, 3]
        # parent * local (quat.q_mul's order of operations)
        wr[i, 0] = aw * bx + ax * bw + ay * bz - az * by
        wr[i, 1] = aw * by - ax * bz + ay * bw + az * bx
        wr[i, 2] = aw * bz + ax * by - ay * bx + az * bw
        wr[i, 3] = aw * bw - ax * bx - ay * by - az * bz
        # parent position + q_rotate(parent, local): t = 2 u x v; v + w t + u x t
        vx, vy, vz = lp[i, 0], lp[i, 1], lp[i, 2]
        tx = 2.0 * (ay * vz - az * vy)
        ty = 2.0 * (az * vx - ax * vz)
        tz = 2.0 * (ax * vy - ay * vx)
        wp[i, 0] = px + (vx + aw * tx + (ay * tz - az * ty))
        wp[i, 1] = py + (vy + aw * ty + (az * tx - ax * tz))
        wp[i, 2] = pz + (vz + aw * tz + (ax * ty - ay * tx))
