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
from numba.extending import overload

from ._jit import jit, jit_parallel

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
# atan series coefficients 1, -1/3, 1/5, ... (|z| <= tan(pi/8): error < 3e-9)
_A17 = F(1 / 17)
_A15 = F(1 / 15)
_A13 = F(1 / 13)
_A11 = F(1 / 11)
_A9 = F(1 / 9)
_A7 = F(1 / 7)
_A5 = F(1 / 5)
_A3 = F(1 / 3)
# Taylor sin / cos on [0, pi/2]
_S11 = F(1 / 39916800)
_S9 = F(1 / 362880)
_S7 = F(1 / 5040)
_S5 = F(1 / 120)
_S3 = F(1 / 6)
_C12 = F(1 / 479001600)
_C10 = F(1 / 3628800)
_C8 = F(1 / 40320)
_C6 = F(1 / 720)
_C4 = F(1 / 24)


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


def pick3(a, af, i):  # pragma: no cover
    """Row ``i`` of an (n, 3) array ``a`` (read from its flat view ``af``), or the single
    row of a (3,) array."""
    raise NotImplementedError


@overload(pick3, jit_options=dict(cache=True))
def _pick3_impl(a, af, i):
    if isinstance(a, types.Array) and a.ndim == 1:
        return lambda a, af, i: (af[0], af[1], af[2])
    if isinstance(a, types.Array) and a.ndim == 2:
        return lambda a, af, i: (af[3 * i], af[3 * i + 1], af[3 * i + 2])
    return None


# --------------------------------------------------------------------- float32 math
@jit
def _sincos(b):
    """(sin b, cos b) for b in [0, pi/2], float32 Taylor polynomials."""
    b2 = b * b
    s = -_S11
    s = s * b2 + _S9
    s = s * b2 - _S7
    s = s * b2 + _S5
    s = s * b2 - _S3
    s = s * b2 + _ONE
    c = _C12
    c = c * b2 - _C10
    c = c * b2 + _C8
    c = c * b2 - _C6
    c = c * b2 + _C4
    c = c * b2 - _HALF
    c = c * b2 + _ONE
    return s * b, c


@jit
def _qmul(ax, ay, az, aw, bx, by, bz, bw):
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


@jit
def _rotate(qx, qy, qz, qw, vx, vy, vz):
    tx = _TWO * (qy * vz - qz * vy)
    ty = _TWO * (qz * vx - qx * vz)
    tz = _TWO * (qx * vy - qy * vx)
    return (vx + qw * tx + (qy * tz - qz * ty),
            vy + qw * ty + (qz * tx - qx * tz),
            vz + qw * tz + (qx * ty - qy * tx))


@jit
def _delta(ax, ay, az, nx, ny, nz, w, lim):
    """Shortest-arc delta turning a toward n, clamped to ``lim``, scaled by ``w`` in [0, 1].

    a and n need not be unit.  theta = atan2(|a x n|, a . n) by a range-reduced float32
    polynomial, with one sqrt and one division in all (they dominate the batch cost).
    Returns (dx, dy, dz, dw, active); inactive (w == 0 or a zero vector) gives identity.
    """
    la = ax * ax + ay * ay + az * az
    ln = nx * nx + ny * ny + nz * nz
    cx = ay * nz - az * ny
    cy = az * nx - ax * nz
    cz = ax * ny - ay * nx
    cc = cx * cx + cy * cy + cz * cz
    d = ax * nx + ay * ny + az * nz
    active = ((w > _ZERO) & (la > F(1e-12)) & (ln > F(1e-12))
              & (la < _BIG) & (ln < _BIG))      # NaN / inf anywhere: inactive
    # (near) parallel or opposite: axis e x a, e the world axis least aligned with a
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
    # make the axis exactly perpendicular to a: near 180 degrees a x n is tiny and its
    # rounding tilts it toward a, and a half turn about a tilted axis misses by twice the
    # tilt (measured 0.1 rad at 180 - 1e-5 degrees without this)
    ca = cx * ax + cy * ay + cz * az
    cx = cx * la - ca * ax
    cy = cy * la - ca * ay
    cz = cz * la - ca * az
    cc = cx * cx + cy * cy + cz * cz
    L = math.sqrt(cc)                         # |a x n| * |a|^2 (or the fallback's length)
    y = _ZERO if degenerate else L
    x = abs(d) * la                           # |a . n| * |a|^2: same scale as y
    swap = y > x
    ymin = x if swap else y
    xmax = y if swap else x
    big = ymin > _TAN_PI8 * xmax
    num = (ymin - xmax) if big else ymin
    den = (ymin + xmax) if big else xmax
    inv = _ONE / max(den * L, _TINY)          # the one division
    z = num * L * inv                         # atan argument, |z| <= tan(pi/8)
    inv_l = den * inv                         # 1 / |axis|
    z2 = z * z
    p = _A17
    p = p * z2 - _A15
    p = p * z2 + _A13
    p = p * z2 - _A11
    p = p * z2 + _A9
    p = p * z2 - _A7
    p = p * z2 + _A5
    p = p * z2 - _A3
    p = p * z2 + _ONE
    at = (_PI4 if big else _ZERO) + z * p     # atan(ymin / xmax) in [0, pi/4]
    phi = (_PI2 - at) if swap else at         # atan(y / x) in [0, pi/2]
    theta = (_PI - phi) if d < _ZERO else phi
    wa = w if active else _ZERO
    s, c = _sincos(wa * min(_HALF * theta, _HALF * lim))
    s = s * inv_l
    return cx * s, cy * s, cz * s, c, active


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
    identity); identity for weight 0.  For other kernels (2BIK) and tests.
    """
    w = min(max(weight, _ZERO), _ONE)
    lim = min(max(limit, _ZERO), _PI)
    dx, dy, dz, dw, active = _delta(F(ax), F(ay), F(az), F(nx), F(ny), F(nz), F(w), F(lim))
    return dx, dy, dz, dw


@jit
def align_range(rot, axes, normals, weight, limit, out):
    """1BSA for a block of bones, world rotations: ``out[i]`` = ``rot[i]`` turned so that its
    axis meets ``normals[i]``.

    ``axes`` (3,) (shared) or (m, 3) bone-local unit axes; ``weight`` (strength x influence)
    and ``limit`` (radians): scalars or (m,) arrays; ``out`` (m, 4) must not overlap ``rot``.
    The drivers below pass row slices (indexed from 0, so LLVM knows no index is negative).
    Arrays are walked flat and the per-bone math (``_delta``) is spelled out in the loop,
    because LLVM neither vectorises 2-D strided indexing nor inlines a helper this big, nor
    vectorises a loop whose output may overlap its input: so written, the loop runs SIMD.
    """
    rf = rot.reshape(rot.size)
    nf = normals.reshape(normals.size)
    af = axes.reshape(axes.size)
    of = out.reshape(out.size)
    for i in range(rot.shape[0]):
        qx = rf[4 * i]
        qy = rf[4 * i + 1]
        qz = rf[4 * i + 2]
        qw = rf[4 * i + 3]
        nx = nf[3 * i]
        ny = nf[3 * i + 1]
        nz = nf[3 * i + 2]
        vx, vy, vz = pick3(axes, af, i)
        ax, ay, az = _rotate(qx, qy, qz, qw, vx, vy, vz)      # the axis in world space
        w = pick(weight, i)
        w = min(w if w > _ZERO else _ZERO, _ONE)       # NaN -> 0
        lim = pick(limit, i)
        lim = min(lim if lim > _ZERO else _ZERO, _PI)
        # ---- _delta(ax, ay, az, nx, ny, nz, w, lim), inlined
        la = ax * ax + ay * ay + az * az
        ln = nx * nx + ny * ny + nz * nz
        cx = ay * nz - az * ny
        cy = az * nx - ax * nz
        cz = ax * ny - ay * nx
        cc = cx * cx + cy * cy + cz * cz
        d = ax * nx + ay * ny + az * nz
        active = ((w > _ZERO) & (la > F(1e-12)) & (ln > F(1e-12))
                  & (la < _BIG) & (ln < _BIG))      # NaN / inf anywhere: inactive
        # (near) parallel or opposite: axis e x a, e the world axis least aligned with a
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
        # make the axis exactly perpendicular to a: near 180 degrees a x n is tiny and its
        # rounding tilts it toward a, and a half turn about a tilted axis misses by twice the
        # tilt (measured 0.1 rad at 180 - 1e-5 degrees without this)
        ca = cx * ax + cy * ay + cz * az
        cx = cx * la - ca * ax
        cy = cy * la - ca * ay
        cz = cz * la - ca * az
        cc = cx * cx + cy * cy + cz * cz
        L = math.sqrt(cc)                         # |a x n| * |a|^2 (or the fallback's length)
        y = _ZERO if degenerate else L
        x = abs(d) * la                           # |a . n| * |a|^2: same scale as y
        swap = y > x
        ymin = x if swap else y
        xmax = y if swap else x
        big = ymin > _TAN_PI8 * xmax
        num = (ymin - xmax) if big else ymin
        den = (ymin + xmax) if big else xmax
        inv = _ONE / max(den * L, _TINY)          # the one division
        z = num * L * inv                         # atan argument, |z| <= tan(pi/8)
        inv_l = den * inv                         # 1 / |axis|
        z2 = z * z
        p = _A17
        p = p * z2 - _A15
        p = p * z2 + _A13
        p = p * z2 - _A11
        p = p * z2 + _A9
        p = p * z2 - _A7
        p = p * z2 + _A5
        p = p * z2 - _A3
        p = p * z2 + _ONE
        at = (_PI4 if big else _ZERO) + z * p     # atan(ymin / xmax) in [0, pi/4]
        phi = (_PI2 - at) if swap else at         # atan(y / x) in [0, pi/2]
        theta = (_PI - phi) if d < _ZERO else phi
        wa = w if active else _ZERO
        s, c = _sincos(wa * min(_HALF * theta, _HALF * lim))
        s = s * inv_l
        dx = cx * s
        dy = cy * s
        dz = cz * s
        ox, oy, oz, ow = _qmul(dx, dy, dz, c, qx, qy, qz, qw)
        # renormalise to first order, il = 1 / sqrt(l2) ~ (3 - l2) / 2: removes the float32
        # drift of a unit input (|l2 - 1| ~ 1e-7 -> error ~ 1e-14) without a sqrt / division
        il = _HALF * (F(3.0) - (ox * ox + oy * oy + oz * oz + ow * ow))
        j = 4 * i
        of[j] = ox * il if active else qx
        of[j + 1] = oy * il if active else qy
        of[j + 2] = oz * il if active else qz
        of[j + 3] = ow * il if active else qw


BLOCK = 256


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
        l2 = x * x + y * y + z * z + w * w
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
    """1BSA for bones [start, stop) in blocks of ``BLOCK``.

    ``rot`` (n, 4): world rotations, or local ones under ``parents`` (n, 4) world rotations
    (None: no parents).  With parents a block goes world = P * L -> align -> conj(P) * new.
    In place (``inplace``: out is rot) or with parents, results go through block buffers
    first, so that no SIMD loop reads and writes the same memory (measured 6 -> 40 ns per
    bone otherwise).
    """
    tw = np.empty((BLOCK, 4), np.float32)
    to = np.empty((BLOCK, 4), np.float32)
    tr = np.empty((BLOCK, 4), np.float32)
    for b in range(start, stop, BLOCK):
        e = min(stop, b + BLOCK)
        m = e - b
        ax = rows3(axes, b, e)
        nb = normals[b:e]
        wb = rows(weight, b, e)
        lb = rows(limit, b, e)
        if parents is None:
            if inplace:
                align_range(rot[b:e], ax, nb, wb, lb, to[:m])
                _copy_rows(to[:m], out[b:e])
            else:
                align_range(rot[b:e], ax, nb, wb, lb, out[b:e])
        else:
            _to_world(rot[b:e], parents[b:e], tw[:m])
            align_range(tw[:m], ax, nb, wb, lb, to[:m])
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
    shared scratch (each chunk has its own block buffers) and no reduction: identical bits.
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
