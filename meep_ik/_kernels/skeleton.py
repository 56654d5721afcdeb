"""Forward-kinematics kernels (njit only; ``meep_ik.skeleton`` checks the input first).

``fk_sorted`` (the IK system's: the bones its solvers read and their ancestors) walks bones
sorted by depth once, each bone after its parent; ``fk_poses`` (``forward_kinematics``)
walks every pose of one skeleton the same way, bones in index order (each parent comes
first).  Every output value is the same sequence of float64 operations, in the same order,
as the per-level numpy form (``skeleton._fk``, with ``quat.q_mul`` / ``quat.q_rotate``): no
fastmath, so no fused multiply-add, and the same bits (tests compare them).  The numpy form
pays ~30 small array operations per depth level, ~0.1-0.2 ms per call whatever the size;
these loops ~10 ns per bone with the wrapper's conversions (measured at 21,000 bones).
"""
from ._jit import jit, jit_inline


@jit_inline
def _place(ax, ay, az, aw, px, py, pz, bx, by, bz, bw, vx, vy, vz):
    """A bone's world transform from its parent's (rotation ``a``, position ``p``) and its
    local one (rotation ``b``, offset ``v``): ``(a * b, p + q_rotate(a, v))``, in the
    operation order of ``quat.q_mul`` / ``quat.q_rotate``."""
    rx = aw * bx + ax * bw + ay * bz - az * by
    ry = aw * by - ax * bz + ay * bw + az * bx
    rz = aw * bz + ax * by - ay * bx + az * bw
    rw = aw * bw - ax * bx - ay * by - az * bz
    # t = 2 u x v; v + w t + u x t
    tx = 2.0 * (ay * vz - az * vy)
    ty = 2.0 * (az * vx - ax * vz)
    tz = 2.0 * (ax * vy - ay * vx)
    return (rx, ry, rz, rw, px + (vx + aw * tx + (ay * tz - az * ty)),
            py + (vy + aw * ty + (az * tx - ax * tz)), pz + (vz + aw * tz + (ax * ty - ay * tx)))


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
            a, c = root_rot[i], root_pos[i]
        else:
            j = parent_rows[i]
            a, c = wr[j], wp[j]
        wr[i, 0], wr[i, 1], wr[i, 2], wr[i, 3], wp[i, 0], wp[i, 1], wp[i, 2] = _place(
            a[0], a[1], a[2], a[3], c[0], c[1], c[2], lr[i, 0], lr[i, 1], lr[i, 2], lr[i, 3],
            lp[i, 0], lp[i, 1], lp[i, 2])


@jit
def fk_poses(parents, lp, lr, root_pos, root_rot, wp, wr):
    """World transforms of m poses of one skeleton.

    ``parents`` (n,) int64, each bone's parent an earlier bone (-1: a root, placed by
    ``root_pos`` (m, 3) / ``root_rot`` (m, 4) of its pose).  ``lp`` (m, n, 3), ``lr``
    (m, n, 4) float64 local transforms (``lr`` normalised).  Writes ``wp`` (m, n, 3) and
    ``wr`` (m, n, 4) float64.
    """
    for p in range(lp.shape[0]):
        for i in range(lp.shape[1]):
            j = parents[i]
            if j < 0:
                a, c = root_rot[p], root_pos[p]
            else:
                a, c = wr[p, j], wp[p, j]
            (wr[p, i, 0], wr[p, i, 1], wr[p, i, 2], wr[p, i, 3],
             wp[p, i, 0], wp[p, i, 1], wp[p, i, 2]) = _place(
                a[0], a[1], a[2], a[3], c[0], c[1], c[2], lr[p, i, 0], lr[p, i, 1], lr[p, i, 2],
                lr[p, i, 3], lp[p, i, 0], lp[p, i, 1], lp[p, i, 2])
