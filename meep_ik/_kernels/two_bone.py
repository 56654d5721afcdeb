"""Two-bone IK kernels (njit only; the public module validates input first).

One scalar core, ``solve_limb``, solves one limb from plain scalars and returns the new local
rotations of bones A and B plus a status bit set.  The single-limb kernel and the two batched
kernels (serial / parallel) all call it, so every path runs the same per-limb arithmetic and
gives the same bits.

Algorithm (exact for every reachable target):

0. Non-finite input (or squares that overflow the float type): keep the rotations, status
   ``NON_FINITE``.  Every input quaternion is scaled to unit length (zero -> identity).
1. Bone lengths ``lab``, ``lbc``; target distance ``dt`` clamped to
   ``[|lab - lbc| + eps, lab + lbc - eps]`` (optionally softened near full extension).
2. Final bend plane: normal ``n2`` perpendicular to the target direction ``u2``; from the pole
   (knee toward the pole) or, without one, the current plane normal projected perpendicular
   to ``u2`` (targets in the current plane keep the plane exactly).  A straight limb takes
   bone B's local -Z (in world space) as the knee hint.
3. Cosine rule gives the knee position in that plane: ``b' = a + x u2 + h v2``,
   ``c' = a + d u2``.
4. Each bone's world delta is the rotation taking its old frame (bone direction, plane normal)
   onto its new frame: bend and swing composed in one exact rotation, no stale axis.
5. World deltas become local ones: ``a_lr' = a_lr * (a_gr^-1 dA a_gr)`` and
   ``b_lr' = b_lr * (b_gr^-1 dA^-1 dB b_gr)`` (A's rotation moves B's parent), then a
   shortest-path normalised blend by ``weight``.

Constants are ``np.float32`` so float32 input stays float32 (a Python float literal would
promote the whole computation to float64 and halve the SIMD width); float64 input computes
in float64.  Divisions and square roots are shared where two reciprocals can come from one
division.  Only the type-preserving helpers of ``quat`` are used here (``q_mul``,
``q_conj``, ``v_cross``, ``v_dot``): the others contain float64 literals.
"""
import math

import numpy as np
from numba import prange, types
from numba.extending import overload

from ._jit import jit, jit_inline, jit_parallel
from ._llvm import flush_denormals, prefer_512_bit_vectors, restore_fp_mode, select
from . import quat as _quat
from .one_bone import pick

# ---- status bits (documented again in meep_ik.two_bone) ----
OK = 0
UNREACHABLE = 1          # target distance outside [|lab-lbc|+eps, lab+lbc-eps]: clamped
SOFTENED = 2             # soft IK pulled the effector short of the target
TARGET_AT_ROOT = 4       # t == a: no target direction, bone A's direction is used
ZERO_LENGTH_BONE = 8     # a bone has no length: rotations left exactly as they were
DEGENERATE_PLANE = 16    # bend plane undefined (hint/pole on the limb line): fallback used
NON_UNIT_QUATERNION = 32  # an input quaternion was not unit length (normalised / identity)
PARTIAL_WEIGHT = 64      # weight < 1: blended short of the solution
NON_FINITE = 128         # NaN/inf input, or squared lengths/norms overflow: rotations kept
MISSED = UNREACHABLE | SOFTENED | ZERO_LENGTH_BONE | PARTIAL_WEIGHT | NON_FINITE

# The per-limb helpers are inlined at numba-IR level into each loop (``jit_inline``): a call
# left in the loop body stops vectorisation (measured: 119 ns/limb scalar with the call).

# quat's type-preserving helpers, the same Python code compiled for inlining: LLVM's inliner
# stops inlining calls inside a function this large, and a leftover call (q_mul was one)
# keeps the loop scalar.
# (``getattr``: with NUMBA_DISABLE_JIT=1, used for coverage, they are plain functions.)
q_mul = jit_inline(getattr(_quat.q_mul, "py_func", _quat.q_mul))
q_conj = jit_inline(getattr(_quat.q_conj, "py_func", _quat.q_conj))
v_cross = jit_inline(getattr(_quat.v_cross, "py_func", _quat.v_cross))
v_dot = jit_inline(getattr(_quat.v_dot, "py_func", _quat.v_dot))

_Z = np.float32(0.0)
_H = np.float32(0.5)
_1 = np.float32(1.0)
_2 = np.float32(2.0)
_TINY = np.float32(1e-30)        # squared lengths below this are zero
_INF = np.float32(np.inf)
_PAR2 = np.float32(1e-10)        # sin^2 below this: vectors treated as parallel
_UNIT_TOL = np.float32(1e-3)     # | |q|^2 - 1 | above this flags NON_UNIT_QUATERNION
_U1, _U2, _U3, _U4 = np.uint64(1), np.uint64(2), np.uint64(3), np.uint64(4)


@jit_inline
def _perp(x, y, z):
    """A vector perpendicular to the unit vector (x, y, z), length in [0.81, 1] (not unit):
    the cross product with the world axis least aligned with it.  Float type preserved."""
    ax, ay, az = abs(x), abs(y), abs(z)
    use_x = (ax <= ay) & (ax <= az)
    use_y = (ay < ax) & (ay <= az)
    zero = x - x
    px = select(use_x, zero, select(use_y, z, -y))      # v x X, v x Y, v x Z
    py = select(use_x, -z, select(use_y, zero, x))
    pz = select(use_x, y, select(use_y, -x, zero))
    return px, py, pz


@jit_inline
def _sandwich(gx, gy, gz, gw, g2, vx, vy, vz, s):
    """conj(g) * (v, s) * g for any g with |g|^2 = g2: (|g|^2 R(g)^T v, |g|^2 s).

    The vector part uses the homogeneous rotation formula (valid for non-unit g), cheaper than
    two quaternion products.
    """
    uv = gx * vx + gy * vy + gz * vz
    cx, cy, cz = v_cross(gx, gy, gz, vx, vy, vz)
    k1 = gw * gw - (gx * gx + gy * gy + gz * gz)
    k2 = uv + uv
    k3 = gw + gw
    return (vx * k1 + gx * k2 - cx * k3, vy * k1 + gy * k2 - cy * k3,
            vz * k1 + gz * k2 - cz * k3, s * g2)


@jit_inline
def _frame_quat(e1x, e1y, e1z, e2x, e2y, e2z, f1x, f1y, f1z, f2x, f2y, f2z):
    """Unnormalised quaternion of the rotation taking frame (e1, e2, e1 x e2) onto
    (f1, f2, f1 x f2); both frames orthonormal.  Shepperd's method with the branch picked by
    selects (largest diagonal term), so it is accurate for every angle, half turns included.
    """
    e3x, e3y, e3z = v_cross(e1x, e1y, e1z, e2x, e2y, e2z)
    f3x, f3y, f3z = v_cross(f1x, f1y, f1z, f2x, f2y, f2z)
    m00 = f1x * e1x + f2x * e2x + f3x * e3x
    m01 = f1x * e1y + f2x * e2y + f3x * e3y
    m02 = f1x * e1z + f2x * e2z + f3x * e3z
    m10 = f1y * e1x + f2y * e2x + f3y * e3x
    m11 = f1y * e1y + f2y * e2y + f3y * e3y
    m12 = f1y * e1z + f2y * e2z + f3y * e3z
    m20 = f1z * e1x + f2z * e2x + f3z * e3x
    m21 = f1z * e1y + f2z * e2y + f3z * e3y
    m22 = f1z * e1z + f2z * e2z + f3z * e3z
    tw = _1 + m00 + m11 + m22
    tx = _1 + m00 - m11 - m22
    ty = _1 - m00 + m11 - m22
    tz = _1 - m00 - m11 + m22
    s21 = m21 - m12
    s02 = m02 - m20
    s10 = m10 - m01
    p01 = m01 + m10
    p02 = m02 + m20
    p12 = m12 + m21
    # candidates: w (s21, s02, s10, tw), x (tx, p01, p02, s21),
    #             y (p01, ty, p12, s02), z (p02, p12, tz, s10)
    use_w = (tw >= tx) & (tw >= ty) & (tw >= tz)
    use_x = (tx > tw) & (tx >= ty) & (tx >= tz)
    use_y = (ty > tw) & (ty > tx) & (ty >= tz)
    qx = select(use_w, s21, select(use_x, tx, select(use_y, p01, p02)))
    qy = select(use_w, s02, select(use_x, p01, select(use_y, ty, p12)))
    qz = select(use_w, s10, select(use_x, p02, select(use_y, p12, tz)))
    qw = select(use_w, tw, select(use_x, s21, select(use_y, s02, s10)))
    return qx, qy, qz, qw


@jit_inline
def solve_limb(a, b, c, t, p, has_pole, eps, soften, w, a_gr, b_gr, a_lr, b_lr):
    """Solve one limb.  Returns (a_lr x,y,z,w, b_lr x,y,z,w, status).

    a, b, c, t, p: 3-tuples (p read only when ``has_pole``); a_gr, b_gr, a_lr, b_lr: 4-tuples
    (x, y, z, w).  All floats share one type (float32 or float64); ``eps >= 0``,
    ``0 <= soften <= 1``; ``w`` is clamped to [0, 1] (NaN counts as 0).  Tuples keep every
    call under CPython's 30-argument limit, past which numba cannot inline it.
    """
    ax, ay, az = a
    bx, by, bz = b
    cx, cy, cz = c
    tx, ty, tz = t
    px, py, pz = p
    agx, agy, agz, agw = a_gr
    bgx, bgy, bgz, bgw = b_gr
    alx, aly, alz, alw = a_lr
    blx, bly, blz, blw = b_lr
    st = 0
    # ---- input quaternions: zero -> identity, flag non-unit ----
    ga2 = agx * agx + agy * agy + agz * agz + agw * agw
    gb2 = bgx * bgx + bgy * bgy + bgz * bgz + bgw * bgw
    la2 = alx * alx + aly * aly + alz * alz + alw * alw
    lb2 = blx * blx + bly * bly + blz * blz + blw * blw
    # written as "not within tolerance" so that a NaN norm is flagged too
    nonunit = not ((abs(ga2 - _1) <= _UNIT_TOL) & (abs(gb2 - _1) <= _UNIT_TOL)
                   & (abs(la2 - _1) <= _UNIT_TOL) & (abs(lb2 - _1) <= _UNIT_TOL))
    if nonunit:
        st |= NON_UNIT_QUATERNION
    # Scale every quaternion to unit length here, before any product: carrying |q|^2 through
    # the sandwiches and products overflows or underflows float32 for |q| beyond ~1e9 or
    # below ~1e-8 (NaN, or a silent identity).  A squared norm <= _TINY counts as identity;
    # a non-finite one makes the limb NON_FINITE (kept).  Pairs share one division (the
    # product of two such norms stays a normal float).
    ga_fin = ga2 < _INF                # False for NaN too
    gb_fin = gb2 < _INF
    la_fin = la2 < _INF
    lb_fin = lb2 < _INF
    finite = ga_fin & gb_fin & la_fin & lb_fin
    ga_ok = (ga2 > _TINY) & ga_fin
    gb_ok = (gb2 > _TINY) & gb_fin
    la_ok = (la2 > _TINY) & la_fin
    lb_ok = (lb2 > _TINY) & lb_fin
    sga = math.sqrt(select(ga_ok, ga2, _1))
    sgb = math.sqrt(select(gb_ok, gb2, _1))
    sla = math.sqrt(select(la_ok, la2, _1))
    slb = math.sqrt(select(lb_ok, lb2, _1))
    rg = _1 / (sga * sgb)
    rl = _1 / (sla * slb)
    iga = rg * sgb
    igb = rg * sga
    ila = rl * slb
    ilb = rl * sla
    agx = select(ga_ok, agx * iga, _Z)
    agy = select(ga_ok, agy * iga, _Z)
    agz = select(ga_ok, agz * iga, _Z)
    agw = select(ga_ok, agw * iga, _1)
    bgx = select(gb_ok, bgx * igb, _Z)
    bgy = select(gb_ok, bgy * igb, _Z)
    bgz = select(gb_ok, bgz * igb, _Z)
    bgw = select(gb_ok, bgw * igb, _1)
    # normalised copies of the local rotations (alx.. stay the input, returned when kept)
    nlx = select(la_ok, alx * ila, _Z)
    nly = select(la_ok, aly * ila, _Z)
    nlz = select(la_ok, alz * ila, _Z)
    nlw = select(la_ok, alw * ila, _1)
    mlx = select(lb_ok, blx * ilb, _Z)
    mly = select(lb_ok, bly * ilb, _Z)
    mlz = select(lb_ok, blz * ilb, _Z)
    mlw = select(lb_ok, blw * ilb, _1)
    ga2 = _1
    gb2 = _1

    # ---- bones and target ----
    abx = bx - ax
    aby = by - ay
    abz = bz - az
    bcx = cx - bx
    bcy = cy - by
    bcz = cz - bz
    atx = tx - ax
    aty = ty - ay
    atz = tz - az
    lab2 = v_dot(abx, aby, abz, abx, aby, abz)
    lbc2 = v_dot(bcx, bcy, bcz, bcx, bcy, bcz)
    dt2 = v_dot(atx, aty, atz, atx, aty, atz)
    bones_ok = (lab2 > _TINY) & (lbc2 > _TINY)
    # NaN/inf positions give NaN/inf here; so do squares too large for the float type
    finite = finite & (lab2 * lbc2 < _INF) & (dt2 < _INF)
    lab2s = select(bones_ok, lab2, _1)
    lbc2s = select(bones_ok, lbc2, _1)
    lab = math.sqrt(lab2s)
    lbc = math.sqrt(lbc2s)
    dt = math.sqrt(dt2)
    r = _1 / (lab * lbc)
    iab = r * lbc
    ibc = r * lab
    eabx = abx * iab
    eaby = aby * iab
    eabz = abz * iab
    ebcx = bcx * ibc
    ebcy = bcy * ibc
    ebcz = bcz * ibc

    # ---- reach: clamp (and optionally soften) the target distance ----
    hi = lab + lbc - eps
    lo = abs(lab - lbc) + eps
    if (dt < lo) | (dt > hi):
        st |= UNREACHABLE
    d = dt
    if soften > _Z:
        ds = soften * hi
        da = hi - ds
        soft = (dt > da) & (ds > _Z)
        ex = dt - da
        dsoft = da + ds * ex / select(soft, ds + ex, _1)
        d = select(soft, dsoft, d)
        if soft:
            st |= SOFTENED
    d = select(d < lo, lo, d)
    d = select(d > hi, hi, d)
    # eps beyond the shorter bone leaves [lo, hi] empty (d = hi above): the nearest distance
    # the bones can span instead, so the triangle below exists (it did not: frames that were
    # not orthonormal, and NaN for eps 1e20 on bones of 5e18 and 1; found by a review)
    dmin = abs(lab - lbc)
    d = select(d < dmin, dmin, d)

    # ---- target direction u2 (bone A's direction when t == a) ----
    has_dir = dt2 > _TINY
    if not has_dir:
        st |= TARGET_AT_ROOT
    dts = select(has_dir, dt, _1)
    dpos = d > _Z
    dsafe = select(dpos, d, _1)
    r2 = _1 / (dts * dsafe)
    idt = r2 * dsafe
    i2d = _H * r2 * dts
    u2x = select(has_dir, atx * idt, eabx)
    u2y = select(has_dir, aty * idt, eaby)
    u2z = select(has_dir, atz * idt, eabz)

    # ---- current bend plane normal n (knee direction = u x n) ----
    # from the unit bones: |n| = sin(bend), so its square and m's below stay far from the
    # float32 subnormals (from ab x bc, micrometre bones bent 1e-5 rad gave |m|^2 ~ 1e-44:
    # frames not orthonormal, the target missed with status OK; found by a review)
    nx, ny, nz = v_cross(eabx, eaby, eabz, ebcx, ebcy, ebcz)
    nn2 = v_dot(nx, ny, nz, nx, ny, nz)
    straight = nn2 <= _PAR2
    # straight limb: knee toward bone B's local -Z (world space): n = k x e_ab
    kx = -_2 * (bgx * bgz + bgy * bgw)
    ky = -_2 * (bgy * bgz - bgx * bgw)
    kz = -(bgw * bgw + bgz * bgz - bgx * bgx - bgy * bgy)
    hx, hy, hz = v_cross(kx, ky, kz, eabx, eaby, eabz)
    hh2 = v_dot(hx, hy, hz, hx, hy, hz)
    hint_par = hh2 <= _PAR2 * gb2 * gb2
    fx, fy, fz = _perp(eabx, eaby, eabz)
    if straight & hint_par:
        st |= DEGENERATE_PLANE
    nx = select(straight, select(hint_par, fx, hx), nx)
    ny = select(straight, select(hint_par, fy, hy), ny)
    nz = select(straight, select(hint_par, fz, hz), nz)
    nn2 = select(straight, select(hint_par, v_dot(fx, fy, fz, fx, fy, fz), hh2), nn2)

    # ---- final bend plane normal m (perpendicular to u2) ----
    # without a pole: the current normal with its u2 component removed (n not yet unit)
    dnu = v_dot(nx, ny, nz, u2x, u2y, u2z)
    mx = nx - dnu * u2x
    my = ny - dnu * u2y
    mz = nz - dnu * u2z
    mm2 = v_dot(mx, my, mz, mx, my, mz)
    along_n = mm2 <= _PAR2 * nn2
    sgn = select(dnu < _Z, _1, -_1)
    mx = select(along_n, sgn * eabx, mx)
    my = select(along_n, sgn * eaby, my)
    mz = select(along_n, sgn * eabz, mz)
    plane_bad = along_n
    if has_pole:
        qx = px - ax
        qy = py - ay
        qz = pz - az
        ox, oy, oz = v_cross(qx, qy, qz, u2x, u2y, u2z)
        oo2 = v_dot(ox, oy, oz, ox, oy, oz)
        qq2 = v_dot(qx, qy, qz, qx, qy, qz)
        finite = finite & (qq2 < _INF)
        pole_par = oo2 <= _PAR2 * qq2
        plane_bad = pole_par
        mx = select(pole_par, mx, ox)
        my = select(pole_par, my, oy)
        mz = select(pole_par, mz, oz)
    if plane_bad:
        st |= DEGENERATE_PLANE
    # exact perpendicularity to u2; then n and m to unit length with one division
    dmu = v_dot(mx, my, mz, u2x, u2y, u2z)
    mx = mx - dmu * u2x
    my = my - dmu * u2y
    mz = mz - dmu * u2z
    sn = math.sqrt(nn2)
    sm = math.sqrt(v_dot(mx, my, mz, mx, my, mz))
    r4 = _1 / (sn * sm)
    inv_n = r4 * sm
    inv_m = r4 * sn
    nux = nx * inv_n
    nuy = ny * inv_n
    nuz = nz * inv_n
    mx = mx * inv_m
    my = my * inv_m
    mz = mz * inv_m
    v2x, v2y, v2z = v_cross(u2x, u2y, u2z, mx, my, mz)

    # ---- cosine rule: knee in the final plane ----
    # x = (lab^2 - lbc^2 + d^2) / 2d along u2, the knee height^2 = lab^2 - x^2; both from the
    # products of differences lab - x = (lbc - (d - lab))(lbc + (d - lab)) / 2d and
    # lab + x = (d + lab - lbc)(d + lab + lbc) / 2d: x itself and lab^2 - x^2 cancel when one
    # bone is much the longer (x ~ +-lab; float32, 1000:1 bones: x rounded past lab, the
    # knee height was lost and the effector missed by most of the short bone)
    dl = d - lab
    lmx = ((lbc - dl) * (lbc + dl)) * i2d
    lpx = ((d + lab - lbc) * (d + lab + lbc)) * i2d
    lmx = select(lmx > _Z, lmx, _Z)      # (the clamps of x to [-lab, lab])
    lpx = select(lpx > _Z, lpx, _Z)
    xpos = (lab2s - lbc2s + d * d) > _Z
    x = select(xpos, lab - lmx, lpx - lab)
    x = select(dpos, x, _Z)
    k2 = select(dpos, lmx * lpx, lab2s)
    kh = math.sqrt(k2)
    dx = select(xpos, dl + lmx, d - x)
    dx = select(dpos, dx, _Z)
    fax = (x * u2x + kh * v2x) * iab
    fay = (x * u2y + kh * v2y) * iab
    faz = (x * u2z + kh * v2z) * iab
    fbx = (dx * u2x - kh * v2x) * ibc
    fby = (dx * u2y - kh * v2y) * ibc
    fbz = (dx * u2z - kh * v2z) * ibc

    # ---- old frames: plane normal made exactly perpendicular to each bone ----
    dna = v_dot(nux, nuy, nuz, eabx, eaby, eabz)
    nax = nux - dna * eabx
    nay = nuy - dna * eaby
    naz = nuz - dna * eabz
    dnb = v_dot(nux, nuy, nuz, ebcx, ebcy, ebcz)
    nbx = nux - dnb * ebcx
    nby = nuy - dnb * ebcy
    nbz = nuz - dnb * ebcz

    # ---- world deltas (unnormalised) ----
    qax, qay, qaz, qaw = _frame_quat(eabx, eaby, eabz, nax, nay, naz, fax, fay, faz, mx, my, mz)
    qbx, qby, qbz, qbw = _frame_quat(ebcx, ebcy, ebcz, nbx, nby, nbz, fbx, fby, fbz, mx, my, mz)
    sqa = math.sqrt(qax * qax + qay * qay + qaz * qaz + qaw * qaw)
    sqb = math.sqrt(qbx * qbx + qby * qby + qbz * qbz + qbw * qbw)

    # ---- local deltas: g^-1 X g = conj(g) X g / |g|^2 (scale kept, normalised below) ----
    dax, day, daz, daw = _sandwich(agx, agy, agz, agw, ga2, qax, qay, qaz, qaw)
    sa = sqa * ga2
    cax, cay, caz, caw = q_conj(qax, qay, qaz, qaw)
    xx, xy, xz, xw = q_mul(cax, cay, caz, caw, qbx, qby, qbz, qbw)
    dbx, dby, dbz, dbw = _sandwich(bgx, bgy, bgz, bgw, gb2, xx, xy, xz, xw)
    sb = sqa * sqb * gb2

    # ---- weight: shortest-path normalised blend from identity toward the delta ----
    w = select(w > _Z, w, _Z)            # NaN -> 0
    w = select(w < _1, w, _1)
    if w < _1:
        st |= PARTIAL_WEIGHT
    wa = select(daw >= _Z, w, -w)
    wb = select(dbw >= _Z, w, -w)
    iw = _1 - w
    dax = wa * dax
    day = wa * day
    daz = wa * daz
    daw = wa * daw + iw * sa
    dbx = wb * dbx
    dby = wb * dby
    dbz = wb * dbz
    dbw = wb * dbw + iw * sb
    oax, oay, oaz, oaw = q_mul(nlx, nly, nlz, nlw, dax, day, daz, daw)
    obx, oby, obz, obw = q_mul(mlx, mly, mlz, mlw, dbx, dby, dbz, dbw)
    oa2 = oax * oax + oay * oay + oaz * oaz + oaw * oaw
    ob2 = obx * obx + oby * oby + obz * obz + obw * obw
    oa_ok = oa2 > _TINY
    ob_ok = ob2 > _TINY
    soa = math.sqrt(select(oa_ok, oa2, _1))
    sob = math.sqrt(select(ob_ok, ob2, _1))
    r3 = _1 / (soa * sob)
    ia = r3 * sob
    ib = r3 * soa
    oax = select(oa_ok, oax * ia, _Z)
    oay = select(oa_ok, oay * ia, _Z)
    oaz = select(oa_ok, oaz * ia, _Z)
    oaw = select(oa_ok, oaw * ia, _1)
    obx = select(ob_ok, obx * ib, _Z)
    oby = select(ob_ok, oby * ib, _Z)
    obz = select(ob_ok, obz * ib, _Z)
    obw = select(ob_ok, obw * ib, _1)

    # a guard: frames whose products underflow (before the bend plane came from the unit
    # bones, bones of ~1e-10 in float32 did: the normalisations above divided by 0 and the
    # outputs were reset to identity with an OK status) count as non-finite (rotations
    # kept, NON_FINITE), like overflow
    collapsed = not ((r4 < _INF) & (r3 < _INF) & oa_ok & ob_ok)
    finite = finite & (not (collapsed & bones_ok & (w > _Z)))
    # ---- zero-length bone, zero weight or non-finite input: rotations exactly as they were ----
    keep = (lab2 <= _TINY) | (lbc2 <= _TINY) | (w <= _Z) | (not finite)
    if not bones_ok:
        st = ZERO_LENGTH_BONE | (st & NON_UNIT_QUATERNION)
    if not finite:
        st = NON_FINITE
    oax = select(keep, alx, oax)
    oay = select(keep, aly, oay)
    oaz = select(keep, alz, oaz)
    oaw = select(keep, alw, oaw)
    obx = select(keep, blx, obx)
    oby = select(keep, bly, oby)
    obz = select(keep, blz, obz)
    obw = select(keep, blw, obw)
    return oax, oay, oaz, oaw, obx, oby, obz, obw, st


@jit
def _overlap(x, y):
    """Whether two C-contiguous arrays share any byte."""
    x0 = x.ctypes.data
    y0 = y.ctypes.data
    return x0 < y0 + y.size * y.itemsize and y0 < x0 + x.size * x.itemsize


@jit
def _all_finite(x):
    s = x[0] - x[0]
    for i in range(x.shape[0]):
        s += x[i] - x[i]              # inf - inf and NaN give NaN
    return s == s


@jit
def two_joint_ik_kernel(a, b, c, t, eps, a_gr, b_gr, a_lr, b_lr, pole, has_pole, w, soften):
    """Single limb on (3,) / (4,) arrays of one float type; writes a_lr, b_lr; returns status.

    Returns -2 (aliasing outputs) or -1 (non-finite input) before writing anything, so the
    wrapper can name the argument: the checks cost nanoseconds here instead of microseconds
    of numpy calls.
    """
    for x in (a, b, c, t, a_gr, b_gr, pole):
        if _overlap(a_lr, x) or _overlap(b_lr, x):
            return -2
    if _overlap(a_lr, b_lr):
        return -2
    for x in (a, b, c, t, pole):
        if not _all_finite(x):
            return -1
    for x in (a_gr, b_gr, a_lr, b_lr):
        if not _all_finite(x):
            return -1
    o = solve_limb((a[0], a[1], a[2]), (b[0], b[1], b[2]), (c[0], c[1], c[2]),
                   (t[0], t[1], t[2]), (pole[0], pole[1], pole[2]), has_pole, eps, soften, w,
                   (a_gr[0], a_gr[1], a_gr[2], a_gr[3]), (b_gr[0], b_gr[1], b_gr[2], b_gr[3]),
                   (a_lr[0], a_lr[1], a_lr[2], a_lr[3]), (b_lr[0], b_lr[1], b_lr[2], b_lr[3]))
    a_lr[0] = o[0]
    a_lr[1] = o[1]
    a_lr[2] = o[2]
    a_lr[3] = o[3]
    b_lr[0] = o[4]
    b_lr[1] = o[5]
    b_lr[2] = o[6]
    b_lr[3] = o[7]
    return o[8]


# The two batch kernels below share their loop body line for line (kept in sync by hand,
# checked bit for bit by the tests).  It is written out in each loop rather than in a helper
# taking the arrays: an inlined helper with array arguments leaves reference-count calls in
# the loop, and any call stops vectorisation.  Flat (3N,) / (4N,) views give constant strides,
# so LLVM can prove that writing row i of a_lr / b_lr never overlaps rows other lanes read;
# unsigned indices spare numba's negative-index wraparound, which LLVM cannot vectorise.
#
# Optional arguments are types, not placeholder arrays: a scalar ``weight`` for one weight,
# ``None`` for no ``reached`` output.  LLVM's vectorised loop runs behind a runtime check
# that the N rows of every array it may touch do not overlap the rows it writes, and it
# cannot tell that a placeholder is never touched: a one-element placeholder whose address
# happened to lie less than 4N bytes before an output made the check fail, and the whole
# batch ran the scalar loop (~130 instead of ~14 ns per limb) depending on where the heap put
# the caller's arrays.


def put_reached(reached, u, value):  # pragma: no cover
    """``reached[u] = value``; nothing when ``reached`` is None."""
    raise NotImplementedError


@overload(put_reached, jit_options=dict(cache=True), inline="always")
def _put_reached_impl(reached, u, value):
    if isinstance(reached, types.Array):
        def impl(reached, u, value):
            reached[u] = value
        return impl
    if isinstance(reached, (types.NoneType, types.Omitted)):
        return lambda reached, u, value: None
    return None


@jit_inline
def _solve_row(i, a, b, c, t, pole, has_pole, eps, soften, weight, a_gr, b_gr, a_lr, b_lr,
               status, reached):
    """Limb i of flat (3N,) / (4N,) rows: the loop body of both batch kernels (inlined)."""
    u = np.uint64(i)
    j = _U3 * u
    k = _U4 * u
    w = pick(weight, u)
    o = solve_limb((a[j], a[j + _U1], a[j + _U2]), (b[j], b[j + _U1], b[j + _U2]),
                   (c[j], c[j + _U1], c[j + _U2]), (t[j], t[j + _U1], t[j + _U2]),
                   (pole[j], pole[j + _U1], pole[j + _U2]), has_pole, eps, soften, w,
                   (a_gr[k], a_gr[k + _U1], a_gr[k + _U2], a_gr[k + _U3]),
                   (b_gr[k], b_gr[k + _U1], b_gr[k + _U2], b_gr[k + _U3]),
                   (a_lr[k], a_lr[k + _U1], a_lr[k + _U2], a_lr[k + _U3]),
                   (b_lr[k], b_lr[k + _U1], b_lr[k + _U2], b_lr[k + _U3]))
    a_lr[k] = o[0]
    a_lr[k + _U1] = o[1]
    a_lr[k + _U2] = o[2]
    a_lr[k + _U3] = o[3]
    b_lr[k] = o[4]
    b_lr[k + _U1] = o[5]
    b_lr[k + _U2] = o[6]
    b_lr[k + _U3] = o[7]
    status[u] = o[8]
    put_reached(reached, u, (o[8] & MISSED) == 0)


@jit
def two_bone_batch(a, b, c, t, pole, has_pole, eps, soften, weight, a_gr, b_gr, a_lr, b_lr,
                   status, reached):
    """Serial batch over N limbs: (N, 3) / (N, 4) C-contiguous arrays, status (N,) uint8.

    ``weight``: float32 for every limb or (N,) float32; ``pole`` is read only when
    ``has_pole`` (pass one of the (N, 3) inputs otherwise: read-only, so it cannot fail the
    overlap check); ``reached``: (N,) bool or None.
    """
    prefer_512_bit_vectors()  # 16 limbs per instruction on AVX-512: 25 -> 14 ns per limb measured
    n = status.shape[0]
    a, b, c, t, pole = a.reshape(-1), b.reshape(-1), c.reshape(-1), t.reshape(-1), pole.reshape(-1)
    a_gr, b_gr, a_lr, b_lr = a_gr.reshape(-1), b_gr.reshape(-1), a_lr.reshape(-1), b_lr.reshape(-1)
    for i in range(n):
        _solve_row(i, a, b, c, t, pole, has_pole, eps, soften, weight, a_gr, b_gr, a_lr, b_lr,
                   status, reached)


@jit_parallel
def two_bone_batch_parallel(a, b, c, t, pole, has_pole, eps, soften, weight, a_gr, b_gr, a_lr,
                            b_lr, status, reached):
    """Parallel batch (prange over chunks of ``PAR_CHUNK`` limbs): the same per-limb code as
    ``two_bone_batch``, each chunk in the caller's floating-point mode (numba's worker
    threads keep their own: a caller with flush-to-zero on got other bits in parallel than
    serially, on limbs with denormal values; found by a review)."""
    prefer_512_bit_vectors()
    n = status.shape[0]
    a, b, c, t, pole = a.reshape(-1), b.reshape(-1), c.reshape(-1), t.reshape(-1), pole.reshape(-1)
    a_gr, b_gr, a_lr, b_lr = a_gr.reshape(-1), b_gr.reshape(-1), a_lr.reshape(-1), b_lr.reshape(-1)
    mode = flush_denormals()            # (reads the caller's mode; put back at once)
    restore_fp_mode(mode)
    for k in prange((n + PAR_CHUNK - 1) // PAR_CHUNK):
        own = flush_denormals()
        restore_fp_mode(mode)
        for i in range(k * PAR_CHUNK, min(n, (k + 1) * PAR_CHUNK)):
            _solve_row(i, a, b, c, t, pole, has_pole, eps, soften, weight, a_gr, b_gr, a_lr, b_lr,
                       status, reached)
        restore_fp_mode(own)


PAR_CHUNK = 256    # limbs per parallel task (~3.5 us of work: many tasks for a mid-sized batch)
