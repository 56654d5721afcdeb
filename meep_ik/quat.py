"""NumPy helpers for arrays of quaternions (x, y, z, w) and vectors, for setup and checks.

Vectorised over leading axes, any float dtype; Hamilton product, ``q_mul(a, b)`` applies ``b``
first.  These are conveniences around the solvers (forward kinematics of a solved pose, say),
not part of any per-frame kernel.
"""
import numpy as np

__all__ = ["q_mul", "q_conj", "q_rotate", "from_wxyz", "to_wxyz"]


def _order(q, name, idx):
    a = np.asarray(q)
    if a.shape[-1:] != (4,):
        raise ValueError(f"{name}: expected quaternions of shape (..., 4), got {a.shape}")
    return a[..., idx]


def from_wxyz(q):
    """Quaternions ``w, x, y, z`` (Blender, trimesh.transformations, MuJoCo, pytorch3d) as
    meep_ik's ``x, y, z, w`` (glTF, scipy, Unity, Unreal): a new (..., 4) array, the dtype
    kept."""
    return _order(q, "q", [1, 2, 3, 0])


def to_wxyz(q):
    """meep_ik's ``x, y, z, w`` quaternions as ``w, x, y, z``: a new (..., 4) array."""
    return _order(q, "q", [3, 0, 1, 2])


def q_mul(a, b):
    """Hamilton product ``a * b`` of (..., 4) arrays."""
    a, b = np.asarray(a), np.asarray(b)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def q_conj(q):
    """Conjugate (the inverse of a unit quaternion) of a (..., 4) array."""
    q = np.asarray(q)
    return q * np.array([-1, -1, -1, 1], q.dtype)


def q_rotate(q, v):
    """Rotate (..., 3) vectors ``v`` by unit quaternions ``q`` (..., 4)."""
    q, v = np.asarray(q), np.asarray(v)
    ux, uy, uz, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    # v + w t + u x t with t = 2 u x v, the cross products written out as np.cross forms
    # them (the same products and differences, so the same bits), without its per-call
    # overhead (~10 us, most of this function's time on the IK system's small batches)
    tx = 2 * (uy * vz - uz * vy)
    ty = 2 * (uz * vx - ux * vz)
    tz = 2 * (ux * vy - uy * vx)
    return np.stack([vx + w * tx + (uy * tz - uz * ty),
                     vy + w * ty + (uz * tx - ux * tz),
                     vz + w * tz + (ux * ty - uy * tx)], axis=-1)
