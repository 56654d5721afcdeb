"""Pure-Python two-bone IK: the slow, obvious statement of ``meep_ik.two_bone``'s semantics.

Plain floats, tuples and ``math``; no numba, no numpy.  Same algorithm, same status bits and the
same fallbacks as the njit kernel, written for reading:

0. non-finite input: rotations kept, ``NON_FINITE``; every quaternion used at unit length;
1. clamp the target distance to ``[|lab - lbc| + eps, lab + lbc - eps]`` (optionally soften it);
2. choose the final bend plane (pole, else the current plane turned as little as possible; a
   straight limb bends toward bone B's local -Z);
3. place the knee by the cosine rule in that plane;
4. each bone's world delta = the rotation taking its old (direction, plane normal) frame onto
   its new one; convert to local deltas and blend by weight.
"""
import math

from ._vec import add as _add, cross as _cross, dot as _dot, perpendicular as _perp  # noqa: F401
from ._vec import qconj as _qconj, qmul as _qmul, qnorm2 as _qnorm2, scale as _scale, sub as _sub  # noqa: F401
from ._vec import qnormalize as _qunit, unit as _unit

__all__ = [
    "two_joint_ik", "solve_limb", "two_bone_ik_batch",
    "OK", "UNREACHABLE", "SOFTENED", "TARGET_AT_ROOT", "ZERO_LENGTH_BONE",
    "DEGENERATE_PLANE", "NON_UNIT_QUATERNION", "PARTIAL_WEIGHT", "NON_FINITE", "MISSED",
]

OK = 0
UNREACHABLE = 1
SOFTENED = 2
TARGET_AT_ROOT = 4
ZERO_LENGTH_BONE = 8
DEGENERATE_PLANE = 16
NON_UNIT_QUATERNION = 32
PARTIAL_WEIGHT = 64
NON_FINITE = 128
MISSED = UNREACHABLE | SOFTENED | ZERO_LENGTH_BONE | PARTIAL_WEIGHT | NON_FINITE

TINY = 1e-30     # squared lengths below this are zero
PAR2 = 1e-10     # sin^2 below this: parallel
UNIT_TOL = 1e-3  # | |q|^2 - 1 | above this: non-unit quaternion


def _reject(u, axis):
    """u minus its component along the unit vector axis."""
    return _sub(u, _scale(axis, _dot(u, axis)))


def _frame_quat(e1, e2, f1, f2):
    """Unnormalised quaternion of the rotation taking frame (e1, e2, e1 x e2) onto
    (f1, f2, f1 x f2): rotation matrix M = sum f_k e_k^T, then Shepperd's method."""
    e3 = _cross(e1, e2)
    f3 = _cross(f1, f2)
    m = [[f1[r] * e1[s] + f2[r] * e2[s] + f3[r] * e3[s] for s in range(3)] for r in range(3)]
    tw = 1.0 + m[0][0] + m[1][1] + m[2][2]
    tx = 1.0 + m[0][0] - m[1][1] - m[2][2]
    ty = 1.0 - m[0][0] + m[1][1] - m[2][2]
    tz = 1.0 - m[0][0] - m[1][1] + m[2][2]
    s21, s02, s10 = m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]
    p01, p02, p12 = m[0][1] + m[1][0], m[0][2] + m[2][0], m[1][2] + m[2][1]
    if tw >= tx and tw >= ty and tw >= tz:
        return (s21, s02, s10, tw)
    if tx >= ty and tx >= tz:
        return (tx, p01, p02, s21)
    if ty >= tz:
        return (p01, ty, p12, s02)
    return (p02, p12, tz, s10)


def solve_limb(a, b, c, t, eps, a_gr, b_gr, a_lr, b_lr, pole=None, weight=1.0, soften=0.0):
    """Solve one limb.  Positions are 3-sequences, rotations 4-sequences (x, y, z, w).

    Returns ``(new_a_lr, new_b_lr, status)`` with the rotations as 4-tuples.
    """
    a, b, c, t = tuple(a), tuple(b), tuple(c), tuple(t)
    a_gr, b_gr, a_lr, b_lr = tuple(a_gr), tuple(b_gr), tuple(a_lr), tuple(b_lr)
    status = OK
    if not all(abs(_qnorm2(q) - 1.0) <= UNIT_TOL for q in (a_gr, b_gr, a_lr, b_lr)):  # NaN too
        status |= NON_UNIT_QUATERNION
    # every quaternion is used at unit length; a squared norm <= TINY -> identity
    squares = [_qnorm2(q) for q in (a_gr, b_gr, a_lr, b_lr)]
    a_gr, b_gr, a_lr_n, b_lr_n = (_qunit(q) for q in (a_gr, b_gr, a_lr, b_lr))

    ab, bc, at = _sub(b, a), _sub(c, b), _sub(t, a)
    lab2, lbc2, dt2 = _dot(ab, ab), _dot(bc, bc), _dot(at, at)
    # NaN/inf anywhere (or squares too large for a float): leave the rotations as they were
    squares += [lab2 * lbc2, dt2]
    if pole is not None:
        q = _sub(tuple(pole), a)
        squares.append(_dot(q, q))
    if not all(x < math.inf for x in squares):
        return a_lr, b_lr, NON_FINITE
    if lab2 <= TINY or lbc2 <= TINY:
        return a_lr, b_lr, ZERO_LENGTH_BONE | (status & NON_UNIT_QUATERNION)
    lab, lbc, dt = math.sqrt(lab2), math.sqrt(lbc2), math.sqrt(dt2)
    e_ab, e_bc = _scale(ab, 1.0 / lab), _scale(bc, 1.0 / lbc)

    # 1. reach
    hi = lab + lbc - eps
    lo = abs(lab - lbc) + eps
    if dt < lo or dt > hi:
        status |= UNREACHABLE
    d = dt
    if soften > 0.0:
        ds = soften * hi
        da = hi - ds
        if dt > da and ds > 0.0:
            # eases from slope 1 at da toward hi, never past it (no knee pop)
            d = da + ds * (dt - da) / (ds + dt - da)
            status |= SOFTENED
    d = min(max(d, lo), hi)
    d = max(d, abs(lab - lbc))      # eps beyond the shorter bone: [lo, hi] is empty

    # target direction
    if dt2 > TINY:
        u2 = _scale(at, 1.0 / dt)
    else:
        u2 = e_ab
        status |= TARGET_AT_ROOT

    # 2. current plane normal n; the knee sits on the side u x n
    n = _cross(ab, bc)
    if _dot(n, n) <= PAR2 * lab2 * lbc2:                 # straight limb
        k = (-2.0 * (b_gr[0] * b_gr[2] + b_gr[1] * b_gr[3]),  # bone B's local -Z in world
             -2.0 * (b_gr[1] * b_gr[2] - b_gr[0] * b_gr[3]),
             -(b_gr[3] ** 2 + b_gr[2] ** 2 - b_gr[0] ** 2 - b_gr[1] ** 2))
        n = _cross(k, e_ab)
        if _dot(n, n) <= PAR2:
            n = _perp(e_ab)
            status |= DEGENERATE_PLANE
    n = _unit(n)

    # final plane normal m, perpendicular to u2
    m = _reject(n, u2)                                     # current plane, turned least
    plane_bad = False
    if _dot(m, m) <= PAR2:                                 # target along the plane normal
        m = _scale(e_ab, 1.0 if _dot(n, u2) < 0.0 else -1.0)
        plane_bad = True
    if pole is not None:
        q = _sub(tuple(pole), a)
        o = _cross(q, u2)                                  # knee toward the pole
        plane_bad = _dot(o, o) <= PAR2 * _dot(q, q)
        if not plane_bad:
            m = o
    if plane_bad:
        status |= DEGENERATE_PLANE
    m = _unit(_reject(m, u2))
    v2 = _cross(u2, m)

    # 3. cosine rule
    x = (lab2 - lbc2 + d * d) / (2.0 * d) if d > 0.0 else 0.0
    x = min(max(x, -lab), lab)
    h = math.sqrt(max(lab2 - x * x, 0.0))
    f_ab = _scale(_add(_scale(u2, x), _scale(v2, h)), 1.0 / lab)
    f_bc = _scale(_sub(_scale(u2, d - x), _scale(v2, h)), 1.0 / lbc)

    # 4. world deltas, frames (bone direction, plane normal made exactly perpendicular)
    qa = _frame_quat(e_ab, _reject(n, e_ab), f_ab, m)
    qb = _frame_quat(e_bc, _reject(n, e_bc), f_bc, m)
    sqa, sqb = math.sqrt(_qnorm2(qa)), math.sqrt(_qnorm2(qb))
    # local deltas: a_gr^-1 dA a_gr and b_gr^-1 dA^-1 dB b_gr (unnormalised; scales sa, sb)
    da_ = _qmul(_qmul(_qconj(a_gr), qa), a_gr)
    db_ = _qmul(_qmul(_qconj(b_gr), _qmul(_qconj(qa), qb)), b_gr)
    sa, sb = sqa, sqa * sqb

    w = weight if weight > 0.0 else 0.0
    w = min(w, 1.0)
    if w < 1.0:
        status |= PARTIAL_WEIGHT
    if w <= 0.0:
        return a_lr, b_lr, status

    def blend(local, delta, scale):
        s = w if delta[3] >= 0.0 else -w                  # shortest path
        blended = (s * delta[0], s * delta[1], s * delta[2], s * delta[3] + (1.0 - w) * scale)
        out = _qmul(local, blended)
        n2 = _qnorm2(out)
        if n2 <= TINY:
            return (0.0, 0.0, 0.0, 1.0)
        inv = 1.0 / math.sqrt(n2)
        return tuple(v * inv for v in out)

    return blend(a_lr_n, da_, sa), blend(b_lr_n, db_, sb), status


def two_joint_ik(a, b, c, t, eps, a_gr, b_gr, a_lr, b_lr, pole=None, weight=1.0, soften=0.0,
                 return_status=False):
    """Reference of ``meep_ik.two_joint_ik``: writes ``a_lr[:]`` and ``b_lr[:]`` (lists or
    arrays) and returns reached (or the status with ``return_status=True``)."""
    na, nb, status = solve_limb(a, b, c, t, eps, a_gr, b_gr, a_lr, b_lr, pole, weight, soften)
    for i in range(4):
        a_lr[i] = na[i]
        b_lr[i] = nb[i]
    return status if return_status else (status & MISSED) == 0


def two_bone_ik_batch(a, b, c, t, eps, a_gr, b_gr, a_lr, b_lr, pole=None, weight=1.0,
                      soften=0.0):
    """Reference batch: sequences of rows (lists of lists are fastest); writes a_lr[i][:] and
    b_lr[i][:]; ``weight`` is a float or one per limb.  Returns the list of statuses."""
    out = []
    per_limb = not isinstance(weight, (int, float))
    for i in range(len(a)):
        na, nb, status = solve_limb(a[i], b[i], c[i], t[i], eps, a_gr[i], b_gr[i], a_lr[i],
                                    b_lr[i], None if pole is None else pole[i],
                                    weight[i] if per_limb else weight, soften)
        ra, rb = a_lr[i], b_lr[i]
        for k in range(4):
            ra[k] = na[k]
            rb[k] = nb[k]
        out.append(status)
    return out
