"""njit kernels for terrain raycasts: the heightfield fast path and the Embree glue.

Heightfield layout: ``heights[i, k]`` is the ground height (relative to ``y0``) at
``x = x0 + i * dx``, ``z = z0 + k * dz``.  Cell ``(i, k)`` is split along its diagonal from
``(i, k)`` to ``(i + 1, k + 1)`` into two planar triangles; the Embree mesh built from a
heightfield uses exactly these triangles, so both backends see the same surface.

Every ray kernel expects unit directions (``ray_prep`` makes them) and writes, per ray:
``hit`` (bool), ``point``, ``normal`` (unit, facing the ray: ``dot(normal, dir) <= 0``) and
``dist``.  A miss writes ``hit = False``, point and normal zero, ``dist = inf``.

The grid covers the half-open box ``[x0, x_max) x [z0, z_max)``: a ray exactly on the far
border misses, which is what Embree's edge tie-breaking does there too.

The heightfield ray walk is watertight by construction: the signed height of the ray above
the surface is evaluated once at every cell / diagonal boundary the ray crosses and carried
from one piece to the next, so a sign change can never fall between two cells (rays exactly
on shared edges and vertices hit).
"""
import math

import numpy as np
from numba import types
from numba.extending import overload

from ._jit import jit

_INF = np.inf


def pick(x, i):  # pragma: no cover - replaced by the overload in njit code
    """``x[i]`` for a per-ray array, ``x[0]`` for a length-1 array (broadcast)."""
    raise NotImplementedError


@overload(pick, jit_options=dict(cache=True))
def _pick_impl(x, i):
    if isinstance(x, types.Array):
        def impl(x, i):
            return x[i if x.shape[0] > 1 else 0]
        return impl
    return None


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
    non-finite values found (the caller raises before writing any user buffer).
    """
    bad = 0
    n = origins.shape[0]
    sorted_ = slot.shape[0] > 0
    one_dir = d32.shape[0] == 1     # the rays share one direction (see same_rows): row 0 only
    for i in range(n):
        k = slot[i] if sorted_ else i
        kd = 0 if one_dir else k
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
        o32[k, 0] = np.float32(ox - cx)
        o32[k, 1] = np.float32(oy - cy)
        o32[k, 2] = np.float32(oz - cz)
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
        kd = 0 if d32.shape[0] == 1 else i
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
        kd = 0 if d32.shape[0] == 1 else i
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
def _write_hit(i, hit, point, normal, dist, ox, oy, oz, dx, dy, dz, t, nx, ny, nz):
    """Row i of the outputs for a hit at ``o + t d``; the normal is flipped to face the ray."""
    if nx * dx + ny * dy + nz * dz > 0.0:
        nx, ny, nz = -nx, -ny, -nz
    hit[i] = True
    point[i, 0] = ox + t * dx
    point[i, 1] = oy + t * dy
    point[i, 2] = oz + t * dz
    normal[i, 0] = nx
    normal[i, 1] = ny
    normal[i, 2] = nz
    dist[i] = t


@jit
def _write_miss(i, hit, point, normal, dist):
    """Row i of the outputs for a miss: zeros, distance inf."""
    hit[i] = False
    point[i, 0] = 0.0
    point[i, 1] = 0.0
    point[i, 2] = 0.0
    normal[i, 0] = 0.0
    normal[i, 1] = 0.0
    normal[i, 2] = 0.0
    dist[i] = _INF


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
        b = min(max(int(x) if x == x else 0, 0), g - 1) * g + min(max(int(z) if z == z else 0, 0), g - 1)
        back += 1 if b < prev else 0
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
    for k in range(n):
        i = perm[k] if sorted_ else k
        p = prim[k]
        if valid[k] and p >= 0:
            kd = 0 if one_dir else k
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
            # a ray in the triangle's plane (den 0: a grazing edge hit) is on it at its origin
            t = h / den if den != 0.0 else 0.0
            t = min(max(t, 0.0), np.float64(tfar[k]))
            px = ox + t * dx
            pz = oz + t * dz
            if px >= box[0] and px < box[1] and pz >= box[2] and pz < box[3]:
                _write_hit(i, hit, point, normal, dist, origins[i, 0], origins[i, 1],
                           origins[i, 2], dx, dy, dz, t, nx, ny, nz)
            else:
                _write_miss(i, hit, point, normal, dist)
        else:
            _write_miss(i, hit, point, normal, dist)


@jit
def _slab(o, d, lo, hi, t0, t1):
    """Clip [t0, t1] to the slab lo <= o + t d <= hi."""
    if d > 0.0:
        ta = (lo - o) / d
        tb = (hi - o) / d
    elif d < 0.0:
        ta = (hi - o) / d
        tb = (lo - o) / d
    else:
        if o < lo or o > hi:
            return 1.0, 0.0
        return t0, t1
    return max(t0, ta), min(t1, tb)


@jit
def _plane(heights, i, k, upper):
    """Height at the cell corner and its slopes per cell unit (du, dw) of one triangle.

    ``upper`` False: triangle with u >= w (corners 00, 10, 11); True: w > u (00, 01, 11).
    """
    h00 = np.float64(heights[i, k])
    h11 = np.float64(heights[i + 1, k + 1])
    if upper:
        h01 = np.float64(heights[i, k + 1])
        return h00, h11 - h01, h01 - h00
    h10 = np.float64(heights[i + 1, k])
    return h00, h10 - h00, h11 - h10


@jit
def _dda_axis(i, g, u):
    """Grid walk along one axis: (step, t of the first cell boundary, t per cell) for a ray
    at grid coordinate ``g`` in cell ``i`` moving ``u`` cells per unit t."""
    if u > 0.0:
        return 1, (i + 1 - g) / u, 1.0 / u
    if u < 0.0:
        return -1, (i - g) / u, -1.0 / u
    return 0, _INF, _INF


@jit
def _hf_ray(heights, dxs, dzs, hmin, hmax, ox, oy, oz, dx, dy, dz, tmax):
    """One ray in heightfield-local metres (origin of the grid at 0).

    Returns (t, gu, gw) with t < 0 for a miss; gu, gw are the slopes of the hit triangle in
    height per metre along x and z.
    """
    nx = heights.shape[0] - 1          # cells along x
    nz = heights.shape[1] - 1
    # grid units
    gx = ox / dxs
    gz = oz / dzs
    ux = dx / dxs
    uz = dz / dzs
    t0, t1 = 0.0, tmax
    t0, t1 = _slab(gx, ux, 0.0, np.float64(nx), t0, t1)
    t0, t1 = _slab(gz, uz, 0.0, np.float64(nz), t0, t1)
    t0, t1 = _slab(oy, dy, hmin, hmax, t0, t1)
    if not (t0 <= t1):
        return -1.0, 0.0, 0.0
    # starting cell
    sx = gx + t0 * ux
    sz = gz + t0 * uz
    i = min(max(int(math.floor(sx)), 0), nx - 1)
    k = min(max(int(math.floor(sz)), 0), nz - 1)
    # t of the next x / z cell boundary, measured from the ray origin (no accumulated error)
    stx, tx, ddx = _dda_axis(i, gx, ux)
    stz, tz, ddz = _dda_axis(k, gz, uz)
    ta = t0
    # signed height above the surface at ta, evaluated in the first cell
    u = sx - i
    w = sz - k
    up = w > u
    h0, su, sw = _plane(heights, i, k, up)
    fa = (oy + ta * dy) - (h0 + su * u + sw * w)
    dsdt = ux - uz                     # d(u - w)/dt
    while True:
        tb = min(tx, tz, t1)
        # pieces of [ta, tb] on each side of the diagonal u == w
        s_a = (gx + ta * ux - i) - (gz + ta * uz - k)
        tsplit = tb
        if dsdt != 0.0:
            td = ta - s_a / dsdt
            if td > ta and td < tb:
                tsplit = td
        for piece in range(2):
            pa = ta if piece == 0 else tsplit
            pb = tsplit if piece == 0 else tb
            if piece == 1 and tsplit >= tb:
                break
            tm = 0.5 * (pa + pb)
            um = gx + tm * ux - i
            wm = gz + tm * uz - k
            up = wm > um
            h0, su, sw = _plane(heights, i, k, up)
            ub = gx + pb * ux - i
            wb = gz + pb * uz - k
            fb = (oy + pb * dy) - (h0 + su * ub + sw * wb)
            if fa == 0.0 or (fa > 0.0) != (fb > 0.0) or fb == 0.0:
                if fa == fb:
                    t = pa
                else:
                    t = pa + (pb - pa) * (fa / (fa - fb))
                if gx + t * ux >= nx or gz + t * uz >= nz:
                    return -1.0, 0.0, 0.0   # on the far border: outside, as in Embree
                return t, su / dxs, sw / dzs
            fa = fb
        if tb >= t1:
            return -1.0, 0.0, 0.0
        ta = tb
        if tx <= tz:
            i += stx
            tx += ddx
        else:
            k += stz
            tz += ddz
        if i < 0 or i >= nx or k < 0 or k >= nz:
            return -1.0, 0.0, 0.0


@jit
def _hf_vertical(heights, gx, gz, oy, up_ray, tmax):
    """A vertical ray: one cell, no walk (the common foot / crowd case).  Branch-light."""
    nx = heights.shape[0] - 1
    nz = heights.shape[1] - 1
    if not (gx >= 0.0 and gx < nx and gz >= 0.0 and gz < nz):     # half-open, as Embree
        return -1.0, 0.0, 0.0
    i = min(int(gx), nx - 1)
    k = min(int(gz), nz - 1)
    u = gx - i
    w = gz - k
    h00 = np.float64(heights[i, k])
    h10 = np.float64(heights[i + 1, k])
    h01 = np.float64(heights[i, k + 1])
    h11 = np.float64(heights[i + 1, k + 1])
    upper = w > u
    su = (h11 - h01) if upper else (h10 - h00)
    sw = (h01 - h00) if upper else (h11 - h10)
    dh = h00 + su * u + sw * w - oy
    t = dh if up_ray else -dh
    if t >= 0.0 and t <= tmax:
        return t, su, sw
    return -1.0, 0.0, 0.0


@jit
def hf_raycast(heights, grid, origins, dirs, maxd, hit, point, normal, dist):
    """Batched rays against a regular height grid (see the module docstring).

    ``grid`` = (x0, y0, z0, dx, dz, hmin, hmax): grid origin, cell size, height band.
    """
    x0 = grid[0]
    y0 = grid[1]
    z0 = grid[2]
    dxs = grid[3]
    dzs = grid[4]
    hmin = grid[5]
    hmax = grid[6]
    n = origins.shape[0]
    idx = 1.0 / dxs
    idz = 1.0 / dzs
    for i in range(n):
        ox = np.float64(origins[i, 0])
        oy = np.float64(origins[i, 1])
        oz = np.float64(origins[i, 2])
        dx = np.float64(dirs[i, 0])
        dy = np.float64(dirs[i, 1])
        dz = np.float64(dirs[i, 2])
        tmax = np.float64(pick(maxd, i))
        l2 = dx * dx + dy * dy + dz * dz
        if not (l2 > 1e-30):               # |d| <= 1e-15: a zero direction, as in ray_prep
            t, gu, gw = -1.0, 0.0, 0.0
        elif dx == 0.0 and dz == 0.0:
            dy = 1.0 if dy > 0.0 else -1.0
            t, gu, gw = _hf_vertical(heights, (ox - x0) * idx, (oz - z0) * idz, oy - y0,
                                     dy > 0.0, tmax)
            gu *= idx
            gw *= idz
        else:
            inv = 1.0 / math.sqrt(l2)
            dx *= inv
            dy *= inv
            dz *= inv
            t, gu, gw = _hf_ray(heights, dxs, dzs, hmin, hmax, ox - x0, oy - y0, oz - z0,
                                dx, dy, dz, tmax)
        if t >= 0.0:
            il = 1.0 / math.sqrt(gu * gu + 1.0 + gw * gw)
            nx = -gu * il
            ny = il
            nz = -gw * il
            _write_hit(i, hit, point, normal, dist, ox, oy, oz, dx, dy, dz, t, nx, ny, nz)
        else:
            _write_miss(i, hit, point, normal, dist)
