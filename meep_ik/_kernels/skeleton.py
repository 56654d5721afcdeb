"""Forward-kinematics kernels (njit only; ``meep_ik.skeleton`` checks the input first).

``fk_sorted`` (the IK system's: the bones its solvers read and their ancestors) walks bones
sorted by depth once, each bone after its parent; ``fk_poses`` (``forward_kinematics``)
walks every pose of one skeleton the same way, bones in index order (each parent comes
first).  Every output value is the same sequence of float64 operations, in the same order,
as the per-level numpy form (``skeleton._fk``, with ``quat.q_mul`` / ``quat.q_rotate``),
because these loops call the scalar twins of those two (``_kernels.quat``): no fastmath, so
no fused multiply-add, and the same bits (tests compare them).  The numpy form
pays ~30 small array operations per depth level, ~0.1-0.2 ms per call whatever the size;
these loops ~10 ns per bone with the wrapper's conversions (measured at 21,000 bones).
"""
from ._jit import jit
from .quat import q_mul, q_rotate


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
        # scalars, not row views: a view per bone costs as much as the bone's arithmetic
        if i < nroots:
            ax, ay, az, aw = root_rot[i, 0], root_rot[i, 1], root_rot[i, 2], root_rot[i, 3]
            px, py, pz = root_pos[i, 0], root_pos[i, 1], root_pos[i, 2]
        else:
            j = parent_rows[i]
            ax, ay, az, aw = wr[j, 0], wr[j, 1], wr[j, 2], wr[j, 3]
            px, py, pz = wp[j, 0], wp[j, 1], wp[j, 2]
        wr[i, 0], wr[i, 1], wr[i, 2], wr[i, 3] = q_mul(ax, ay, az, aw, lr[i, 0], lr[i, 1],
                                                       lr[i, 2], lr[i, 3])
        x, y, z = q_rotate(ax, ay, az, aw, lp[i, 0], lp[i, 1], lp[i, 2])
        wp[i, 0], wp[i, 1], wp[i, 2] = px + x, py + y, pz + z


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
                ax, ay, az, aw = root_rot[p, 0], root_rot[p, 1], root_rot[p, 2], root_rot[p, 3]
                px, py, pz = root_pos[p, 0], root_pos[p, 1], root_pos[p, 2]
            else:
                ax, ay, az, aw = wr[p, j, 0], wr[p, j, 1], wr[p, j, 2], wr[p, j, 3]
                px, py, pz = wp[p, j, 0], wp[p, j, 1], wp[p, j, 2]
            wr[p, i, 0], wr[p, i, 1], wr[p, i, 2], wr[p, i, 3] = q_mul(
                ax, ay, az, aw, lr[p, i, 0], lr[p, i, 1], lr[p, i, 2], lr[p, i, 3])
            x, y, z = q_rotate(ax, ay, az, aw, lp[p, i, 0], lp[p, i, 1], lp[p, i, 2])
            wp[p, i, 0], wp[p, i, 1], wp[p, i, 2] = px + x, py + y, pz + z
