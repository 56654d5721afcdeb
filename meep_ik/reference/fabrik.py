"""Plain-Python FABRIK: the same semantics as ``meep_ik.fabrik``, written to be obviously right.

Chains are lists of ``(x, y, z)`` tuples; rotations lists of ``(x, y, z, w)``.  float64
throughout (Python floats), so agreement with the float32 kernels is to float32 rounding.
"""
import math

from . import _vec as _v

__all__ = ["fabrik_reference", "fabrik_rotations_reference"]

TINY2 = _v.TINY2
LEN_RTOL = 1e-5  # relative bone-length slack of the already-solved check
_sub, _add_scaled, _dot = _v.sub, _v.add_scaled, _v.dot
_unit, _perpendicular, _qmul = _v.unit, _v.perpendicular, _v.qmul


def _constrain(d, r, cone, h):
    """Hinge: project d (and r) into the plane perpendicular to h; cone: clamp angle(d, r)."""
    hinge = _dot(h, h) > 0.0
    if hinge:
        h = _unit(h)  # axes are accepted within 1e-3 of unit length
        k = _dot(r, h)
        r = _unit(_add_scaled(r, h, -k), _perpendicular(h))
        k = _dot(d, h)
        d = _unit(_add_scaled(d, h, -k), r)
    if cone < math.pi:
        c = _dot(d, r)
        cmax = math.cos(cone)
        if c < cmax:
            q = _add_scaled(d, r, -c)
            near = False
            if c < -0.5:
                # d (nearly) opposite r: the part of d across r is mostly rounding; r
                # renormalised, that part projected twice, and within 1e-6 rad of -r (any
                # side is as good) the fallback
                if not hinge:
                    r = _unit(r, r)
                    c = _dot(d, r)
                q = _add_scaled(d, r, -c)
                q = _add_scaled(q, r, -_dot(q, r))
                near = _dot(q, q) <= 1e-12
            if hinge:
                f = (h[1] * r[2] - h[2] * r[1], h[2] * r[0] - h[0] * r[2], h[0] * r[1] - h[1] * r[0])
            else:
                f = _perpendicular(r)
            q = f if near else _unit(q, f)
            s = math.sin(cone)
            d = (r[0] * cmax + q[0] * s, r[1] * cmax + q[1] * s, r[2] * cmax + q[2] * s)
    return d


def fabrik_reference(joints, lengths, origin, target, max_iterations=4, distance_tolerance=1e-7,
                     cone_limits=None, hinge_axes=None):
    """Solve one chain; returns ``(new_joints, iterations, distance_sq)``.

    joints: list of n (x, y, z); lengths: n-1 floats; origin, target: (x, y, z).
    cone_limits (n-1 floats) / hinge_axes (n-1 unit triples or zeros): optional joint limits.
    """
    p = [tuple(float(c) for c in j) for j in joints]
    L = [float(x) for x in lengths]
    o = tuple(float(c) for c in origin)
    t = tuple(float(c) for c in target)
    n = len(p)
    u = _unit(_sub(t, o), (0.0, 1.0, 0.0))
    neg_u = (-u[0], -u[1], -u[2])
    limited = cone_limits is not None or hinge_axes is not None
    cone = [float(c) for c in cone_limits] if cone_limits is not None else [math.pi] * (n - 1)
    hinge = [tuple(float(c) for c in h) for h in hinge_axes] if hinge_axes is not None else [(0.0, 0.0, 0.0)] * (n - 1)
    r0 = _unit(_sub(p[1], p[0]), u) if n > 1 else u

    def err():
        d = _sub(p[-1], t)
        return _dot(d, d)

    if not limited and math.sqrt(_dot(_sub(t, o), _sub(t, o))) > sum(L):
        p[0] = o
        for i in range(n - 1):
            p[i + 1] = _add_scaled(p[i], u, L[i])
        return p, 0, err()

    def bones_kept():
        return all(abs(math.sqrt(_dot(_sub(p[i + 1], p[i]), _sub(p[i + 1], p[i]))) - L[i]) <= LEN_RTOL * L[i]
                   for i in range(n - 1))

    # already solved (root on origin, tip within tolerance, bones at their lengths): untouched
    if p[0] == o and err() <= distance_tolerance and bones_kept():
        return p, 0, err()
    # every joint on the line through origin and target (within 1e-6 rad seen from the
    # origin): no pass can bend the chain off it, so it starts from a shallow bow, interior
    # joint j moved c * min(length to j, length past j) along a fixed perpendicular, with
    # c = min(0.1, sqrt(1 - (D / total)^2)) for the target's distance D (no bow at full reach)
    if not limited and n >= 3 and max_iterations > 0 and all(
            _dot(c, c) <= 1e-12 * _dot(v, v)
            for v in (_sub(q, o) for q in p)
            for c in [(v[1] * u[2] - v[2] * u[1], v[2] * u[0] - v[0] * u[2], v[0] * u[1] - v[1] * u[0])]):
        side = _perpendicular(u)
        total = sum(L)
        f = math.sqrt(_dot(_sub(t, o), _sub(t, o))) / (total if total > 0.0 else 1.0)
        c = min(0.1, math.sqrt(max(1.0 - f * f, 0.0)))
        for j in range(1, n - 1):
            p[j] = _add_scaled(p[j], side, c * min(sum(L[:j]), sum(L[j:])))
    iterations = 0
    for it in range(max_iterations):
        iterations = it + 1
        p[-1] = t
        e = r0
        for j in range(n - 2, -1, -1):
            if limited:
                d = _unit(_sub(p[j + 1], p[j]), u)
                if j < n - 2:
                    d = _constrain(d, e, cone[j + 1], (0.0, 0.0, 0.0))
                if j == 0:
                    d = _constrain(d, r0, cone[0], (0.0, 0.0, 0.0))
                d = _constrain(d, d, math.pi, hinge[j])
                p[j] = _add_scaled(p[j + 1], d, -L[j])
                e = d
            else:
                back = _unit(_sub(p[j], p[j + 1]), neg_u)
                p[j] = _add_scaled(p[j + 1], back, L[j])
        p[0] = o
        prev = r0
        for i in range(n - 1):
            d = _unit(_sub(p[i + 1], p[i]), prev if limited else u)
            if limited:
                d = _constrain(d, prev, cone[i], hinge[i])
            p[i + 1] = _add_scaled(p[i], d, L[i])
            prev = d
        if err() <= distance_tolerance:
            break
    return p, iterations, err()


def _from_unit_vectors(u, v):
    """Shortest arc u -> v from the half-way vector h: q = (u x h, u . h)."""
    h = (u[0] + v[0], u[1] + v[1], u[2] + v[2])
    if _dot(h, h) < 1e-20:
        px, py, pz = _perpendicular(u)
        return (px, py, pz, 0.0)
    h = _unit(h, h)
    c = (u[1] * h[2] - u[2] * h[1], u[2] * h[0] - u[0] * h[2], u[0] * h[1] - u[1] * h[0])
    q = (c[0], c[1], c[2], _dot(u, h))
    n = math.sqrt(sum(x * x for x in q))
    return tuple(x / n for x in q)


def fabrik_rotations_reference(before, after, rotations):
    """World rotations after a solve: bone i gets the shortest arc before->after times its rotation.

    The tip joint, zero-length bones (shorter than 1e-12) and bones whose vector did not
    change keep their rotation; a zero rotation counts as identity.  Returns a new list.
    """
    out = [tuple(float(c) for c in r) for r in rotations]
    for i in range(len(before) - 1):
        b = _sub(before[i + 1], before[i])
        a = _sub(after[i + 1], after[i])
        if _dot(b, b) <= 1e-24 or _dot(a, a) <= 1e-24 or tuple(a) == tuple(b):
            continue
        r = out[i] if sum(x * x for x in out[i]) > 1e-30 else (0.0, 0.0, 0.0, 1.0)
        q = _qmul(_from_unit_vectors(_unit(b, b), _unit(a, a)), r)
        nq = math.sqrt(sum(x * x for x in q))
        out[i] = tuple(x / nq for x in q) if nq > 0.0 else (0.0, 0.0, 0.0, 1.0)
    return out
