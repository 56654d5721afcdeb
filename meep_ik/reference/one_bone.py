"""Pure-Python reference for one-bone surface alignment (1BSA): the slow, obvious truth.

No numba, no numpy: plain floats and tuples, written the textbook way (so it shares no
code path with the kernel): shortest arc by axis-angle from ``atan2(|a x n|, a . n)``,
aligned = clamp(arc) * world, result = the classic ``acos``-based slerp with sign fix.
Quaternions are (x, y, z, w) tuples, Hamilton product, ``mul(a, b)`` applies ``b`` first.
"""
import math

from ._vec import cross as _cross, dot as _dot, qconj as q_conj, qmul as q_mul

__all__ = ["align_bone", "align_bones", "contact_influence", "q_mul", "q_rotate", "q_slerp"]


def q_normalize(q):
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q) if n > 0 else (0.0, 0.0, 0.0, 1.0)


def q_rotate(q, v):
    """q v q* for a unit quaternion q."""
    p = q_mul(q_mul(q, (v[0], v[1], v[2], 0.0)), q_conj(q))
    return (p[0], p[1], p[2])


def _perpendicular(a):
    """e x a, e the world axis least aligned with a (the rule of quat.v_any_perpendicular)."""
    ax, ay, az = abs(a[0]), abs(a[1]), abs(a[2])
    if ax <= ay and ax <= az:
        e = (1.0, 0.0, 0.0)
    elif ay <= az:
        e = (0.0, 1.0, 0.0)
    else:
        e = (0.0, 0.0, 1.0)
    return _cross(e, a)


def q_slerp(a, b, t):
    """Spherical linear interpolation on the shorter path, unit length."""
    d = sum(x * y for x, y in zip(a, b))
    if d < 0.0:
        b = tuple(-c for c in b)
        d = -d
    if d > 1.0 - 1e-12:
        return q_normalize(tuple(x + t * (y - x) for x, y in zip(a, b)))
    theta = math.acos(min(d, 1.0))
    sa = math.sin((1.0 - t) * theta) / math.sin(theta)
    sb = math.sin(t * theta) / math.sin(theta)
    return q_normalize(tuple(sa * x + sb * y for x, y in zip(a, b)))


def align_bone(rotation, axis, normal, weight=1.0, limit=math.pi, parent=None):
    """New rotation of one bone (the frame of ``rotation``: world, or local under ``parent``).

    ``weight`` = strength * influence, clamped to [0, 1]; ``limit`` in radians.  A weight of
    0, a zero axis or a zero normal returns ``rotation`` unchanged.
    """
    rotation = tuple(float(c) for c in rotation)
    parent = (0.0, 0.0, 0.0, 1.0) if parent is None else tuple(float(c) for c in parent)
    w = min(max(float(weight), 0.0), 1.0)
    lim = min(max(float(limit), 0.0), math.pi)
    world = q_mul(parent, rotation)
    a = q_rotate(world, tuple(float(c) for c in axis))
    n = tuple(float(c) for c in normal)
    la, ln = _dot(a, a), _dot(n, n)
    # zero vectors, as the kernel counts them (its float32 products need |a|^3 |n| > 1e-12)
    if w <= 0.0 or la <= 1e-12 or ln <= 1e-12 or la * la * la * ln <= 1e-24:
        return rotation
    c = _cross(a, n)
    cc = _dot(c, c)
    # parallel or opposite, up to the float32 rounding of the inputs (sin <= ~3e-7: the
    # kernel's threshold)
    if cc <= 1e-13 * la * ln:
        theta = 0.0 if _dot(a, n) > 0 else math.pi
        c = _perpendicular(a)
        cc = _dot(c, c)
    else:
        theta = math.atan2(math.sqrt(cc), _dot(a, n))
    u = tuple(x / math.sqrt(cc) for x in c)
    ang = min(theta, lim)
    arc = (u[0] * math.sin(ang / 2), u[1] * math.sin(ang / 2), u[2] * math.sin(ang / 2),
           math.cos(ang / 2))
    aligned = q_mul(arc, world)
    new_world = q_slerp(world, aligned, w)
    return q_normalize(q_mul(q_conj(parent), new_world))


def align_bones(rotations, axes, normals, weights, limits, parents=None):
    """``align_bone`` over sequences (``axes`` one per bone; use ``[axis] * n`` to share)."""
    out = []
    for i in range(len(rotations)):
        out.append(align_bone(rotations[i], axes[i], normals[i], weights[i], limits[i],
                              None if parents is None else parents[i]))
    return out


def contact_influence(hover, limb, dmin, dmax):
    """Influence of one contact: hover (metres above surface + offset) normalised by limb."""
    if hover <= 0.0:
        return 1.0
    x = hover / limb
    if x <= dmin:
        return 1.0
    if x >= dmax:
        return 0.0
    return (dmax - x) / (dmax - dmin)
