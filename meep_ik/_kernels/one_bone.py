"""njit kernels for one-bone surface alignment (1BSA) and the terrain contact step.

Alignment, per bone (all float32, branch-free so the batch loop vectorises):

* ``a`` = the bone-local ``axis`` turned into world space, ``n`` = the contact normal (neither
  needs unit length).
* ``theta = atan2(|a x n|, a . n)``: accurate at every angle from 0 to 180 degrees (no
  ``acos`` of a rounded dot product).  Rotation axis ``a x n``, or, for (near) parallel and
  opposite vectors, ``e x a`` with ``e`` the world axis least aligned with ``a`` (the rule of
  ``quat.v_any_perpendicular``).  That is the shortest arc: no twist about the normal.
* Clamp and blend: ``beta = w * min(theta, limit) / 2`` with ``w = strength * influence`` in
  [0, 1]; ``delta = (u sin beta, cos beta)`` is exactly ``slerp(identity, clamped arc, w)``,
  so ``delta * q`` is ``slerp(q, aligned, w)`` on the shortest path
  (``dot(q, delta * q) = cos beta >= 0``), renormalised.
* ``atan``, ``sin`` and ``cos`` are float32 polynomials (atan series to degree 17 after
  reduction to |z| <= tan(pi/8); Taylor sin / cos to degree 11 / 12 on [0, pi/2]); error
  < 1e-7 rad, below float32 rounding.  numba has no vector libm here: polynomials keep the
  loop SIMD.  One sqrt and one division per bone in the angle, none in the renormalisation.

A weight <= 0 (or NaN), a zero normal or axis, or any NaN / inf in the bone's rotation, axis,
normal or parent leaves the bone's quaternion bit-for-bit unchanged (finite in, finite out).
The batch kernel (``align_range``) spells the per-bone math out in its loop: LLVM neither
inlines a helper that big nor vectorises 2-D strided or possibly-negative indexing, and the
loop must not read and write the same memory (in place goes through a block buffer).
Measured: 6.0 ns per bone serial (100,000 bones), 40+ ns for any of those three mistakes.
"""
import math

import numpy as np
from numba import prange, types
from numba.extending import intrinsic, overload

from ._jit import jit, jit_inline, jit_parallel

F = np.float32
_ONE = F(1.0)
_TWO = F(2.0)
_HALF = F(0.5)
_ZERO = F(0.0)
_TINY = F(1e-30)
_BIG = F(1e30)
_TAN_PI8 = F(0.41421356237309503)
_PI4 = F(math.pi / 4)
_PI2 = F(math.pi / 2)
_PI = F(math.pi)
# unsigned indices: numba adds no negative-index wraparound for them, which keeps the
# addresses affine for LLVM (a signed ``b + i`` index leaves the loop scalar: "cannot
# identify array bounds")
U = np.uint64
_U1 = U(1)
_U2 = U(2)
_U3 = U(3)
_U4 = U(4)
# minimax polynomials (fitted in float64, rounded to float32; errors measured in float32
# by tests/test_one_bone.py::test_polynomials_match_the_exact_functions)
# atan(z) = z + z^3 P(z^2) on |z| <= tan(pi/8)
_AT0 = F(-0.3333333186439138)
_AT1 = F(0.19999559530746697)
_AT2 = F(-0.14264507754728056)
_AT3 = F(0.10748863399054369)
_AT4 = F(-0.06466848705108043)
# sin(g) = g + g^3 P(g^2), cos(g) = 1 + g^2 Q(g^2) on [0, pi/2]
_SN0 = F(-0.16666665969680725)
_SN1 = F(0.008333242549544121)
_SN2 = F(-0.0001982278399212101)
_SN3 = F(2.6348762965247568e-06)
_CS0 = F(-0.49999999965127306)
_CS1 = F(0.041666659442043605)
_CS2 = F(-0.0013888653024166984)
_CS3 = F(2.4774661101253063e-05)
_CS4 = F(-2.6299076711305347e-07)


# --------------------------------------------------------------------- argument picking
def pick(x, i):  # pragma: no cover - replaced by the overload in njit code
    """``x`` for a scalar (one value for every item), ``x[i]`` for a per-item array."""
    raise NotImplementedError


@overload(pick, jit_options=dict(cache=True))
def _pick_impl(x, i):
    if isinstance(x, types.Array):
        return lambda x, i: F(x[i])
    if isinstance(x, (types.Float, types.Integer)):
        return lambda x, i: F(x)
    return None


def pick3(a, af, j):  # pragma: no cover
    """The row of an (n, 3) array ``a`` that starts at flat index ``j`` (uint64, = 3 * row)
    of its flat view ``af``, or the single row of a (3,) array."""
    raise NotImplementedError


@overload(pick3, jit_options=dict(cache=True))
def _pick3_impl(a, af, j):
    if isinstance(a, types.Array) and a.ndim == 1:
        return lambda a, af, j: (af[0], af[1], af[2])
    if isinstance(a, types.Array) and a.ndim == 2:
        return lambda a, af, j: (af[j], af[j + _U1], af[j + _U2])
    return None


# --------------------------------------------------------------------- float32 math
@intrinsic
def fma(typingctx, a, b, c):
    """``a * b + c`` rounded once (``llvm.fma``: a single ``vfmadd`` on an FMA CPU, a libm
    call elsewhere).  Exact by definition, so the scalar and SIMD code give the same bits,
    unlike ``fastmath`` contraction, which LLVM may apply to one and not the other."""
    if isinstance(a, types.Float) and a == b and b == c:
        def codegen(context, builder, sig, args):
            return builder.fma(*args)
        return a(a, b, c), codegen
    return None


@jit_inline
def _dot3(ax, ay, az, bx, by, bz):
    return fma(ax, bx, fma(ay, by, az * bz))


@jit_inline
def _cross(ax, ay, az, bx, by, bz):
    return (fma(ay, bz, -(az * by)), fma(az, bx, -(ax * bz)), fma(ax, by, -(ay * bx)))


@jit_inline
def _qmul(ax, ay, az, aw, bx, by, bz, bw):
    return (fma(aw, bx, fma(ax, bw, fma(ay, bz, -(az * by)))),
            fma(aw, by, fma(-ax, bz, fma(ay, bw, az * bx))),
            fma(aw, bz, fma(ax, by, fma(-ay, bx, az * bw))),
            fma(aw, bw, fma(-ax, bx, fma(-ay, by, -(az * bz)))))


@jit_inline
def _rotate(qx, qy, qz, qw, vx, vy, vz):
    """q v q* for a unit q: v + 2 (w t + q_v x t), t = q_v x v."""
    tx, ty, tz = _cross(qx, qy, qz, vx, vy, vz)
    ux, uy, uz = _cross(qx, qy, qz, tx, ty, tz)
    return (fma(_TWO, fma(qw, tx, ux), vx), fma(_TWO, fma(qw, ty, uy), vy),
            fma(_TWO, fma(qw, tz, uz), vz))


@jit_inline
def _clamp_w(w):
    return min(w if w > _ZERO else _ZERO, _ONE)       # NaN -> 0


@jit_inline
def _half_limit(lim):
    return _HALF * min(lim if lim > _ZERO else _ZERO, _PI)


@jit_inline
def _arc_axis(ax, ay, az, nx, ny, nz, w):
    """Step 1 of the shortest arc turning a toward n (neither needs unit length).

    Returns ``(cx, cy, cz, xs, ym, wa)``: the rotation axis (not unit), ``xs = (a . n) |a|^2``
    (on the axis' scale), ``ym`` = 0 for (near) parallel or opposite vectors, else 1, and the
    weight ``wa`` (0 for an inactive bone: w == 0, a zero vector, or NaN / inf anywhere).
    """
    la = _dot3(ax, ay, az, ax, ay, az)
    ln = _dot3(nx, ny, nz, nx, ny, nz)
    cx, cy, cz = _cross(ax, ay, az, nx, ny, nz)
    cc = _dot3(cx, cy, cz, cx, cy, cz)
    d = _dot3(ax, ay, az, nx, ny, nz)
    active = ((w > _ZERO) & (la > F(1e-12)) & (ln > F(1e-12))
              & (la < _BIG) & (ln < _BIG))      # NaN / inf anywhere: inactive
    # make the axis exactly perpendicular to a: near 180 degrees a x n is tiny and its
    # rounding tilts it toward a, and a half turn about a tilted axis misses by twice the
    # tilt (measured 0.1 rad at 180 - 1e-5 degrees without this).  Axis * |a|^2.
    ca = _dot3(cx, cy, cz, ax, ay, az)
    cx = fma(cx, la, -(ca * ax))
    cy = fma(cy, la, -(ca * ay))
    cz = fma(cz, la, -(ca * az))
    # (near) parallel or opposite: axis e x a, e the world axis least aligned with a (the
    # rule of quat.v_any_perpendicular); exactly perpendicular to a already
    bx = abs(ax)
    by = abs(ay)
    bz = abs(az)
    use_x = (bx <= by) & (bx <= bz)
    use_y = by <= bz              # only consulted when not use_x
    px = _ZERO if use_x else (az if use_y else -ay)
    py = -az if use_x else (_ZERO if use_y else ax)
    pz = ay if use_x else (-ax if use_y else _ZERO)
    degenerate = cc <= F(1e-14) * la * ln
    cx = px if degenerate else cx
    cy = py if degenerate else cy
    cz = pz if degenerate else cz
    ym = _ZERO if degenerate else _ONE
    wa = w if active else _ZERO
    return cx, cy, cz, d * la, ym, wa


@jit_inline
def _arc_angle(cx, cy, cz, xs, ym):
    """Step 2: ``(ux, uy, uz, z, b2, s2)``, the unit axis and the half angle as
    ``theta / 2 = b2 + s2 * atan(z)`` with ``|z| <= tan(pi/8)``.

    ``theta = atan2(|a x n|, a . n)`` is reduced as ``atan(y / x)``, swapped into
    ``pi/2 - atan(x / y)`` when ``y > x``, then ``atan(r) = pi/4 + atan((r - 1) / (r + 1))``
    for ``r > tan(pi/8)``: one sqrt and one division in all.
    """
    L = math.sqrt(_dot3(cx, cy, cz, cx, cy, cz))  # |a x n| * |a|^2 (or the fallback's length)
    y = L * ym
    x = abs(xs)                                   # |a . n| * |a|^2: same scale as y
    swap = y > x
    ymin = x if swap else y
    xmax = y if swap else x
    big = ymin > _TAN_PI8 * xmax
    num = (ymin - xmax) if big else ymin
    den = (ymin + xmax) if big else xmax
    inv = _ONE / max(den * L, _TINY)              # the one division
    z = num * L * inv                             # atan argument, |z| <= tan(pi/8)
    inv_l = den * inv                             # 1 / |axis|
    # theta = B + S atan(z): at = (pi/4 if big) + atan(z); phi = pi/2 - at if swap else at;
    # theta = pi - phi if a . n < 0 else phi.  Halved here (exact).
    at0 = _PI4 if big else _ZERO
    b1 = (_PI2 - at0) if swap else at0
    s1 = -_HALF if swap else _HALF
    neg = xs < _ZERO
    b2 = _HALF * ((_PI - b1) if neg else b1)
    s2 = -s1 if neg else s1
    return cx * inv_l, cy * inv_l, cz * inv_l, z, b2, s2


@jit_inline
def _atan_small(z):
    """atan(z) for |z| <= tan(pi/8): z + z^3 P(z^2), P minimax of degree 4 (error < 2e-9
    in float64; below float32 rounding)."""
    z2 = z * z
    p = fma(_AT4, z2, _AT3)
    p = fma(p, z2, _AT2)
    p = fma(p, z2, _AT1)
    p = fma(p, z2, _AT0)
    return fma(z * z2, p, z)


@jit_inline
def _sincos(g):
    """(sin g, cos g) for g in [0, pi/2]: minimax polynomials (sin: g + g^3 P3(g^2), error
    < 3e-8; cos: 1 + g^2 P4(g^2), error < 1e-9; float32 rounding ~6e-8)."""
    g2 = g * g
    s = fma(_SN3, g2, _SN2)
    s = fma(s, g2, _SN1)
    s = fma(s, g2, _SN0)
    c = fma(_CS4, g2, _CS3)
    c = fma(c, g2, _CS2)
    c = fma(c, g2, _CS1)
    c = fma(c, g2, _CS0)
    return fma(g * g2, s, g), fma(g2, c, _ONE)


@jit_inline
def _arc_rotation(ux, uy, uz, z, b2, s2, wa, hl):
    """Stage 2: the delta ``(u sin g, cos g)``, ``g = wa * min(theta / 2, hl)``: the clamped
    arc (``hl`` = limit / 2) slerped from identity by ``wa``."""
    h = fma(s2, _atan_small(z), b2)               # theta / 2 in [0, pi/2]
    g = wa * min(h, hl)
    s, c = _sincos(g)
    return ux * s, uy * s, uz * s, c


def rows(x, a, b):  # pragma: no cover
    """``x[a:b]`` for an array, ``x`` itself for a scalar or None."""
    raise NotImplementedError


@overload(rows, jit_options=dict(cache=True))
def _rows_impl(x, a, b):
    if isinstance(x, types.Array):
        return lambda x, a, b: x[a:b]
    if isinstance(x, (types.NoneType, types.Omitted, types.Float, types.Integer)):
        return lambda x, a, b: x
    return None


def rows3(x, a, b):  # pragma: no cover
    """Rows ``a:b`` of an (n, 3) array; a (3,) array (one row shared by all) unchanged."""
    raise NotImplementedError


@overload(rows3, jit_options=dict(cache=True))
def _rows3_impl(x, a, b):
    if isinstance(x, types.Array) and x.ndim == 2:
        return lambda x, a, b: x[a:b]
    if isinstance(x, types.Array) and x.ndim == 1:
        return lambda x, a, b: x
    return None


@jit
def shortest_arc_delta(ax, ay, az, nx, ny, nz, weight, limit):
    """World-space delta rotation (x, y, z, w) turning ``a`` toward ``n`` (scalar form).

    The shortest arc clamped to ``limit`` radians, then scaled by ``weight`` (slerp from
    identity); identity for weight 0.  For other kernels (2BIK) and tests.  The same inline
    helpers as the batch loops, so the same bits.
    """
    w = _clamp_w(F(weight))
    cx, cy, cz, xs, ym, wa = _arc_axis(F(ax), F(ay), F(az), F(nx), F(ny), F(nz), w)
    ux, uy, uz, z, b2, s2 = _arc_angle(cx, cy, cz, xs, ym)
    return _arc_rotation(ux, uy, uz, z, b2, s2, wa, _half_limit(F(limit)))


BLOCK = 128
# rows of the stage buffer (structure of arrays, BLOCK floats each)
NBUF = 11
_QX, _QY, _QZ, _QW, _UX, _UY, _UZ, _Z, _B2, _S2, _WA = (U(r * BLOCK) for r in range(NBUF))


@jit
def align_range(rot, axes, normals, weight, limit, out, buf):
    """1BSA for a range of bones, world rotations: ``out[i]`` = ``rot[i]`` turned so that its
    axis meets ``normals[i]``.

    ``axes`` (3,) (shared) or (m, 3) bone-local unit axes; ``weight`` (strength x influence)
    and ``limit`` (radians): scalars or (m,) arrays; ``out`` (m, 4) may be ``rot`` itself;
    ``buf``: float32 scratch of ``NBUF * BLOCK``.

    Two loops per block of ``BLOCK`` bones, joined by ``buf`` (struct of arrays, in L1):
    geometry (rotate the axis, cross product, the one sqrt and division) then the
    polynomials and the product.  One loop with all of it is one long dependency chain per
    bone, longer than the CPU's reorder window can overlap (latency-bound: measured ~7 ns
    per bone); two shorter loop bodies let consecutive bones overlap.  Stage 2 reads the
    rotation from ``buf``, so in place (``out`` is ``rot``) needs no copy, and no loop reads
    and writes the same array (which would keep LLVM's runtime alias check from running
    it SIMD).  Arrays are walked flat, indexed from 0 (so LLVM knows no index is
    negative), and every helper is inlined: so written, both loops run SIMD.
    """
    rf = rot.reshape(rot.size)
    nf = normals.reshape(normals.size)
    af = axes.reshape(axes.size)
    of = out.reshape(out.size)
    n = rot.shape[0]
    for b in range(0, n, BLOCK):
        m = U(min(BLOCK, n - b))
        ub = U(b)
        u4 = _U4 * ub
        u3 = _U3 * ub
        for i in range(m):
            k = ub + i
            j = u4 + _U4 * i
            qx = rf[j]
            qy = rf[j + _U1]
            qz = rf[j + _U2]
            qw = rf[j + _U3]
            j3 = u3 + _U3 * i
            vx, vy, vz = pick3(axes, af, j3)
            ax, ay, az = _rotate(qx, qy, qz, qw, vx, vy, vz)     # the axis in world space
            w = _clamp_w(pick(weight, k))
            cx, cy, cz, xs, ym, wa = _arc_axis(ax, ay, az, nf[j3], nf[j3 + _U1],
                                               nf[j3 + _U2], w)
            buf[_QX + i] = qx
            buf[_QY + i] = qy
            buf[_QZ + i] = qz
            buf[_QW + i] = qw
            buf[_UX + i] = cx
            buf[_UY + i] = cy
            buf[_UZ + i] = cz
            buf[_Z + i] = xs
            buf[_B2 + i] = ym
            buf[_WA + i] = wa
        for i in range(m):
            ux, uy, uz, z, b2, s2 = _arc_angle(buf[_UX + i], buf[_UY + i], buf[_UZ + i],
                                               buf[_Z + i], buf[_B2 + i])
            buf[_UX + i] = ux
            buf[_UY + i] = uy
            buf[_UZ + i] = uz
            buf[_Z + i] = z
            buf[_B2 + i] = b2
            buf[_S2 + i] = s2
        for i in range(m):
            k = ub + i
            qx = buf[_QX + i]
            qy = buf[_QY + i]
            qz = buf[_QZ + i]
            qw = buf[_QW + i]
            wa = buf[_WA + i]
            dx, dy, dz, dw = _arc_rotation(buf[_UX + i], buf[_UY + i],
                                           buf[_UZ + i], buf[_Z + i],
                                           buf[_B2 + i], buf[_S2 + i], wa,
                                           _half_limit(pick(limit, k)))
            ox, oy, oz, ow = _qmul(dx, dy, dz, dw, qx, qy, qz, qw)
            # renormalise to first order, il = 1 / sqrt(l2) ~ (3 - l2) / 2: removes the
            # float32 drift of a unit input (|l2 - 1| ~ 1e-7 -> error ~ 1e-14) without a
            # sqrt / division
            il = _HALF * (F(3.0) - fma(ox, ox, fma(oy, oy, fma(oz, oz, ow * ow))))
            active = wa > _ZERO
            ox = ox * il if active else qx
            oy = oy * il if active else qy
            oz = oz * il if active else qz
            ow = ow * il if active else qw
            j = u4 + _U4 * i
            of[j] = ox
            of[j + _U1] = oy
            of[j + _U2] = oz
            of[j + _U3] = ow


@jit
def _to_world(rot, parents, tw):
    """tw[i] = parents[i] * rot[i] (a block)."""
    rf = rot.reshape(rot.size)
    pf = parents.reshape(parents.size)
    wf = tw.reshape(tw.size)
    for i in range(rot.shape[0]):
        j = 4 * i
        x, y, z, w = _qmul(pf[j], pf[j + 1], pf[j + 2], pf[j + 3], rf[j], rf[j + 1], rf[j + 2], rf[j + 3])
        wf[j] = x
        wf[j + 1] = y
        wf[j + 2] = z
        wf[j + 3] = w


@jit
def _to_local(rot, parents, tw, to, res):
    """res[i] = conj(parents[i]) * to[i], renormalised; ``rot[i]`` itself, bit for bit, where
    the alignment left the world rotation unchanged (to[i] == tw[i])."""
    rf = rot.reshape(rot.size)
    pf = parents.reshape(parents.size)
    wf = tw.reshape(tw.size)
    of = to.reshape(to.size)
    sf = res.reshape(res.size)
    for i in range(rot.shape[0]):
        j = 4 * i
        x, y, z, w = _qmul(-pf[j], -pf[j + 1], -pf[j + 2], pf[j + 3], of[j], of[j + 1], of[j + 2], of[j + 3])
        l2 = fma(x, x, fma(y, y, fma(z, z, w * w)))
        il = _HALF * (F(3.0) - l2)
        same = ((of[j] == wf[j]) & (of[j + 1] == wf[j + 1]) & (of[j + 2] == wf[j + 2])
                & (of[j + 3] == wf[j + 3])) | ~(l2 < _BIG)     # unchanged, or NaN / inf
        sf[j] = rf[j] if same else x * il
        sf[j + 1] = rf[j + 1] if same else y * il
        sf[j + 2] = rf[j + 2] if same else z * il
        sf[j + 3] = rf[j + 3] if same else w * il


@jit
def _copy_rows(src, dst):
    sf = src.reshape(src.size)
    df = dst.reshape(dst.size)
    for j in range(sf.shape[0]):
        df[j] = sf[j]


@jit
def align_blocks(rot, parents, axes, normals, weight, limit, out, start, stop, inplace):
    """1BSA for bones [start, stop).

    ``rot`` (n, 4): world rotations, or local ones under ``parents`` (n, 4) world rotations
    (None: no parents).  Without parents one ``align_range`` call does the whole range (in
    place included: see there).  With parents, blocks of ``BLOCK`` go world = P * L ->
    align -> conj(P) * new through block buffers, so that no SIMD loop reads and writes the
    same memory (measured 6 -> 40 ns per bone otherwise).
    """
    buf = np.empty(NBUF * BLOCK, np.float32)
    if parents is None:
        align_range(rot[start:stop], rows3(axes, start, stop), normals[start:stop],
                    rows(weight, start, stop), rows(limit, start, stop), out[start:stop], buf)
        return
    tw = np.empty((BLOCK, 4), np.float32)
    to = np.empty((BLOCK, 4), np.float32)
    tr = np.empty((BLOCK, 4), np.float32)
    for b in range(start, stop, BLOCK):
        e = min(stop, b + BLOCK)
        m = e - b
        _to_world(rot[b:e], parents[b:e], tw[:m])
        align_range(tw[:m], rows3(axes, b, e), normals[b:e], rows(weight, b, e),
                    rows(limit, b, e), to[:m], buf)
        _to_local(rot[b:e], parents[b:e], tw[:m], to[:m], tr[:m])
        _copy_rows(tr[:m], out[b:e])


@jit
def align_serial(rot, parents, axes, normals, weight, limit, out, inplace):
    """1BSA over the whole batch on one thread (see ``align_blocks``)."""
    align_blocks(rot, parents, axes, normals, weight, limit, out, 0, rot.shape[0], inplace)


CHUNK = 2048


@jit_parallel
def align_parallel(rot, parents, axes, normals, weight, limit, out, inplace):
    """1BSA over the batch in chunks of ``CHUNK`` bones across threads.

    Every bone goes through the same ``align_range`` code as in ``align_serial``, with no
    shared scratch (each chunk has its own buffers) and no reduction: identical bits.
    """
    n = rot.shape[0]
    nchunks = (n + CHUNK - 1) // CHUNK
    for c in prange(nchunks):
        s0 = c * CHUNK
        align_blocks(rot, parents, axes, normals, weight, limit, out, s0, min(n, s0 + CHUNK),
                     inplace)

# --------------------------------------------------------------------- contact step
@jit
def contact_ray1(parent_pos, bone_pos, reach, origins, dirs, maxd):
    """Ray 1 per item: from the parent toward the bone, reaching ``reach[i]`` past the bone.

    A zero parent->bone vector falls back to straight down (-y).
    """
    n = parent_pos.shape[0]
    for i in range(n):
        ax = np.float64(parent_pos[i, 0])
        ay = np.float64(parent_pos[i, 1])
        az = np.float64(parent_pos[i, 2])
        dx = np.float64(bone_pos[i, 0]) - ax
        dy = np.float64(bone_pos[i, 1]) - ay
        dz = np.float64(bone_pos[i, 2]) - az
        l2 = dx * dx + dy * dy + dz * dz
        if l2 > 1e-24:
            ln = math.sqrt(l2)
            dx, dy, dz = dx / ln, dy / ln, dz / ln
        else:
            ln = 0.0
            dx, dy, dz = 0.0, -1.0, 0.0
        origins[i, 0] = ax
        origins[i, 1] = ay
        origins[i, 2] = az
        dirs[i, 0] = dx
        dirs[i, 1] = dy
        dirs[i, 2] = dz
        maxd[i] = ln + np.float64(reach[i])


@jit
def contact_ray2(bone_pos, limb, reach, hit1, point1, normal1, origins, dirs, maxd):
    """Ray 2 per item: from above the bone back down along the ray-1 normal.

    Starts ``depth + limb`` above the bone along the normal, where ``depth`` (>= 0) is how far
    the bone lies below the ray-1 contact plane, so a bone up to a full limb length (and more)
    below the ground is still found from above; reaches ``reach`` past the bone.
    Items without a ray-1 hit get a zero direction (a documented miss).
    """
    n = bone_pos.shape[0]
    for i in range(n):
        cx = np.float64(bone_pos[i, 0])
        cy = np.float64(bone_pos[i, 1])
        cz = np.float64(bone_pos[i, 2])
        if hit1[i]:
            nx = np.float64(normal1[i, 0])
            ny = np.float64(normal1[i, 1])
            nz = np.float64(normal1[i, 2])
            depth = ((np.float64(point1[i, 0]) - cx) * nx + (np.float64(point1[i, 1]) - cy) * ny
                     + (np.float64(point1[i, 2]) - cz) * nz)
            up = max(depth, 0.0) + np.float64(limb[i])
            origins[i, 0] = cx + up * nx
            origins[i, 1] = cy + up * ny
            origins[i, 2] = cz + up * nz
            dirs[i, 0] = -nx
            dirs[i, 1] = -ny
            dirs[i, 2] = -nz
            maxd[i] = up + np.float64(reach[i])
        else:
            origins[i, 0] = cx
            origins[i, 1] = cy
            origins[i, 2] = cz
            dirs[i, 0] = 0.0
            dirs[i, 1] = 0.0
            dirs[i, 2] = 0.0
            maxd[i] = 0.0


@jit
def contact_finish(bone_pos, limb, offset, dmin, dmax, hit1, point1, normal1,
                   hit2, point2, normal2, points, normals, hit, influence):
    """Contact point (surface + offset along the normal), normal, hit and influence per item.

    ``hover = dot(bone - surface, normal) - offset`` normalised by the limb length; influence is
    1 at or below ``dmin`` (penetration included), 0 at or above ``dmax``, linear in between.
    Ray 2 refines ray 1; when ray 2 misses, ray 1's contact is kept.  No ray-1 hit: hit False,
    influence 0, point = the bone, normal = +y (a solver given influence 0 leaves the bone).
    """
    n = bone_pos.shape[0]
    for i in range(n):
        cx = np.float64(bone_pos[i, 0])
        cy = np.float64(bone_pos[i, 1])
        cz = np.float64(bone_pos[i, 2])
        if not hit1[i]:
            hit[i] = False
            influence[i] = 0.0
            points[i, 0] = cx
            points[i, 1] = cy
            points[i, 2] = cz
            normals[i, 0] = 0.0
            normals[i, 1] = 1.0
            normals[i, 2] = 0.0
            continue
        if hit2[i]:
            sx = np.float64(point2[i, 0])
            sy = np.float64(point2[i, 1])
            sz = np.float64(point2[i, 2])
            nx = np.float64(normal2[i, 0])
            ny = np.float64(normal2[i, 1])
            nz = np.float64(normal2[i, 2])
        else:
            sx = np.float64(point1[i, 0])
            sy = np.float64(point1[i, 1])
            sz = np.float64(point1[i, 2])
            nx = np.float64(normal1[i, 0])
            ny = np.float64(normal1[i, 1])
            nz = np.float64(normal1[i, 2])
        off = np.float64(offset[i])
        hover = (cx - sx) * nx + (cy - sy) * ny + (cz - sz) * nz - off
        L = np.float64(limb[i])
        x = hover / L if L > 0.0 else (0.0 if hover <= 0.0 else np.inf)
        lo = np.float64(dmin[i])
        hi = np.float64(dmax[i])
        if hover <= 0.0 or x <= lo:      # penetrating (below surface + offset): full
            f = 1.0
        elif x >= hi:
            f = 0.0
        else:
            f = (hi - x) / (hi - lo)
        hit[i] = True
        influence[i] = f
        points[i, 0] = sx + off * nx
        points[i, 1] = sy + off * ny
        points[i, 2] = sz + off * nz
        normals[i, 0] = nx
        normals[i, 1] = ny
        normals[i, 2] = nz
