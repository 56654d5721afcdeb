"""njit kernels for terrain raycasts: the heightfield fast path and the Embree glue.

Heightfield layout: ``heights[i, k]`` is the ground height (relative to ``y0``) at
``x = x0 + i * dx``, ``z = z0 + k * dz``.  Cell ``(i, k)`` is split along its diagonal from
``(i, k)`` to ``(i + 1, k + 1)`` into two planar triangles; the Embree mesh built from a
heightfield uses exactly these triangles, so both backends see the same surface.

Every ray kernel expects unit directions (``ray_prep`` makes them) and writes, per ray:
``hit`` (bool), ``point``, ``normal`` (unit, facing the ray: ``dot(normal, dir) <= 0``) and
``dist``.  A miss writes ``hit = False``, point and normal zero, ``dist = inf``.

The grid covers the half-open box ``[x0, x_max) x [z0, z_max)``: a ray exactly on the far
border misses, which is what Embree's edge tie-breaking does there too; a ray that only
touches the ground on the far border (entering there) walks on to what it meets inside.

The heightfield ray walk is watertight by construction: the signed height of the ray above
the surface is evaluated once at every cell / diagonal boundary the ray crosses and carried
from one piece to the next, so a sign change can never fall between two cells (rays exactly
on shared edges and vertices hit).
"""
import math

import numpy as np
from numba import types
from numba.extending import overload

from ._jit import jit, jit_inline
from ._llvm import select

_INF = np.inf
# unsigned indices: numba adds no negative-index fix-up for them
U = np.uint64
_U1 = U(1)
_U2 = U(2)
_U3 = U(3)


def pick(x, i):  # pragma: no cover - replaced by the overload in njit code
    """``x[i]`` for a per-ray array, ``x[0]`` for a length-1 array (broadcast)."""
    raise NotImplementedError


@overload(pick, jit_options=dict(cache=True), inline="always")
def _pick_impl(x, i):
    if isinstance(x, types.Array):
        def impl(x, i):
            return x[select(x.shape[0] > 1, i, 0)]
        return impl
    return None


def as_dist(dist, x):  # pragma: no cover - replaced by the overload in njit code
    """``x`` rounded to the dtype of the distance output ``dist``: the distance the caller sees."""
    raise NotImplementedError


@overload(as_dist, jit_options=dict(cache=True), inline="always")
def _as_dist_impl(dist, x):
    if isinstance(dist, types.Array):
        if dist.dtype == types.float32:
            def impl(dist, x):
                return np.float64(np.float32(x))
        else:
            def impl(dist, x):
                return x
        return impl
    return None


def dist_limit(dist, m):  # pragma: no cover - replaced by the overload in njit code
    """A bound strictly above every distance that, rounded to the dtype of ``dist``, is within
    the max distance ``m`` (a value of that dtype); inf for inf."""
    raise NotImplementedError


@overload(dist_limit, jit_options=dict(cache=True), inline="always")
def _dist_limit_impl(dist, m):
    if isinstance(dist, types.Array):
        if dist.dtype == types.float32:
            def impl(dist, m):
                return m * (1.0 + 2.0 ** -23) + 1e-45     # over half a float32 ulp above m
        else:
            def impl(dist, m):
                return m * (1.0 + 2.0 ** -52) + 5e-324    # the next float64 above m, or more
        return impl
    return None


@jit_inline
def _unoverflowed(dx, dy, dz, l2):
    """``(dx, dy, dz, l2)``, the direction and its squared length ``l2``, scaled by the
    largest component when ``l2`` overflowed (a finite float64 direction longer than
    ~1.3e154): only the direction counts, and an inf length would make it zero (a miss)."""
    if l2 == _INF:
        sc = 1.0 / max(abs(dx), abs(dy), abs(dz))
        dx *= sc
        dy *= sc
        dz *= sc
        l2 = dx * dx + dy * dy + dz * dz
    return dx, dy, dz, l2


@jit
def any_nonfinite_bits(bits, mask):
    """True if any value is NaN/inf, given the array's raw bits (a uint view) and the exponent mask.

    An integer OR-reduction: it vectorises, unlike ``math.isfinite`` tests (measured 7.7 ns
    per ray -> well under 1 ns).
    """
    acc = False
    flat = bits.reshape(bits.size)
    for j in range(flat.shape[0]):
        acc |= (flat[j] & mask) == mask
    return acc


@jit
def _overlap(a, b):
    pa = a.ctypes.data
    pb = b.ctypes.data
    return pa < pb + b.nbytes and pb < pa + a.nbytes


@jit
def outputs_overlap(hit, point, normal, dist, origins, dirs, maxd):
    """True if any output buffer's memory range meets another argument's (a cheap screen:
    the exact, slower ``_validate.no_alias`` then names the culprit)."""
    return (_overlap(hit, point) or _overlap(hit, normal) or _overlap(hit, dist)
            or _overlap(point, normal) or _overlap(point, dist) or _overlap(normal, dist)
            or _overlap(hit, origins) or _overlap(hit, dirs) or _overlap(hit, maxd)
            or _overlap(point, origins) or _overlap(point, dirs) or _overlap(point, maxd)
            or _overlap(normal, origins) or _overlap(normal, dirs) or _overlap(normal, maxd)
            or _overlap(dist, origins) or _overlap(dist, dirs) or _overlap(dist, maxd))


@jit
def any_nonfinite_bits2(a, b, mask):
    """``any_nonfinite_bits`` of two arrays in one call (one dispatch)."""
    return any_nonfinite_bits(a, mask) or any_nonfinite_bits(b, mask)


@jit
def ray_prep(origins, dirs, maxd, cx, cy, cz, o32, d32, tfar, valid, slot):
    """Recentre origins (float64 subtraction, then the float32 cast), normalise directions.

    Ray i goes to slot ``slot[i]`` of the outputs (ground order, see ``coherent_order``), or
    to slot i when ``slot`` is empty.

    Zero-length directions become an inactive ray (valid = False, tfar = 0) that Embree can
    trace safely; the caller turns them into documented misses.  Returns the number of
    non-finite values found plus the number of origins whose recentred float32 cast overflows
    (the caller raises before writing any user buffer).
    """
    bad = 0
    n = origins.shape[0]
    sorted_ = slot.shape[0] > 0
    one_dir = d32.shape[0] == 1     # the rays share one direction (see same_rows): row 0 only
    for i in range(n):
        k = slot[i] if sorted_ else i   # (a branch: slot is empty unless sorted)
        kd = select(one_dir, 0, k)
        ox = np.float64(origins[i, 0])
        oy = np.float64(origins[i, 1])
        oz = np.float64(origins[i, 2])
        dx = np.float64(dirs[i, 0])
        dy = np.float64(dirs[i, 1])
        dz = np.float64(dirs[i, 2])
        if not (math.isfinite(ox) and math.isfinite(oy) and math.isfinite(oz)
                and math.isfinite(dx) and math.isfinite(dy) and math.isfinite(dz)):
            bad += 1
            ox = oy = oz = cx
            dx, dy, dz = 0.0, 0.0, 0.0
        m = np.float64(pick(maxd, i))
        if math.isnan(m) or m < 0.0:
            bad += 1
            m = 0.0
        l2 = dx * dx + dy * dy + dz * dz
        dx, dy, dz, l2 = _unoverflowed(dx, dy, dz, l2)
        lx = np.float32(ox - cx)
        ly = np.float32(oy - cy)
        lz = np.float32(oz - cz)
        if not (math.isfinite(lx) and math.isfinite(ly) and math.isfinite(lz)):
            bad += 1                       # finite, but beyond float32 once recentred
        o32[k, 0] = lx
        o32[k, 1] = ly
        o32[k, 2] = lz
        if l2 > 1e-30:
            inv = 1.0 / math.sqrt(l2)
            d32[kd, 0] = np.float32(dx * inv)
            d32[kd, 1] = np.float32(dy * inv)
            d32[kd, 2] = np.float32(dz * inv)
            tfar[k] = np.float32(min(m, 1e37))
            valid[k] = True
        else:
            d32[kd, 0] = 0.0
            d32[kd, 1] = -1.0
            d32[kd, 2] = 0.0
            tfar[k] = 0.0
            valid[k] = False
    return bad


@jit
def same_rows(a):
    """Whether every row of ``a`` (n, 3) equals row 0 bit for bit (n >= 1): rays that share
    one direction, like a batch of downward ground probes.  Embree then reads one direction
    for all (embreex's (1, 3) form) and the ray records carry none (measured ~8 ns per ray
    less at 1M random-order rays).  Stops at the first differing row."""
    x, y, z = a[0, 0], a[0, 1], a[0, 2]
    for i in range(1, a.shape[0]):
        if a[i, 0] != x or a[i, 1] != y or a[i, 2] != z:
            return False
    return True


@jit
def embree_retry_prep(valid, prim, o32, d32, tfar, lo, hi, eps, idx, o_out):
    """Pick the misses worth a second look and nudge their origins sideways by ``eps``.

    Embree (robust scene or not) can let a ray through where it meets a mesh exactly at a
    vertex shared by several triangles (seen here: 1 in ~4,000 rays aimed at grid vertices
    at 45 degrees).  A missed valid ray whose segment [0, tfar] crosses the (local) bounding
    box [lo, hi] is retried with its origin moved ``eps`` perpendicular to the ray (distance
    along the ray unchanged).  Returns the number of such rays, written to ``idx`` /
    ``o_out`` unless those are empty (then it only counts: the caller allocates for the few).
    """
    fill = idx.shape[0] > 0
    m = 0
    n = prim.shape[0]
    for i in range(n):
        if valid[i] == 0 or prim[i] >= 0:
            continue
        t0 = 0.0
        t1 = np.float64(tfar[i])
        kd = select(d32.shape[0] == 1, 0, i)
        for c in range(3):
            o = np.float64(o32[i, c])
            d = np.float64(d32[kd, c])
            if d != 0.0:
                ta = (np.float64(lo[c]) - o) / d
                tb = (np.float64(hi[c]) - o) / d
                if ta > tb:
                    ta, tb = tb, ta
                t0 = max(t0, ta)
                t1 = min(t1, tb)
            elif o < lo[c] or o > hi[c]:
                t1 = -1.0
        if t0 > t1:
            continue
        if not fill:
            m += 1
            continue
        dx = np.float64(d32[kd, 0])
        dy = np.float64(d32[kd, 1])
        dz = np.float64(d32[kd, 2])
        # sideways: d x (an irrational-ish direction), so never aligned with grid lines
        px = dy * 0.8126 - dz * 0.4491
        py = dz * 0.3717 - dx * 0.8126
        pz = dx * 0.4491 - dy * 0.3717
        l2 = px * px + py * py + pz * pz
        if l2 < 1e-6:
            px = dy * 0.2 - dz * 0.9
            py = dz * 0.7 - dx * 0.2
            pz = dx * 0.9 - dy * 0.7
            l2 = px * px + py * py + pz * pz
        s = eps / math.sqrt(l2)
        idx[m] = i
        o_out[m, 0] = np.float32(o32[i, 0] + s * px)
        o_out[m, 1] = np.float32(o32[i, 1] + s * py)
        o_out[m, 2] = np.float32(o32[i, 2] + s * pz)
        m += 1
    return m


@jit_inline
def _ray64(o32, d32, i):
    """Ray ``i``'s traced origin and direction as float64 (row 0 of ``d32`` when the rays
    share one direction)."""
    kd = select(d32.shape[0] == 1, 0, i)
    return (np.float64(o32[i, 0]), np.float64(o32[i, 1]), np.float64(o32[i, 2]),
            np.float64(d32[kd, 0]), np.float64(d32[kd, 1]), np.float64(d32[kd, 2]))


@jit_inline
def _plane_crossing(face_normals, plane_d, p, ox, oy, oz, dx, dy, dz):
    """Triangle ``p``'s normal ``n``, ``d . n`` and the origin's signed height over its plane
    ``plane_d[p] - n . o`` (float64; the ray meets the plane at height / (d . n)), as
    ``embree_post`` computes them."""
    nx = np.float64(face_normals[p, 0])
    ny = np.float64(face_normals[p, 1])
    nz = np.float64(face_normals[p, 2])
    return (nx, ny, nz, nx * dx + ny * dy + nz * dz,
            plane_d[p] - (nx * ox + ny * oy + nz * oz))


@jit_inline
def _hit_distance(den, h, tmax):
    """The distance to a hit from ``_plane_crossing``'s ``d . n`` and height, in [0, tmax]
    (a ray in the triangle's plane, ``den`` 0: a grazing edge hit, is on it at its origin):
    ``embree_post``'s and every retry kernel's, one expression for all."""
    return min(max(select(den != 0.0, h / den, 0.0), 0.0), tmax)


@jit_inline
def _near_line(v):
    """Whether ``v`` (in cells) lies within 1e-4 cell of a whole number (a grid line)."""
    return abs(v - math.floor(v + 0.5)) <= 1e-4


@jit
def embree_suspect_hits(valid, prim, o32, d32, tfar, face_normals, plane_d, grid, sel, keep):
    """Hits the plain scene may have found past a leak, made into misses of the segment up to
    that hit, for the retry to look for a nearer hit in the robust scene.  Grids only: a
    general mesh is traced robust from the start (see ``Terrain._embree``), since there a
    leak meets the next layer from above, and (1) below would flag half the hits on any
    closed mesh.

    The plain scene lets a ray through the ground at a shared edge or vertex now and then
    (see ``embree_retry_prep``).  With more ground behind the crossing the ray hits that,
    instead of missing: (1) from below (``(d . n) n_y > 0``; rays aimed at the vertices and
    edge midpoints of a rough DEM: 136 of 186,659), or (2) from above after it came back out
    of the ground through another shared edge, which happens to rays in the vertical plane
    of a grid line or cell diagonal (every crossing there is on an edge: ~1 in 65 such rays
    aimed at vertices of rough ground).  Suspects are (1) and every slanted ray within 1e-4
    cell of such a plane (``grid`` = local ``x_lo, z_lo, dx, dz``).  A ray that starts under
    the ground hits from below too, rightly: the retry then finds nothing nearer and its hit
    is put back (``embree_suspect_recheck`` / ``embree_suspect_restore``).

    Per suspect ray i: ``sel[j] = i`` and ``keep[j] = (prim[i], tfar[i], t, flag)`` with ``t``
    the hit's plane distance (float64, clamped to ``[0, tfar]`` as ``embree_post`` computes
    it, then float32) and ``flag`` 0 for a hit from above, 1 from below (2 later marks a ray
    the recheck settled); then ``prim[i] = -1`` and ``tfar[i] = t``.  Returns their number,
    and only counts when ``sel`` is empty (the caller allocates for the few).
    """
    fill = sel.shape[0] > 0
    on_grid = grid.shape[0] == 4
    m = 0
    for i in range(prim.shape[0]):
        p = prim[i]
        if not valid[i] or p < 0:
            continue
        ox, oy, oz, dx, dy, dz = _ray64(o32, d32, i)
        nx, ny, nz, den, h = _plane_crossing(face_normals, plane_d, p, ox, oy, oz, dx, dy, dz)
        suspect = den * ny > 0.0
        if not suspect and on_grid and dx * dx + dz * dz > 1e-12:
            u = (ox - grid[0]) / grid[2]     # the origin, in cells
            w = (oz - grid[1]) / grid[3]
            hu = dx / grid[2]                                   # the direction, in cells
            hw = dz / grid[3]
            tol = 1e-7 * (abs(hu) + abs(hw))
            suspect = ((abs(hu) <= tol and _near_line(u)) or (abs(hw) <= tol and _near_line(w))
                       or (abs(hu - hw) <= tol and _near_line(u - w)))
        if not suspect:
            continue
        if fill:
            sel[m] = i
            keep[m, 0] = p
            keep[m, 1] = np.float64(tfar[i])
            t = np.float32(_hit_distance(den, h, np.float64(tfar[i])))
            keep[m, 2] = t
            keep[m, 3] = select(den * ny > 0.0, 1.0, 0.0)
            tfar[i] = t
            prim[i] = -1
        m += 1
    return m


@jit
def embree_suspect_recheck(sel, keep, prim, tfar, o32, d32, face_normals, plane_d, first):
    """After a retry pass, per suspect ray (``embree_suspect_hits``) with a hit ``p`` at ``t``:
    nearer than its best hit so far (by more than 8 float32 ulps of the ray's scale) and
    from above: kept.  Nearer and from below: that becomes the best hit (``keep``), and the
    ray looks again before it (``prim = -1``, ``tfar = t``: the robust scene, too, can leak
    at a vertex).  Not nearer (the same exit, met on the neighbouring triangle): after the
    ``first`` (robust, un-nudged) pass a best hit from above is settled there (restored: the
    robust scene found nothing before it; rays along grid lines then cost one robust trace,
    not three; ``keep[j, 3] = 2`` marks it), one from below looks again in the nudged
    passes.  A hit kept as nearer and from above is final too (``prim >= 0``: the later
    passes retry only ``prim < 0``), but is checked again after them: still nearer."""
    for j in range(sel.shape[0]):
        i = sel[j]
        p = prim[i]
        if keep[j, 3] == 2.0:                    # settled
            continue
        if p < 0:
            if first and keep[j, 3] == 0.0:      # nothing at all before it: settled too
                prim[i] = np.int64(keep[j, 0])
                tfar[i] = np.float32(keep[j, 1])
                keep[j, 3] = 2.0
            continue
        ox, oy, oz, dx, dy, dz = _ray64(o32, d32, i)
        _, ny, _, den, h = _plane_crossing(face_normals, plane_d, p, ox, oy, oz, dx, dy, dz)
        t = _hit_distance(den, h, np.float64(tfar[i]))
        tol = (max(abs(ox), abs(oy), abs(oz)) + keep[j, 2]) * (2.0 ** -20)
        if t < keep[j, 2] - tol:
            if den * ny > 0.0:
                keep[j, 0] = p
                keep[j, 2] = np.float32(t)
                keep[j, 3] = 1.0
                tfar[i] = np.float32(t)
                prim[i] = -1
        elif first and keep[j, 3] == 0.0:
            prim[i] = np.int64(keep[j, 0])
            tfar[i] = np.float32(keep[j, 1])
            keep[j, 3] = 2.0
        else:
            prim[i] = -1


@jit
def embree_suspect_restore(sel, keep, prim, tfar):
    """After the retry: the rays of ``embree_suspect_hits`` for which it found no other
    triangle get their hit and max distance back (bit for bit, as if never retried)."""
    for j in range(sel.shape[0]):
        i = sel[j]
        if prim[i] < 0:
            prim[i] = np.int64(keep[j, 0])
            tfar[i] = np.float32(keep[j, 1])


@jit
def embree_outside_prep(valid, prim, o32, d32, tfar, face_normals, plane_d, box, idx, o_out,
                        rest, tmax_all):
    """Hits whose crossing lies outside a grid's half-open extent ``box`` (which
    ``embree_post`` makes misses), to be traced again from just past that crossing.

    Embree's float32 edge test accepts a ray that passes an outer edge by about an ulp.  On
    the way out over the far border nothing lies behind; but a ray that grazes a near border
    edge just outside it, at ground height, can enter the grid under the ground and cross
    the surface a little farther on (rays nearly parallel to the border: found by a review,
    ~5 in 1,500 on a 2 x 3000 grid), and that crossing was lost.  Per such ray: ``idx``,
    the origin moved along the ray to 8 float32 ulps (of the ray's scale) past the outside
    crossing, ``rest`` the max distance left from there (of ``tmax_all``, the rays' own max
    distances: ``tfar`` may have been cut to the hit by a retry).  Returns their number;
    fills only when ``idx`` is not empty."""
    fill = idx.shape[0] > 0
    m = 0
    for i in range(prim.shape[0]):
        p = prim[i]
        if not valid[i] or p < 0:
            continue
        ox, oy, oz, dx, dy, dz = _ray64(o32, d32, i)
        _, _, _, den, h = _plane_crossing(face_normals, plane_d, p, ox, oy, oz, dx, dy, dz)
        t = _hit_distance(den, h, np.float64(tfar[i]))
        cx = ox + t * dx
        cz = oz + t * dz
        if cx >= box[0] and cx < box[1] and cz >= box[2] and cz < box[3]:
            continue
        if fill:
            t1 = t + (max(abs(ox), abs(oy), abs(oz)) + t) * (2.0 ** -20)
            idx[m] = i
            o_out[m, 0] = np.float32(ox + t1 * dx)
            o_out[m, 1] = np.float32(oy + t1 * dy)
            o_out[m, 2] = np.float32(oz + t1 * dz)
            rest[m] = np.float32(max(np.float64(tmax_all[i]) - t1, 0.0))
        m += 1
    return m


@jit
def embree_retry_take(sel, prim2, prim):
    """Hits of the un-nudged robust retry of rays ``sel``: taken as they are."""
    for j in range(sel.shape[0]):
        if prim2[j] >= 0:
            prim[sel[j]] = prim2[j]


@jit
def _seg_dist2(px, py, pz, ax, ay, az, bx, by, bz):
    """Squared distance from point p to the segment [a, b] (float64)."""
    ex = bx - ax
    ey = by - ay
    ez = bz - az
    l2 = ex * ex + ey * ey + ez * ez
    s = 0.0
    if l2 > 0.0:
        s = min(max(((px - ax) * ex + (py - ay) * ey + (pz - az) * ez) / l2, 0.0), 1.0)
    qx = px - (ax + s * ex)
    qy = py - (ay + s * ey)
    qz = pz - (az + s * ez)
    return qx * qx + qy * qy + qz * qz


@jit
def embree_retry_accept(sel, prim2, o32, d32, verts, faces, prim, tfar):
    """Keep a retried hit only if the *original* ray meets that triangle.

    The nudged ray of ``embree_retry_prep`` can also hit a triangle that the original ray
    passes near but misses (seen: 1 in ~300,000 random rays on the DEM, 2-700 float32 ulps
    away).  Per retried ray ``sel[j]`` with a hit ``prim2[j]``: the original ray's crossing
    of the triangle's plane (float64, on the float32 data Embree traced) must lie in
    ``[0, tfar]`` and within one float32 ulp of the ray's scale (``2**-23 (|o|_max + t)``)
    of the triangle (vertex leaks measured: <= 0.25 ulp).  Accepted: ``prim`` and ``tfar``
    (that plane distance) are updated in place.
    """
    for j in range(sel.shape[0]):
        p = prim2[j]
        if p < 0:
            continue
        i = sel[j]
        kd = select(d32.shape[0] == 1, 0, i)
        ox = np.float64(o32[i, 0])
        oy = np.float64(o32[i, 1])
        oz = np.float64(o32[i, 2])
        dx = np.float64(d32[kd, 0])
        dy = np.float64(d32[kd, 1])
        dz = np.float64(d32[kd, 2])
        f0 = faces[p, 0]
        f1 = faces[p, 1]
        f2 = faces[p, 2]
        ax = np.float64(verts[f0, 0])
        ay = np.float64(verts[f0, 1])
        az = np.float64(verts[f0, 2])
        bx = np.float64(verts[f1, 0])
        by = np.float64(verts[f1, 1])
        bz = np.float64(verts[f1, 2])
        cx = np.float64(verts[f2, 0])
        cy = np.float64(verts[f2, 1])
        cz = np.float64(verts[f2, 2])
        e1x = bx - ax
        e1y = by - ay
        e1z = bz - az
        e2x = cx - ax
        e2y = cy - ay
        e2z = cz - az
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        den = dx * nx + dy * ny + dz * nz
        if den == 0.0:
            continue
        t = ((ax - ox) * nx + (ay - oy) * ny + (az - oz) * nz) / den
        if not (t >= 0.0 and t <= np.float64(tfar[i])):
            continue
        px = ox + t * dx
        py = oy + t * dy
        pz = oz + t * dz
        # inside: the three edge functions agree in sign with the normal
        s0 = ((by - ay) * (pz - az) - (bz - az) * (py - ay)) * nx \
            + ((bz - az) * (px - ax) - (bx - ax) * (pz - az)) * ny \
            + ((bx - ax) * (py - ay) - (by - ay) * (px - ax)) * nz
        s1 = ((cy - by) * (pz - bz) - (cz - bz) * (py - by)) * nx \
            + ((cz - bz) * (px - bx) - (cx - bx) * (pz - bz)) * ny \
            + ((cx - bx) * (py - by) - (cy - by) * (px - bx)) * nz
        s2 = ((ay - cy) * (pz - cz) - (az - cz) * (py - cy)) * nx \
            + ((az - cz) * (px - cx) - (ax - cx) * (pz - cz)) * ny \
            + ((ax - cx) * (py - cy) - (ay - cy) * (px - cx)) * nz
        if not (s0 >= 0.0 and s1 >= 0.0 and s2 >= 0.0):
            d2 = min(_seg_dist2(px, py, pz, ax, ay, az, bx, by, bz),
                     _seg_dist2(px, py, pz, bx, by, bz, cx, cy, cz),
                     _seg_dist2(px, py, pz, cx, cy, cz, ax, ay, az))
            tol = (max(abs(ox), abs(oy), abs(oz)) + t) * (2.0 ** -23)
            if not (d2 <= tol * tol):
                continue
        prim[i] = p
        tfar[i] = np.float32(t)


@jit
def coherent_order(origins, cx, cz, lo, hi, g, counts, perm, slot):
    """Ground order for a batch of rays: a counting sort by the (x, z) cell of each origin on a
    g x g grid over the local box [lo, hi] (origins recentred by (cx, cz) first).

    Embree traces rays that are neighbours in memory through the same BVH nodes (measured
    ~280 ns per ray for randomly ordered downward rays, ~120 ns in ground order).  When the
    rays already come in ground order (fewer than n/16 steps back in cell index) nothing is
    sorted and False is returned; otherwise True, with ``perm[k]`` the ray traced in slot k
    and ``slot[i]`` the slot of ray i (both (n,), int32 or int64).  ``counts`` (g*g + 1,)
    int64 scratch.  Origins outside the box clamp to the border cells.

    One sort over the whole batch, not chunk by chunk: ``ray_prep`` scatters the rays into
    their slots (sequential reads; measured 27 -> 19 ns per ray against gathering them), and
    Embree runs fastest on one sweep over the ground (120 vs 130 ns per ray at 1M rays).
    """
    n = origins.shape[0]
    sx = g / max(np.float64(hi[0]) - lo[0], 1e-30)
    sz = g / max(np.float64(hi[2]) - lo[2], 1e-30)
    back = 0
    prev = 0
    for i in range(n):
        x = (np.float64(origins[i, 0]) - cx - lo[0]) * sx
        z = (np.float64(origins[i, 2]) - cz - lo[2]) * sz
        b = (min(max(select(x == x, int(x), 0), 0), g - 1) * g
             + min(max(select(z == z, int(z), 0), 0), g - 1))
        back += select(b < prev, 1, 0)
        prev = b
        slot[i] = b   # the cell, until the sort below replaces it by the slot
    if back * 16 < n:
        return False
    for b in range(counts.shape[0]):
        counts[b] = 0
    for i in range(n):
        counts[slot[i] + 1] += 1
    for b in range(1, counts.shape[0]):
        counts[b] += counts[b - 1]
    for i in range(n):
        b = slot[i]
        k = counts[b]
        counts[b] = k + 1
        perm[k] = i
        slot[i] = k
    return True


@jit
def embree_post(origins, o32, d32, valid, tfar, prim, face_normals, plane_d, box, hit, point,
                normal, dist, perm):
    """Turn Embree's primID into hit mask, world point, unit normal facing the ray, distance.

    Embree is asked for primID only (its full output allocates and fills five more arrays
    per call, ~10 ns per ray at 1M rays); the distance is the ray's crossing of the hit
    triangle's plane ``n . x = plane_d`` in float64 on the float32 data Embree traced
    (closer to exact than Embree's own float32 tfar), clamped to ``[0, tfar]``.
    ``box`` (float64 (4,), the traced frame): ``x_lo, x_hi, z_lo, z_hi`` of a grid; a hit
    whose crossing lies outside ``[x_lo, x_hi) x [z_lo, z_hi)`` is a miss, as in the
    heightfield kernel (Embree's float32 edge test accepts rays that pass an outer edge by
    about an ulp: one of the bench's 200,000 slanted rays hit 1e-5 past the far border);
    infinite for a general mesh.
    Slot k of the Embree arrays is ray ``perm[k]`` (ray k when ``perm`` is empty): outputs go
    back to call order here."""
    n = origins.shape[0]
    sorted_ = perm.shape[0] > 0
    one_dir = d32.shape[0] == 1
    pf = point.reshape(point.size)
    nf = normal.reshape(normal.size)
    # every store in this loop body (no output array handed to a helper: see hf_raycast)
    for k in range(n):
        i = perm[k] if sorted_ else k   # (a branch: perm is empty unless sorted)
        p = prim[k]
        ok = False
        t = _INF
        px = py = pz = nx = ny = nz = 0.0
        if valid[k] and p >= 0:
            kd = select(one_dir, 0, k)
            ox = np.float64(o32[k, 0])
            oy = np.float64(o32[k, 1])
            oz = np.float64(o32[k, 2])
            dx = np.float64(d32[kd, 0])
            dy = np.float64(d32[kd, 1])
            dz = np.float64(d32[kd, 2])
            nx = np.float64(face_normals[p, 0])
            ny = np.float64(face_normals[p, 1])
            nz = np.float64(face_normals[p, 2])
            h = plane_d[p] - (nx * ox + ny * oy + nz * oz)    # signed height of o over the plane
            den = nx * dx + ny * dy + nz * dz
            t = _hit_distance(den, h, np.float64(tfar[k]))
            cx = ox + t * dx
            cz = oz + t * dz
            ok = cx >= box[0] and cx < box[1] and cz >= box[2] and cz < box[3]
            if ok:
                if den > 0.0:              # the normal faces the ray
                    nx, ny, nz = -nx, -ny, -nz
                px = np.float64(origins[i, 0]) + t * dx
                py = np.float64(origins[i, 1]) + t * dy
                pz = np.float64(origins[i, 2]) + t * dz
            else:
                t = _INF
                nx = ny = nz = 0.0
        i3 = 3 * i
        hit[i] = ok
        pf[i3] = px
        pf[i3 + 1] = py
        pf[i3 + 2] = pz
        nf[i3] = nx
        nf[i3 + 1] = ny
        nf[i3 + 2] = nz
        dist[i] = t


@jit_inline
def _slab(o, r, lo, hi, t0, t1):
    """Clip [t0, t1] to the slab lo <= o + t d <= hi, given r = 1 / d (0 for a ray parallel
    to the slab: then it is kept or rejected whole)."""
    ta = (lo - o) * r
    tb = (hi - o) * r
    inside = (o >= lo) & (o <= hi)
    a = select(r != 0.0, max(t0, min(ta, tb)), select(inside, t0, 1.0))
    b = select(r != 0.0, min(t1, max(ta, tb)), select(inside, t1, 0.0))
    return a, b


@jit_inline
def _recip(ln, v):
    """``ln / v`` (= 1 / u for the unit direction's component u = v / ln), or 0 where
    ``|u| <= 1e-250``: the ray then never crosses a cell boundary of that axis (and 1 / u
    could overflow).  From the raw direction, so the division does not wait for the
    normalisation's."""
    return select(abs(v) > 1e-250 * ln, ln / v, 0.0)


@jit_inline
def _cell_of(s, n):
    """The cell, along an axis of ``n`` cells, holding grid coordinate ``s``: floor(s) clamped
    to [0, n - 1] (NaN: 0; clamped before the int conversion, undefined out of range)."""
    c = select(s == s, min(max(s, 0.0), n - 1.0), 0.0)
    return int(math.floor(c))


@jit_inline
def _corners(hf, ns, i, k):
    """The corner heights h00, h10, h01, h11 of cell (i, k), as float64, from the flat height
    array ``hf`` with ``ns`` (uint64) heights per row."""
    q = U(i) * ns + U(k)
    return (np.float64(hf[q]), np.float64(hf[q + ns]), np.float64(hf[q + _U1]),
            np.float64(hf[q + ns + _U1]))


@jit_inline
def _slopes(h00, h10, h01, h11, upper):
    """Height slopes per cell unit (du, dw) of one triangle of a cell, from its corner
    heights: ``upper`` False is the triangle with u >= w (corners 00, 10, 11), True the one
    with w > u (00, 01, 11); h00 is the corner height of both."""
    su = select(upper, h11 - h01, h10 - h00)
    sw = select(upper, h01 - h00, h11 - h10)
    return su, sw


@jit_inline
def _walk_cell(h00, h10, h01, h11, i, k, gx, gz, ux, uz, oy, dy, ta, tb, fa, rs, tlim):
    """The ray over [ta, tb] inside cell (i, k) with corner heights h00..h11:
    ``(crossed, t, su, sw, fb, pb)``.

    ``fa`` is the signed height of the ray over the surface at ta, carried from the cell
    before (so the walk is watertight).  The segment is split where it crosses the diagonal
    u == w (``rs`` = 1 / d(u - w)/dt) into at most two pieces, each over one triangle, and
    the ray's height evaluated at each piece's end.  ``crossed``: the ray meets the surface
    at t in [ta, tb], on the triangle with slopes (su, sw) per cell, and ``fb`` is the height
    at the end ``pb`` of that piece; otherwise ``fb`` is the height at ``pb = tb``, for the
    next cell.  (Both pieces always computed and the crossing picked
    by selects instead, A/B: 6% faster on the contact step's first rays, 7-12% slower on
    its second rays and on longer slanted rays.)"""
    s_a = (gx + ta * ux - i) - (gz + ta * uz - k)
    td = ta - s_a * rs
    tsplit = select((td > ta) & (td < tb), td, tb)
    for piece in range(2):
        pa = select(piece == 0, ta, tsplit)
        pb = select(piece == 0, tsplit, tb)
        if piece == 1 and (tsplit >= tb or tsplit > tlim):
            break
        tm = 0.5 * (pa + pb)
        su, sw = _slopes(h00, h10, h01, h11, (gz + tm * uz - k) > (gx + tm * ux - i))
        fb = (oy + pb * dy) - (h00 + su * (gx + pb * ux - i) + sw * (gz + pb * uz - k))
        if fa == 0.0 or (fa > 0.0) != (fb > 0.0) or fb == 0.0:
            t = select(fa == fb, pa, pa + (pb - pa) * (fa / (fa - fb)))
            return True, t, su, sw, fb, pb
        fa = fb
    return False, 0.0, 0.0, 0.0, fa, tb


@jit
def hf_raycast(heights, grid, origins, dirs, maxd, hit, point, normal, dist):
    """Batched rays against a regular height grid (see the module docstring).

    ``grid`` = (x0, y0, z0, dx, dz, hmin, hmax): grid origin, cell size, height band.
    A ray hits where it first crosses the surface with no limit, if that distance, rounded
    to the dtype of ``dist``, is ``<= maxd`` (so a hit's own distance as ``maxd`` still hits).

    A vertical ray reads one cell.  Any other ray is clipped to the grid and the height band,
    then walks the cells it crosses from where it enters.  The walk and the vertical case
    are written in this loop body, with only small inlined helpers (``_corners`` the one
    that reads an array): as helpers taking the height array (called or inlined), numba
    left reference-count calls (atomic increments and decrements) in the per-ray path;
    written this way there are none (checked in the asm), and a foot-contact ray went
    76 -> 60 ns (vertical 22 -> 20; A/B in one process).  Flat views with unsigned indices:
    no negative-index fix-ups.
    """
    x0 = grid[0]
    y0 = grid[1]
    z0 = grid[2]
    hmin = grid[5]
    hmax = grid[6]
    n = origins.shape[0]
    idx = 1.0 / grid[3]
    idz = 1.0 / grid[4]
    nx = heights.shape[0] - 1          # cells along x
    nz = heights.shape[1] - 1
    fnx = np.float64(nx)
    fnz = np.float64(nz)
    one_max = maxd.shape[0] == 1
    hf = heights.reshape(heights.size)
    ns = U(heights.shape[1])
    of = origins.reshape(origins.size)
    df = dirs.reshape(dirs.size)
    pf = point.reshape(point.size)
    nf = normal.reshape(normal.size)
    for r in range(U(n)):
        r3 = _U3 * r
        ox = np.float64(of[r3])
        oy = np.float64(of[r3 + _U1])
        oz = np.float64(of[r3 + _U2])
        dx = np.float64(df[r3])
        dy = np.float64(df[r3 + _U1])
        dz = np.float64(df[r3 + _U2])
        tmax = np.float64(maxd[select(one_max, U(0), r)])
        l2 = dx * dx + dy * dy + dz * dz
        t = -1.0                           # a miss unless found below
        su = 0.0
        sw = 0.0
        gx = (ox - x0) * idx               # grid units
        gz = (oz - z0) * idz
        ly = oy - y0
        if not (l2 > 1e-30):               # |d| <= 1e-15: a zero direction, as in ray_prep
            pass
        elif dx == 0.0 and dz == 0.0:      # vertical: one cell (the common crowd case)
            dy = select(dy > 0.0, 1.0, -1.0)
            if gx >= 0.0 and gx < fnx and gz >= 0.0 and gz < fnz:     # half-open, as Embree
                i = min(int(gx), nx - 1)
                k = min(int(gz), nz - 1)
                u = gx - i
                w = gz - k
                h00, h10, h01, h11 = _corners(hf, ns, i, k)
                su, sw = _slopes(h00, h10, h01, h11, w > u)
                dh = h00 + su * u + sw * w - ly
                tv = select(dy > 0.0, dh, -dh)
                if tv >= 0.0 and as_dist(dist, tv) <= tmax:
                    t = tv
        else:
            dx, dy, dz, l2 = _unoverflowed(dx, dy, dz, l2)
            ln = math.sqrt(l2)
            rx = _recip(ln, dx * idx)      # 1 / (cells per unit t) along x, z; 1 / dy
            rz = _recip(ln, dz * idz)
            ry = _recip(ln, dy)
            inv = 1.0 / ln
            dx *= inv
            dy *= inv
            dz *= inv
            ux = dx * idx
            uz = dz * idz
            # not clipped to tmax: the walk's pieces end at cell and diagonal boundaries only,
            # so a crossing is computed as with no max distance and then compared with it (a
            # piece ending at tmax put the surface test there, which rounding could put on
            # the wrong side: a hit at distance D missed with max_distance D)
            t0, t1 = _slab(gx, rx, 0.0, fnx, 0.0, _INF)
            t0, t1 = _slab(gz, rz, 0.0, fnz, t0, t1)
            t0, t1 = _slab(ly, ry, hmin, hmax, t0, t1)
            if t0 <= t1 and t0 <= tmax:
                sx = gx + t0 * ux
                sz = gz + t0 * uz
                i = _cell_of(sx, nx)
                k = _cell_of(sz, nz)
                # t of the next x / z cell boundary, measured from the ray origin (no
                # accumulated error); selects, the signs are random from ray to ray
                stx = select(rx > 0.0, 1, select(rx < 0.0, -1, 0))
                stz = select(rz > 0.0, 1, select(rz < 0.0, -1, 0))
                tx = select(rx != 0.0, (i + select(rx > 0.0, 1, 0) - gx) * rx, _INF)
                tz = select(rz != 0.0, (k + select(rz > 0.0, 1, 0) - gz) * rz, _INF)
                ddx = select(rx != 0.0, abs(rx), _INF)
                ddz = select(rz != 0.0, abs(rz), _INF)
                rs = _recip(1.0, ux - uz)  # 1 / (d(u - w)/dt)
                h00, h10, h01, h11 = _corners(hf, ns, i, k)
                # signed height above the surface at t0, in the first cell
                u = sx - i
                w = sz - k
                su, sw = _slopes(h00, h10, h01, h11, w > u)
                fa = (ly + t0 * dy) - (h00 + su * u + sw * w)
                ta = t0
                # past tlim no crossing can count: the walk ends at the first boundary there
                tlim = dist_limit(dist, tmax)
                tstop = min(t1, tlim)
                resume = True
                while True:
                    tb = min(tx, tz, t1)
                    crossed, tc, su, sw, fa, tp = _walk_cell(h00, h10, h01, h11, i, k, gx, gz,
                                                             ux, uz, ly, dy, ta, tb, fa, rs,
                                                             tlim)
                    if crossed:
                        if as_dist(dist, tc) > tmax:
                            break          # the first crossing lies beyond max_distance
                        if gx + tc * ux < fnx and gz + tc * uz < fnz:
                            t = tc
                            break
                        # on the far border (outside, as in Embree): a touch where the ray
                        # enters there.  The height is linear along a piece, so the piece
                        # holds no other crossing: the walk goes on after it (fa: the height
                        # at its end tp), once per cell, so a ray along that border cannot loop
                        if resume and tp < tb:
                            resume = False
                            ta = tp
                            continue
                    if tb >= tstop:
                        break
                    ta = tb
                    resume = True
                    if tx <= tz:
                        i += stx
                        tx += ddx
                    else:
                        k += stz
                        tz += ddz
                    if i < 0 or i >= nx or k < 0 or k >= nz:
                        break
                    h00, h10, h01, h11 = _corners(hf, ns, i, k)
        if t >= 0.0:
            gu = su * idx                  # slopes per metre
            gw = sw * idz
            il = 1.0 / math.sqrt(gu * gu + 1.0 + gw * gw)
            fx = -gu * il
            fy = il
            fz = -gw * il
            if fx * dx + fy * dy + fz * dz > 0.0:      # the normal faces the ray
                fx, fy, fz = -fx, -fy, -fz
            hit[r] = True
            pf[r3] = ox + t * dx
            pf[r3 + _U1] = oy + t * dy
            pf[r3 + _U2] = oz + t * dz
            nf[r3] = fx
            nf[r3 + _U1] = fy
            nf[r3 + _U2] = fz
            dist[r] = t
        else:
            hit[r] = False
            pf[r3] = 0.0
            pf[r3 + _U1] = 0.0
            pf[r3 + _U2] = 0.0
            nf[r3] = 0.0
            nf[r3 + _U1] = 0.0
            nf[r3 + _U2] = 0.0
            dist[r] = _INF
