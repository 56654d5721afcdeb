"""A numpy-vectorised two-bone IK (same algorithm and status bits as meep_ik.two_bone), used
only as the benchmark's "plain numpy" competitor.  Whole-array float32 operations over the N
limbs, ``np.where`` for every branch; no numba.
"""
import numpy as np

from meep_ik.two_bone import (DEGENERATE_PLANE, MISSED, NON_FINITE, NON_UNIT_QUATERNION, PARTIAL_WEIGHT,
                              SOFTENED, TARGET_AT_ROOT, UNREACHABLE, ZERO_LENGTH_BONE)

F = np.float32
TINY, PAR2, UNIT_TOL = F(1e-30), F(1e-10), F(1e-3)


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _cross(u, v):
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def _frame_quat(e1, e2, f1, f2):
    e3, f3 = _cross(e1, e2), _cross(f1, f2)
    m = [[f1[r] * e1[s] + f2[r] * e2[s] + f3[r] * e3[s] for s in range(3)] for r in range(3)]
    tw = 1 + m[0][0] + m[1][1] + m[2][2]
    tx = 1 + m[0][0] - m[1][1] - m[2][2]
    ty = 1 - m[0][0] + m[1][1] - m[2][2]
    tz = 1 - m[0][0] - m[1][1] + m[2][2]
    s21, s02, s10 = m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]
    p01, p02, p12 = m[0][1] + m[1][0], m[0][2] + m[2][0], m[1][2] + m[2][1]
    uw = (tw >= tx) & (tw >= ty) & (tw >= tz)
    ux = ~uw & (tx >= ty) & (tx >= tz)
    uy = ~uw & ~ux & (ty >= tz)
    cand = [(s21, s02, s10, tw), (tx, p01, p02, s21), (p01, ty, p12, s02), (p02, p12, tz, s10)]
    return tuple(np.select([uw, ux, uy], [cand[0][i], cand[1][i], cand[2][i]], cand[3][i])
                 for i in range(4))


def two_bone_ik_numpy(a, b, c, t, eps, a_gr, b_gr, a_lr, b_lr, pole=None, weight=1.0, soften=0.0):
    """(N, 3) / (N, 4) float32 arrays; writes a_lr, b_lr; returns the (N,) uint8 status."""
    eps, soften = F(eps), F(soften)
    a, b, c, t = a.T, b.T, c.T, t.T
    ag, bg, al, bl = a_gr.T, b_gr.T, a_lr.T, b_lr.T
    st = np.zeros(a.shape[1], np.int64)
    n2 = [q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] for q in (ag, bg, al, bl)]
    st |= np.where(np.all([np.abs(x - 1) <= UNIT_TOL for x in n2], axis=0), 0, NON_UNIT_QUATERNION)
    # every quaternion at unit length (as the kernel): zero -> identity, non-finite -> kept below
    unit = []
    for q, q2 in zip((ag, bg, al, bl), n2):
        ok = (q2 > TINY) & (q2 < np.inf)
        inv = 1 / np.sqrt(np.where(ok, q2, 1))
        unit.append(tuple(np.where(ok, q[i] * inv, F(1) if i == 3 else F(0)) for i in range(4)))
    ag, bg, al_n, bl_n = unit
    ga2 = gb2 = F(1)

    ab = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
    bc = (c[0] - b[0], c[1] - b[1], c[2] - b[2])
    at = (t[0] - a[0], t[1] - a[1], t[2] - a[2])
    lab2, lbc2, dt2 = _dot(ab, ab), _dot(bc, bc), _dot(at, at)
    bones_ok = (lab2 > TINY) & (lbc2 > TINY)
    finite = np.all([x < np.inf for x in n2 + [lab2 * lbc2, dt2]], axis=0)
    lab2 = np.where(bones_ok, lab2, 1)
    lbc2 = np.where(bones_ok, lbc2, 1)
    lab, lbc, dt = np.sqrt(lab2), np.sqrt(lbc2), np.sqrt(dt2)
    e_ab = tuple(x / lab for x in ab)
    e_bc = tuple(x / lbc for x in bc)

    hi = lab + lbc - eps
    lo = np.abs(lab - lbc) + eps
    st |= np.where((dt < lo) | (dt > hi), UNREACHABLE, 0)
    d = dt
    if soften > 0:
        ds = soften * hi
        da = hi - ds
        soft = (dt > da) & (ds > 0)
        ex = dt - da
        d = np.where(soft, da + ds * ex / np.where(soft, ds + ex, 1), d)
        st |= np.where(soft, SOFTENED, 0)
    d = np.maximum(np.minimum(np.maximum(d, lo), hi), 0)

    has_dir = dt2 > TINY
    st |= np.where(has_dir, 0, TARGET_AT_ROOT)
    dts = np.where(has_dir, dt, 1)
    u2 = tuple(np.where(has_dir, at[i] / dts, e_ab[i]) for i in range(3))

    n = _cross(ab, bc)
    nn2 = _dot(n, n)
    straight = nn2 <= PAR2 * lab2 * lbc2
    k = (-2 * (bg[0] * bg[2] + bg[1] * bg[3]), -2 * (bg[1] * bg[2] - bg[0] * bg[3]),
         -(bg[3] * bg[3] + bg[2] * bg[2] - bg[0] * bg[0] - bg[1] * bg[1]))
    h = _cross(k, e_ab)
    hh2 = _dot(h, h)
    hint_par = hh2 <= PAR2 * gb2 * gb2
    ax_, ay_, az_ = np.abs(e_ab[0]), np.abs(e_ab[1]), np.abs(e_ab[2])
    cx_ = (ax_ <= ay_) & (ax_ <= az_)
    cy_ = ~cx_ & (ay_ <= az_)
    z = np.zeros_like(lab)
    p = (np.select([cx_, cy_], [z, e_ab[2]], -e_ab[1]),
         np.select([cx_, cy_], [-e_ab[2], z], e_ab[0]),
         np.select([cx_, cy_], [e_ab[1], -e_ab[0]], z))
    pl = np.sqrt(_dot(p, p))
    p = tuple(x / pl for x in p)
    st |= np.where(straight & hint_par, DEGENERATE_PLANE, 0)
    n = tuple(np.where(straight, np.where(hint_par, p[i], h[i]), n[i]) for i in range(3))
    nn2 = np.where(straight, np.where(hint_par, 1, hh2), nn2)
    inv = 1 / np.sqrt(nn2)
    nu = tuple(x * inv for x in n)
    dnu = _dot(nu, u2)
    m = tuple(nu[i] - dnu * u2[i] for i in range(3))
    along = _dot(m, m) <= PAR2
    sgn = np.where(dnu < 0, F(1), F(-1))
    m = tuple(np.where(along, sgn * e_ab[i], m[i]) for i in range(3))
    bad = along
    if pole is not None:
        pt = pole.T
        q = (pt[0] - a[0], pt[1] - a[1], pt[2] - a[2])
        o = _cross(q, u2)
        qq2 = _dot(q, q)
        finite &= qq2 < np.inf
        par = _dot(o, o) <= PAR2 * qq2
        bad = par
        m = tuple(np.where(par, m[i], o[i]) for i in range(3))
    st |= np.where(bad, DEGENERATE_PLANE, 0)
    dmu = _dot(m, u2)
    m = tuple(m[i] - dmu * u2[i] for i in range(3))
    inv = 1 / np.sqrt(_dot(m, m))
    m = tuple(x * inv for x in m)
    v2 = _cross(u2, m)

    dpos = d > 0
    x = np.where(dpos, (lab2 - lbc2 + d * d) / (2 * np.where(dpos, d, 1)), 0)
    x = np.clip(x, -lab, lab)
    kh = np.sqrt(np.maximum(lab2 - x * x, 0))
    f_ab = tuple((x * u2[i] + kh * v2[i]) / lab for i in range(3))
    f_bc = tuple(((d - x) * u2[i] - kh * v2[i]) / lbc for i in range(3))
    na = tuple(nu[i] - _dot(nu, e_ab) * e_ab[i] for i in range(3))
    nb = tuple(nu[i] - _dot(nu, e_bc) * e_bc[i] for i in range(3))
    qa = _frame_quat(e_ab, na, f_ab, m)
    qb = _frame_quat(e_bc, nb, f_bc, m)
    sqa = np.sqrt(sum(x * x for x in qa))
    sqb = np.sqrt(sum(x * x for x in qb))
    conj = lambda q: (-q[0], -q[1], -q[2], q[3])  # noqa: E731
    dA = _qmul(_qmul(conj(ag), qa), ag)
    dB = _qmul(_qmul(conj(bg), _qmul(conj(qa), qb)), bg)
    sa, sb = sqa * ga2, sqa * sqb * gb2

    w = np.broadcast_to(np.asarray(weight, F), lab.shape)
    w = np.minimum(np.where(w > 0, w, 0), 1)
    st |= np.where(w < 1, PARTIAL_WEIGHT, 0)
    keep = ~bones_ok | (w <= 0) | ~finite
    out = []
    for local, unit_local, delta, scale in ((al, al_n, dA, sa), (bl, bl_n, dB, sb)):
        s = np.where(delta[3] >= 0, w, -w)
        blended = (s * delta[0], s * delta[1], s * delta[2], s * delta[3] + (1 - w) * scale)
        o = _qmul(unit_local, blended)
        o2 = sum(x * x for x in o)
        ok = o2 > TINY
        inv = 1 / np.sqrt(np.where(ok, o2, 1))
        o = [np.where(ok, o[i] * inv, 0 if i < 3 else 1) for i in range(4)]
        out.append([np.where(keep, local[i], o[i]) for i in range(4)])
    st = np.where(bones_ok, st, ZERO_LENGTH_BONE | (st & NON_UNIT_QUATERNION))
    st = np.where(finite, st, NON_FINITE)
    a_lr[:] = np.stack(out[0], axis=1)
    b_lr[:] = np.stack(out[1], axis=1)
    return st.astype(np.uint8)


__all__ = ["two_bone_ik_numpy", "MISSED"]
