"""Scalar vec3 / quaternion helpers for njit code.

Everything works on scalars and returns tuples so numba keeps the values in registers
(no temporary arrays).  Quaternions are (x, y, z, w), Hamilton product; ``q_mul(a, b)``
applies ``b`` first.  Every helper is total: finite input gives finite output, degenerate
cases (zero vectors, opposite vectors) have a documented fallback instead of NaN.
"""
import math

from ._jit import jit

# Below this squared length a vector is treated as zero (no direction).
TINY2 = 1e-30


@jit
def v_dot(ax, ay, az, bx, by, bz):
    return ax * bx + ay * by + az * bz


@jit
def v_cross(ax, ay, az, bx, by, bz):
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@jit
def v_normalize(x, y, z, fx, fy, fz):
    """Unit vector along (x, y, z); the fallback (fx, fy, fz) when it has no length."""
    l2 = x * x + y * y + z * z
    if l2 > TINY2:
        inv = 1.0 / math.sqrt(l2)
        return x * inv, y * inv, z * inv
    return fx, fy, fz


@jit
def v_any_perpendicular(x, y, z):
    """A unit vector perpendicular to the unit vector (x, y, z)."""
    # Cross with the world axis least aligned with v: never degenerate.
    ax, ay, az = abs(x), abs(y), abs(z)
    if ax <= ay and ax <= az:
        px, py, pz = 0.0, -z, y          # X x v
    elif ay <= az:
        px, py, pz = z, 0.0, -x          # Y x v
    else:
        px, py, pz = -y, x, 0.0          # Z x v
    return v_normalize(px, py, pz, 1.0, 0.0, 0.0)


@jit
def q_mul(ax, ay, az, aw, bx, by, bz, bw):
    """Hamilton product a * b (b applied first)."""
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


@jit
def q_conj(x, y, z, w):
    return -x, -y, -z, w


@jit
def q_normalize(x, y, z, w):
    """Unit quaternion; identity for a zero quaternion."""
    l2 = x * x + y * y + z * z + w * w
    if l2 > TINY2:
        inv = 1.0 / math.sqrt(l2)
        return x * inv, y * inv, z * inv, w * inv
    return 0.0, 0.0, 0.0, 1.0


@jit
def q_rotate(qx, qy, qz, qw, vx, vy, vz):
    """Rotate vector v by unit quaternion q (q v q*), without building a matrix."""
    # t = 2 q.xyz x v ; v' = v + w t + q.xyz x t
    tx, ty, tz = v_cross(qx, qy, qz, vx, vy, vz)
    tx, ty, tz = 2.0 * tx, 2.0 * ty, 2.0 * tz
    cx, cy, cz = v_cross(qx, qy, qz, tx, ty, tz)
    return vx + qw * tx + cx, vy + qw * ty + cy, vz + qw * tz + cz


@jit
def q_from_axis_angle(ax, ay, az, angle):
    """Rotation of ``angle`` radians about the axis (normalised here; zero axis -> identity)."""
    l2 = ax * ax + ay * ay + az * az
    if l2 <= TINY2:
        return 0.0, 0.0, 0.0, 1.0
    s = math.sin(0.5 * angle) / math.sqrt(l2)
    return ax * s, ay * s, az * s, math.cos(0.5 * angle)


@jit
def q_from_unit_vectors(ux, uy, uz, vx, vy, vz):
    """Shortest-arc rotation taking unit vector u onto unit vector v.

    Built from the half-way vector h = (u + v) / |u + v|: q = (u x h, u . h), accurate at
    every angle, nearly opposite vectors included.  Exactly opposite vectors (|u + v| < 1e-10)
    have no unique shortest arc: a half turn about an axis perpendicular to u is returned.
    """
    hx, hy, hz = ux + vx, uy + vy, uz + vz
    h2 = hx * hx + hy * hy + hz * hz
    if h2 < 1e-20:
        px, py, pz = v_any_perpendicular(ux, uy, uz)
        return px, py, pz, 0.0
    inv = 1.0 / math.sqrt(h2)
    hx, hy, hz = hx * inv, hy * inv, hz * inv
    cx, cy, cz = v_cross(ux, uy, uz, hx, hy, hz)
    return q_normalize(cx, cy, cz, v_dot(ux, uy, uz, hx, hy, hz))


@jit
def q_angle(x, y, z, w):
    """Rotation angle in [0, pi] of a unit quaternion (either sign)."""
    s = math.sqrt(x * x + y * y + z * z)
    return 2.0 * math.atan2(s, abs(w))


@jit
def q_nlerp(ax, ay, az, aw, bx, by, bz, bw, t):
    """Normalised lerp from a to b on the shorter path (b's sign flipped if a.b < 0)."""
    if ax * bx + ay * by + az * bz + aw * bw < 0.0:
        bx, by, bz, bw = -bx, -by, -bz, -bw
    s = 1.0 - t
    return q_normalize(s * ax + t * bx, s * ay + t * by, s * az + t * bz, s * aw + t * bw)


@jit
def q_slerp(ax, ay, az, aw, bx, by, bz, bw, t):
    """Spherical lerp from a to b on the shorter path; unit length output.

    Nearly identical inputs fall back to nlerp (sin(theta) -> 0).
    """
    d = ax * bx + ay * by + az * bz + aw * bw
    if d < 0.0:
        bx, by, bz, bw = -bx, -by, -bz, -bw
        d = -d
    if d > 0.9995:
        return q_nlerp(ax, ay, az, aw, bx, by, bz, bw, t)
    theta = math.acos(d)
    sin_t = math.sin(theta)
    wa = math.sin((1.0 - t) * theta) / sin_t
    wb = math.sin(t * theta) / sin_t
    return q_normalize(wa * ax + wb * bx, wa * ay + wb * by, wa * az + wb * bz, wa * aw + wb * bw)
