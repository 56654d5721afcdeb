"""Plain-Python 3-vector and quaternion helpers shared by the reference solvers.

Vectors are 3-tuples, quaternions 4-tuples (x, y, z, w), Hamilton product, ``qmul(a, b)``
applies ``b`` first.  Floats and ``math`` only.
"""
import math

TINY2 = 1e-30  # squared lengths below this have no direction


def sub(u, v):
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


def add(u, v):
    return (u[0] + v[0], u[1] + v[1], u[2] + v[2])


def scale(u, s):
    return (u[0] * s, u[1] * s, u[2] * s)


def add_scaled(u, d, s):
    """u + d * s."""
    return (u[0] + d[0] * s, u[1] + d[1] * s, u[2] + d[2] * s)


def dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def cross(u, v):
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def unit(u, fallback=None):
    """u / |u|; ``fallback`` when u has no length (without one, u must have a length)."""
    l2 = dot(u, u)
    if fallback is not None and l2 <= TINY2:
        return fallback
    return scale(u, 1.0 / math.sqrt(l2))


def perpendicular(u):
    """A unit vector perpendicular to the unit vector u: the least aligned world axis x u."""
    ax, ay, az = abs(u[0]), abs(u[1]), abs(u[2])
    if ax <= ay and ax <= az:
        p = (0.0, -u[2], u[1])
    elif ay <= az:
        p = (u[2], 0.0, -u[0])
    else:
        p = (-u[1], u[0], 0.0)
    return unit(p, (1.0, 0.0, 0.0))


def qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def qconj(q):
    return (-q[0], -q[1], -q[2], q[3])


def qnorm2(q):
    return q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]


def qnormalize(q):
    """Unit quaternion; identity for one with no length."""
    n2 = qnorm2(q)
    if not n2 > TINY2:
        return (0.0, 0.0, 0.0, 1.0)
    inv = 1.0 / math.sqrt(n2)
    return tuple(v * inv for v in q)
