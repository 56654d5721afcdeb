"""Crowd frame kernels (njit only; ``meep_ik.crowd`` checks the tables' shapes first).

One frame of a :class:`~meep_ik.crowd.Crowd` runs, per chunk of ``CHUNK`` in-view characters,
every stage on chunk-sized scratch that stays in cache:

A. forward kinematics (float64) of the bones the legs read, ray 1 of each leg's contact;
B. ray 2 of each contact (back down along the ray-1 normal);
C. the contact (surface point, normal, influence), the two-bone inputs recentred on the
   hip, ``two_bone_batch``;
D. each bone's delta clamped to its limit, forward kinematics of the moved leg, the 1BSA
   inputs (its influence from the moved foot's hover over the same contact), the 1BSA batch;
E. the output pose: the animated pose copied, the written rotations put in.

The per-item arithmetic is that of ``contact_ray1`` / ``contact_ray2`` / ``contact_finish``
(``_kernels/one_bone.py``), the two-bone and 1BSA batch kernels themselves, and float64
forward kinematics with ``fk_sorted``'s operations, so a leg gets the bits the separate
batch calls give it.  A frame on a height grid is one call (``frame_serial`` /
``frame_parallel``, the rays by ``hf_raycast`` inside); on a mesh, the rays go through
Embree between ``stage_ab`` / ``stage_b`` / ``stage_cde`` calls made from Python.

The chunk's scratch is one tuple of arrays with a leading worker axis (``W`` workers; the
parallel driver gives worker ``w`` chunks ``w, w + W, ...``): preallocated by the caller,
reused every frame.
"""
import math
from collections import namedtuple

import numpy as np
from numba import prange

from ._jit import jit, jit_inline, jit_parallel
from ._llvm import flush_denormals, restore_fp_mode
from .heightfield import hf_raycast
from .one_bone import align_serial, ground_contact, hover_influence, ray1_item, ray2_item
from .quat import q_mul, q_rotate
from .two_bone import NON_FINITE, two_bone_batch

CHUNK = 256          # characters per chunk: ~0.2 MB of scratch per worker (L2-resident)

#: What the frame knows of the rig: the bones forward kinematics visits (``fk_bones``, each
#: after its parent; ``fk_parent``: the parent's place in that list, -1 for a root), each
#: leg's thigh / shin / foot as bone indices (``legs`` (L, 3)) and as places in the list
#: (``fk_legs``), which solvers each leg has, each foot's rest-pose up axis (float32,
#: bone-local) and rest world rotation, each foot's toe bone (``toes`` (L,), -1: none) and
#: the pelvis's children that are on no leg (``lean``: the upper body), the last two read by
#: the terrain adaptation only.
Rig = namedtuple("Rig", "fk_bones fk_parent legs fk_legs has2 has1 rest_axis rest_foot toes "
                        "lean")
#: One solver's per-leg parameters, each (m, L) float64.
Params = namedtuple("Params", "offset dmin dmax strength limit")
#: Per-leg results of the last frame, (m, L) (``point`` / ``normal`` (m, L, 3)).
Results = namedtuple("Results", "point normal hit inf2 w2 status written2 clamped inf1 w1 written1")
#: Scratch, every array with a leading worker axis and one row per leg slot of a chunk
#: (``fkp`` / ``fkr``: one row per character and forward-kinematics bone).  Float64: forward
#: kinematics, the rays (``r1*`` / ``r2*``: origin, direction, max distance, hit, point,
#: normal, distance) and the contact (``cs`` surface point, ``cn`` normal, ``climb`` the
#: length its window is normalised by, ``reach`` how far past the foot the rays look,
#: ``inf1`` a 1BSA-only leg's influence).  Float32: the two-bone batch (``tb_*``, inputs
#: recentred on the hip; ``tb_alr0`` / ``tb_blr0`` the rotations before it, for the limit)
#: and the 1BSA batch (``ob_*``).  Terrain adaptation (``_kernels/adaptation.py``): ``ad_h``
#: the ankle's height above the floor, ``ad_x`` its ground point, ``ad_new`` (one per
#: character) a character whose state starts this frame.
Scratch = namedtuple("Scratch", (
    "fkp fkr climb reach r1o r1d r1m r1hit r1pt r1n r1t r2o r2d r2m r2hit r2pt r2n r2t cs cn "
    "inf1 tb_a tb_b tb_c tb_t tb_agr tb_bgr tb_alr tb_blr tb_alr0 tb_blr0 tb_w tb_st "
    "ob_rot ob_par ob_axis ob_normal ob_w ob_limit ob_out ad_h ad_x ad_new"))

# error codes of ``check_frame`` (``meep_ik.crowd`` turns them into messages)
OK = 0
POSE = 1             # an animated bone the legs read is NaN / inf
ROOT_POSITION = 2
ROOT_ROTATION = 3    # NaN / inf, or not unit within 1e-3
OFFSET = 4
DISTANCE = 5
STRENGTH = 6
LIMIT = 7
AXIS = 8


@jit
def _norm4_64(x, y, z, w):
    """A float32 quaternion in float64 at unit length (zero: identity), as
    ``skeleton._normalised`` forms it."""
    x, y, z, w = np.float64(x), np.float64(y), np.float64(z), np.float64(w)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n > 0.0:
        return x / n, y / n, z / n, w / n
    return 0.0, 0.0, 0.0, 1.0


@jit_inline
def _fk_bone(ax, ay, az, aw, ox, oy, oz, qx, qy, qz, qw, lx, ly, lz):
    """One bone's float64 world transform from its parent's (rotation ``a``, position ``o``)
    and its float32 local one (rotation ``q``, used normalised, position ``l``), with
    ``fk_sorted``'s operations: world rotation ``a * q``, position ``o + a l a*``."""
    nx, ny, nz, nw = _norm4_64(qx, qy, qz, qw)
    wx, wy, wz, ww = q_mul(ax, ay, az, aw, nx, ny, nz, nw)
    x, y, z = q_rotate(ax, ay, az, aw, np.float64(lx), np.float64(ly), np.float64(lz))
    return wx, wy, wz, ww, ox + x, oy + y, oz + z


@jit_inline
def leg_fk(pax, pay, paz, paw, ox, oy, oz, qax, qay, qaz, qaw, qbx, qby, qbz, qbw, bx, by, bz,
           cx, cy, cz):
    """A leg after its thigh A and shin B got new local rotations ``qa`` / ``qb`` (float32,
    used normalised): the shin's world rotation and the knee and foot positions (float64),
    from A's parent world rotation ``pa``, A's world position ``o`` and the float32 local
    positions ``b`` of B and ``c`` of the foot."""
    qx, qy, qz, qw = _norm4_64(qax, qay, qaz, qaw)
    ax, ay, az, aw = q_mul(pax, pay, paz, paw, qx, qy, qz, qw)          # A world
    bwx, bwy, bwz, bww, kx, ky, kz = _fk_bone(ax, ay, az, aw, ox, oy, oz, qbx, qby, qbz, qbw,
                                              bx, by, bz)                # B world, knee
    x, y, z = q_rotate(bwx, bwy, bwz, bww, np.float64(cx), np.float64(cy), np.float64(cz))
    return bwx, bwy, bwz, bww, kx, ky, kz, kx + x, ky + y, kz + z


@jit
def _unit_root(x, y, z, w):
    """A root rotation at unit length: as given when its squared norm is within 1e-14 of 1
    (a normalised float64 quaternion: the ECS's), else divided by its norm."""
    n2 = x * x + y * y + z * z + w * w
    if abs(n2 - 1.0) <= 1e-14:
        return x, y, z, w
    n = math.sqrt(n2)
    return x / n, y / n, z / n, w / n


@jit
def _used32(x, y, z, w):
    """A float32 rotation as the solvers use it: unit (``|q|^2`` within 1e-6 of 1) as it
    is, otherwise normalised in float64 (zero: identity).  (Scalars in and out: a helper
    taking an array pays a reference-count round trip per call.)"""
    n2 = x * x + y * y + z * z + w * w
    if abs(n2 - np.float32(1.0)) <= np.float32(1e-6):
        return x, y, z, w
    a, b, c, d = _norm4_64(x, y, z, w)
    return np.float32(a), np.float32(b), np.float32(c), np.float32(d)


@jit
def _check_params(offset, lo, hi, strength, limit):
    """OK, or the code of the first bad parameter of one solver's leg."""
    if not math.isfinite(offset):
        return OFFSET
    if not (lo >= 0.0 and hi >= lo and hi < math.inf):
        return DISTANCE
    if not (strength >= 0.0 and strength <= 1.0):
        return STRENGTH
    if not (limit >= 0.0 and limit < math.inf):
        return LIMIT
    return OK


@jit
def check_frame(in_view, count, lp, lr, root_p, root_r, rig, p2, p1, axis, default_axis,
                active):
    """Compact the in-view characters into ``active`` and check what the frame reads.

    Returns ``(n_active, code, character, where, solver)``: ``code`` OK, or the first
    problem (lowest character, then the order of the checks) with the bone (POSE) or leg it
    is on and the solver (0: 2BIK, 1: 1BSA) of a parameter.  Nothing is written but
    ``active``.
    """
    off2_, lo2_, hi2_, st2_, lim2_ = p2
    off1_, lo1_, hi1_, st1_, lim1_ = p1
    na = 0
    fk_bones, has2, has1 = rig.fk_bones, rig.has2, rig.has1
    L = rig.legs.shape[0]
    for i in range(count):
        if not in_view[i]:
            continue
        for j in range(fk_bones.shape[0]):
            b = fk_bones[j]
            ok = True
            for c in range(3):
                ok &= math.isfinite(lp[i, b, c])
            for c in range(4):
                ok &= math.isfinite(lr[i, b, c])
            if not ok:
                return na, POSE, i, b, 0
        ok = True
        for c in range(3):
            ok &= math.isfinite(root_p[i, c])
        if not ok:
            return na, ROOT_POSITION, i, 0, 0
        n2 = 0.0
        for c in range(4):
            n2 += root_r[i, c] * root_r[i, c]
        if not abs(math.sqrt(n2) - 1.0) <= 1e-3:
            return na, ROOT_ROTATION, i, 0, 0
        for leg in range(L):
            if has2[leg]:
                code = _check_params(off2_[i, leg], lo2_[i, leg], hi2_[i, leg],
                                     st2_[i, leg], lim2_[i, leg])
                if code != OK:
                    return na, code, i, leg, 0
            if has1[leg]:
                code = _check_params(off1_[i, leg], lo1_[i, leg], hi1_[i, leg],
                                     st1_[i, leg], lim1_[i, leg])
                if code != OK:
                    return na, code, i, leg, 1
                if not default_axis[i, leg]:
                    a2 = 0.0
                    fin = True
                    for c in range(3):
                        fin &= math.isfinite(axis[i, leg, c])
                        a2 += np.float64(axis[i, leg, c]) * np.float64(axis[i, leg, c])
                    if not (fin and a2 > 1e-24):
                        return na, AXIS, i, leg, 1
        active[na] = i
        na += 1
    return na, OK, 0, 0, 0


@jit
def stage_fk(k0, k1, w, active, lp, lr, root_p, root_r, rig, sc):
    """Forward kinematics (``fk_sorted``'s float64 operations: world = parent * local) of the
    rig's FK bones for active characters ``k0:k1`` into ``sc.fkp`` / ``sc.fkr`` (rows from 0)."""
    fkp, fkr = sc.fkp[w], sc.fkr[w]
    fk_bones, fk_parent = rig.fk_bones, rig.fk_parent
    K = fk_bones.shape[0]
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        rx, ry, rz, rw = _unit_root(root_r[i, 0], root_r[i, 1], root_r[i, 2], root_r[i, 3])
        px, py, pz = root_p[i, 0], root_p[i, 1], root_p[i, 2]
        for j in range(K):
            b = fk_bones[j]
            par = fk_parent[j]
            if par < 0:
                ax, ay, az, aw = rx, ry, rz, rw
                ox, oy, oz = px, py, pz
            else:
                ax, ay, az, aw = fkr[kk, par, 0], fkr[kk, par, 1], fkr[kk, par, 2], fkr[kk, par, 3]
                ox, oy, oz = fkp[kk, par, 0], fkp[kk, par, 1], fkp[kk, par, 2]
            (fkr[kk, j, 0], fkr[kk, j, 1], fkr[kk, j, 2], fkr[kk, j, 3], fkp[kk, j, 0],
             fkp[kk, j, 1], fkp[kk, j, 2]) = _fk_bone(
                ax, ay, az, aw, ox, oy, oz, lr[i, b, 0], lr[i, b, 1], lr[i, b, 2], lr[i, b, 3],
                lp[i, b, 0], lp[i, b, 1], lp[i, b, 2])


@jit
def stage_a(k0, k1, w, active, rig, p2, p1, up, sc):
    """Ray 1 of each leg's contact for active characters ``k0:k1``, after ``stage_fk``."""
    off2_, lo2_, hi2_, st2_, lim2_ = p2
    off1_, lo1_, hi1_, st1_, lim1_ = p1
    fkp = sc.fkp[w]
    climb, reach, o1, d1, m1 = sc.climb[w], sc.reach[w], sc.r1o[w], sc.r1d[w], sc.r1m[w]
    fk_legs, has2 = rig.fk_legs, rig.has2
    L = rig.legs.shape[0]
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        for leg in range(L):
            s = kk * L + leg
            ja, jb, jc = fk_legs[leg, 0], fk_legs[leg, 1], fk_legs[leg, 2]
            bx, by, bz = fkp[kk, jb, 0], fkp[kk, jb, 1], fkp[kk, jb, 2]
            cx, cy, cz = fkp[kk, jc, 0], fkp[kk, jc, 1], fkp[kk, jc, 2]
            ex, ey, ez = cx - bx, cy - by, cz - bz
            lbc = math.sqrt(ex * ex + ey * ey + ez * ez)
            if has2[leg]:
                # a two-bone leg's contact: from the hip, normalised by the whole limb
                tx, ty, tz = fkp[kk, ja, 0], fkp[kk, ja, 1], fkp[kk, ja, 2]
                ex, ey, ez = bx - tx, by - ty, bz - tz
                limb = math.sqrt(ex * ex + ey * ey + ez * ez) + lbc
                dmax, off = hi2_[i, leg], off2_[i, leg]
            else:
                # a foot with 1BSA only: from its parent, normalised by that bone
                tx, ty, tz = bx, by, bz
                limb = lbc
                dmax, off = hi1_[i, leg], off1_[i, leg]
            limb = limb if limb > 1e-6 else 1.0
            climb[s] = limb
            r = max(dmax, 1.0) * limb + abs(off)
            reach[s] = r
            # ray 1: from the top of the chain toward the foot
            o1[s, 0], o1[s, 1], o1[s, 2] = tx, ty, tz
            d1[s, 0], d1[s, 1], d1[s, 2], m1[s] = ray1_item(tx, ty, tz, cx, cy, cz, r, up[0],
                                                            up[1], up[2])


@jit
def stage_b(k0, k1, w, rig, up, sc):
    """Ray 2 of each contact: back down the ray-1 normal from above the foot."""
    fkp = sc.fkp[w]
    climb, reach = sc.climb[w], sc.reach[w]
    h1, p1, n1 = sc.r1hit[w], sc.r1pt[w], sc.r1n[w]
    o2, d2, m2 = sc.r2o[w], sc.r2d[w], sc.r2m[w]
    fk_legs = rig.fk_legs
    L = fk_legs.shape[0]
    ux, uy, uz = up[0], up[1], up[2]
    for kk in range(k1 - k0):
        for leg in range(L):
            s = kk * L + leg
            jc = fk_legs[leg, 2]
            cx, cy, cz = fkp[kk, jc, 0], fkp[kk, jc, 1], fkp[kk, jc, 2]
            if ground_contact(h1, n1, s, ux, uy, uz):
                nx, ny, nz = n1[s, 0], n1[s, 1], n1[s, 2]
                o2[s, 0], o2[s, 1], o2[s, 2], m2[s] = ray2_item(
                    cx, cy, cz, p1[s, 0], p1[s, 1], p1[s, 2], nx, ny, nz, climb[s], reach[s])
                d2[s, 0], d2[s, 1], d2[s, 2] = -nx, -ny, -nz
            else:
                o2[s, 0], o2[s, 1], o2[s, 2] = cx, cy, cz
                d2[s, 0], d2[s, 1], d2[s, 2] = 0.0, 0.0, 0.0
                m2[s] = 0.0


@jit
def _clamp_delta(ox, oy, oz, ow, nx, ny, nz, nw, limit):
    """``new`` limited to ``limit`` radians from ``old``: the shortest-path delta
    ``d = old^-1 new`` cut to the limit about its own axis (float32 in and out, float64
    math); returns (x, y, z, w, clamped)."""
    a, b, c, d = np.float64(ox), np.float64(oy), np.float64(oz), np.float64(ow)
    dx, dy, dz, dw = q_mul(-a, -b, -c, d, np.float64(nx), np.float64(ny), np.float64(nz),
                           np.float64(nw))
    if dw < 0.0:
        dx, dy, dz, dw = -dx, -dy, -dz, -dw
    if not limit < math.pi:            # the delta's angle is at most pi
        return nx, ny, nz, nw, False
    s = math.sqrt(dx * dx + dy * dy + dz * dz)
    # angle 2 atan2(s, dw) > limit  <=>  dw < cos(limit / 2) |d|  (dw >= 0, limit < pi)
    half = 0.5 * limit
    ch = math.cos(half)
    if not dw < ch * math.sqrt(s * s + dw * dw):
        return nx, ny, nz, nw, False
    sh = math.sin(half)
    qx, qy, qz, qw = q_mul(a, b, c, d, dx / s * sh, dy / s * sh, dz / s * sh, ch)
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    return (np.float32(qx / n), np.float32(qy / n), np.float32(qz / n), np.float32(qw / n),
            True)


@jit
def _default_axis(rx, ry, rz, rw, fx, fy, fz, fw, ax, ay, az, ux, uy, uz):
    """The default 1BSA axis: the foot's bone-local direction that points world-up in the
    rest pose as the root rotation ``r`` places it; the rig's rest axis ``a`` while ``r``
    keeps model up on world up (within 1e-9).  ``f``: the foot's rest world rotation."""
    n = math.sqrt(rx * rx + ry * ry + rz * rz + rw * rw)
    rx, ry, rz, rw = rx / n, ry / n, rz / n, rw / n
    mx, my, mz = q_rotate(-rx, -ry, -rz, rw, ux, uy, uz)          # model up
    if max(abs(mx - ux), abs(my - uy), abs(mz - uz)) > 1e-9:
        fx, fy, fz, fw = _norm4_64(fx, fy, fz, fw)
        x, y, z = q_rotate(-fx, -fy, -fz, fw, mx, my, mz)
        ln = math.sqrt(x * x + y * y + z * z)
        return np.float32(x / ln), np.float32(y / ln), np.float32(z / ln)
    return ax, ay, az


@jit
def stage_c(k0, k1, w, active, lr, rig, p1, p2, up, eps, soften, sc, res):
    """The contacts (contact_finish) and the two-bone batch for active characters ``k0:k1``."""
    off2_, lo2_, hi2_, st2_, lim2_ = p2
    off1_, lo1_, hi1_, st1_, lim1_ = p1
    fkp = sc.fkp[w]
    climb, inf1 = sc.climb[w], sc.inf1[w]
    h1, q1, n1 = sc.r1hit[w], sc.r1pt[w], sc.r1n[w]
    h2, q2, n2 = sc.r2hit[w], sc.r2pt[w], sc.r2n[w]
    cs, cn = sc.cs[w], sc.cn[w]
    t32, w2 = sc.tb_t[w], sc.tb_w[w]
    legs, fk_legs, has2 = rig.legs, rig.fk_legs, rig.has2
    L = legs.shape[0]
    ux, uy, uz = up[0], up[1], up[2]
    f32 = np.float32
    # C: contacts (contact_finish) and the two-bone inputs, recentred on the hip so a
    # character far from the origin is solved as precisely as one at it
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        for leg in range(L):
            s = kk * L + leg
            jc = fk_legs[leg, 2]
            cx, cy, cz = fkp[kk, jc, 0], fkp[kk, jc, 1], fkp[kk, jc, 2]
            hit = ground_contact(h1, n1, s, ux, uy, uz)
            if not hit:
                sx, sy, sz, nx, ny, nz = cx, cy, cz, ux, uy, uz
                off = 0.0
                infl = 0.0
            else:
                if ground_contact(h2, n2, s, ux, uy, uz):
                    sx, sy, sz = q2[s, 0], q2[s, 1], q2[s, 2]
                    nx, ny, nz = n2[s, 0], n2[s, 1], n2[s, 2]
                else:
                    sx, sy, sz = q1[s, 0], q1[s, 1], q1[s, 2]
                    nx, ny, nz = n1[s, 0], n1[s, 1], n1[s, 2]
                if has2[leg]:
                    off, lo, hi = off2_[i, leg], lo2_[i, leg], hi2_[i, leg]
                else:
                    off, lo, hi = off1_[i, leg], lo1_[i, leg], hi1_[i, leg]
                infl = hover_influence(cx, cy, cz, sx, sy, sz, nx, ny, nz, off, climb[s], lo,
                                        hi)
            cs[s, 0], cs[s, 1], cs[s, 2] = sx, sy, sz
            cn[s, 0], cn[s, 1], cn[s, 2] = nx, ny, nz
            res.hit[i, leg] = hit
            tx, ty, tz = sx + off * nx, sy + off * ny, sz + off * nz
            res.point[i, leg, 0], res.point[i, leg, 1], res.point[i, leg, 2] = tx, ty, tz
            res.normal[i, leg, 0], res.normal[i, leg, 1], res.normal[i, leg, 2] = nx, ny, nz
            inf1[s] = infl
            res.inf2[i, leg] = infl
            ja, jb = fk_legs[leg, 0], fk_legs[leg, 1]
            ax_, ay_, az_ = fkp[kk, ja, 0], fkp[kk, ja, 1], fkp[kk, ja, 2]
            bx, by, bz = fkp[kk, jb, 0], fkp[kk, jb, 1], fkp[kk, jb, 2]
            e1x, e1y, e1z = bx - ax_, by - ay_, bz - az_
            e2x, e2y, e2z = cx - bx, cy - by, cz - bz
            limb = (math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
                    + math.sqrt(e2x * e2x + e2y * e2y + e2z * e2z))
            ok = 1.0 if limb > 1e-6 else 0.0
            w2[s] = f32(st2_[i, leg] * infl * ok) if has2[leg] else f32(0.0)
            t32[s, 0], t32[s, 1], t32[s, 2] = f32(tx - ax_), f32(ty - ay_), f32(tz - az_)
    stage_two_bone(k0, k1, w, active, lr, rig, lim2_, eps, soften, sc, res)


@jit
def stage_two_bone(k0, k1, w, active, lr, rig, limit, eps, soften, sc, res):
    """The two-bone batch of active characters ``k0:k1``, each leg recentred on its hip A
    (``tb_t`` / ``tb_w``, its target and weight, written before): the bones from forward
    kinematics, the animated local rotations (kept in ``tb_alr0`` / ``tb_blr0``); then each
    bone's change clamped to the leg's ``limit`` (m, L) and the two-bone results: written
    where the contact hit, the weight is > 0 and the solve was finite."""
    fkp, fkr = sc.fkp[w], sc.fkr[w]
    a32, b32, c32, t32 = sc.tb_a[w], sc.tb_b[w], sc.tb_c[w], sc.tb_t[w]
    agr, bgr, alr, blr = sc.tb_agr[w], sc.tb_bgr[w], sc.tb_alr[w], sc.tb_blr[w]
    alr0, blr0, w2, st = sc.tb_alr0[w], sc.tb_blr0[w], sc.tb_w[w], sc.tb_st[w]
    legs, fk_legs = rig.legs, rig.fk_legs
    L = legs.shape[0]
    n = (k1 - k0) * L
    f32 = np.float32
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        for leg in range(L):
            s = kk * L + leg
            ja, jb, jc = fk_legs[leg, 0], fk_legs[leg, 1], fk_legs[leg, 2]
            ax, ay, az = fkp[kk, ja, 0], fkp[kk, ja, 1], fkp[kk, ja, 2]
            a32[s, 0], a32[s, 1], a32[s, 2] = f32(0.0), f32(0.0), f32(0.0)
            b32[s, 0], b32[s, 1], b32[s, 2] = (f32(fkp[kk, jb, 0] - ax), f32(fkp[kk, jb, 1] - ay),
                                               f32(fkp[kk, jb, 2] - az))
            c32[s, 0], c32[s, 1], c32[s, 2] = (f32(fkp[kk, jc, 0] - ax), f32(fkp[kk, jc, 1] - ay),
                                               f32(fkp[kk, jc, 2] - az))
            for c in range(4):
                agr[s, c] = f32(fkr[kk, ja, c])
                bgr[s, c] = f32(fkr[kk, jb, c])
            a = legs[leg, 0]
            qa = _used32(lr[i, a, 0], lr[i, a, 1], lr[i, a, 2], lr[i, a, 3])
            b = legs[leg, 1]
            qb = _used32(lr[i, b, 0], lr[i, b, 1], lr[i, b, 2], lr[i, b, 3])
            for c in range(4):
                alr0[s, c] = qa[c]
                alr[s, c] = qa[c]
                blr0[s, c] = qb[c]
                blr[s, c] = qb[c]
    two_bone_batch(a32[:n], b32[:n], c32[:n], t32[:n], a32[:n], False, eps, soften, w2[:n],
                   agr[:n], bgr[:n], alr[:n], blr[:n], st[:n], None)
    has2 = rig.has2
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        for leg in range(L):
            if not has2[leg]:
                continue
            s = kk * L + leg
            lim2 = limit[i, leg]
            x0, y0, z0, q0, ca = _clamp_delta(alr0[s, 0], alr0[s, 1], alr0[s, 2], alr0[s, 3],
                                              alr[s, 0], alr[s, 1], alr[s, 2], alr[s, 3], lim2)
            x1, y1, z1, q1_, cb = _clamp_delta(blr0[s, 0], blr0[s, 1], blr0[s, 2],
                                               blr0[s, 3], blr[s, 0], blr[s, 1], blr[s, 2],
                                               blr[s, 3], lim2)
            alr[s, 0], alr[s, 1], alr[s, 2], alr[s, 3] = x0, y0, z0, q0
            blr[s, 0], blr[s, 1], blr[s, 2], blr[s, 3] = x1, y1, z1, q1_
            wrote = res.hit[i, leg] and w2[s] > 0.0 and (st[s] & NON_FINITE) == 0
            res.w2[i, leg] = w2[s]
            res.status[i, leg] = st[s]
            res.written2[i, leg] = wrote
            res.clamped[i, leg] = (ca or cb) and wrote


@jit
def stage_d(k0, k1, w, active, lp, lr, root_r, rig, p1, p2, axis, default_axis, up, sc, res):
    """Forward kinematics of each moved leg (limited in ``stage_two_bone``) and the 1BSA
    batch (its influence from the moved foot's hover over the leg's contact) for active
    characters ``k0:k1``."""
    off2_, lo2_, hi2_, st2_, lim2_ = p2
    off1_, lo1_, hi1_, st1_, lim1_ = p1
    fkp, fkr = sc.fkp[w], sc.fkr[w]
    inf1, cs, cn = sc.inf1[w], sc.cs[w], sc.cn[w]
    alr, blr = sc.tb_alr[w], sc.tb_blr[w]
    rot, par, ax1, nr = sc.ob_rot[w], sc.ob_par[w], sc.ob_axis[w], sc.ob_normal[w]
    w1, lim, out = sc.ob_w[w], sc.ob_limit[w], sc.ob_out[w]
    legs, fk_legs, has2, has1 = rig.legs, rig.fk_legs, rig.has2, rig.has1
    fk_parent, rest_axis, rest_foot = rig.fk_parent, rig.rest_axis, rig.rest_foot
    L = legs.shape[0]
    n = (k1 - k0) * L
    f32 = np.float32
    # D: forward kinematics of the moved leg, the 1BSA inputs
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        for leg in range(L):
            s = kk * L + leg
            ja, jb, jc = fk_legs[leg, 0], fk_legs[leg, 1], fk_legs[leg, 2]
            wrote = has2[leg] and res.written2[i, leg]
            if not has1[leg]:
                continue
            # the shin's world rotation and the knee / foot positions after the two-bone write
            if wrote:
                pa = fk_parent[ja]
                if pa < 0:
                    ax_, ay_, az_, aw_ = _unit_root(root_r[i, 0], root_r[i, 1], root_r[i, 2],
                                                    root_r[i, 3])
                else:
                    ax_, ay_, az_, aw_ = (fkr[kk, pa, 0], fkr[kk, pa, 1], fkr[kk, pa, 2],
                                          fkr[kk, pa, 3])
                b, c = legs[leg, 1], legs[leg, 2]
                bwx, bwy, bwz, bww, kx, ky, kz, fx, fy, fz = leg_fk(
                    ax_, ay_, az_, aw_, fkp[kk, ja, 0], fkp[kk, ja, 1], fkp[kk, ja, 2],
                    alr[s, 0], alr[s, 1], alr[s, 2], alr[s, 3], blr[s, 0], blr[s, 1], blr[s, 2],
                    blr[s, 3], lp[i, b, 0], lp[i, b, 1], lp[i, b, 2], lp[i, c, 0], lp[i, c, 1],
                    lp[i, c, 2])
            else:
                kx, ky, kz = fkp[kk, jb, 0], fkp[kk, jb, 1], fkp[kk, jb, 2]
                bwx, bwy, bwz, bww = fkr[kk, jb, 0], fkr[kk, jb, 1], fkr[kk, jb, 2], fkr[kk, jb, 3]
                fx, fy, fz = fkp[kk, jc, 0], fkp[kk, jc, 1], fkp[kk, jc, 2]
            ex, ey, ez = fx - kx, fy - ky, fz - kz
            length = math.sqrt(ex * ex + ey * ey + ez * ez)
            ok = length > 1e-6
            if has2[leg]:
                # the foot's own hover over the leg's contact, normalised by its bone
                if res.hit[i, leg]:
                    infl = hover_influence(fx, fy, fz, cs[s, 0], cs[s, 1], cs[s, 2], cn[s, 0],
                                            cn[s, 1], cn[s, 2], off1_[i, leg],
                                            length if ok else 1.0, lo1_[i, leg],
                                            hi1_[i, leg])
                else:
                    infl = 0.0
            else:
                infl = inf1[s]
            res.inf1[i, leg] = infl
            strength = f32(st1_[i, leg] * (1.0 if ok else 0.0))
            w1[s] = strength * f32(infl)
            lim[s] = f32(min(lim1_[i, leg], np.pi))
            c = legs[leg, 2]
            q = _used32(lr[i, c, 0], lr[i, c, 1], lr[i, c, 2], lr[i, c, 3])
            for cc in range(4):
                rot[s, cc] = q[cc]
            par[s, 0], par[s, 1], par[s, 2], par[s, 3] = f32(bwx), f32(bwy), f32(bwz), f32(bww)
            nr[s, 0], nr[s, 1], nr[s, 2] = f32(cn[s, 0]), f32(cn[s, 1]), f32(cn[s, 2])
            if default_axis[i, leg]:
                ax1[s, 0], ax1[s, 1], ax1[s, 2] = _default_axis(
                    root_r[i, 0], root_r[i, 1], root_r[i, 2], root_r[i, 3], rest_foot[leg, 0],
                    rest_foot[leg, 1], rest_foot[leg, 2], rest_foot[leg, 3], rest_axis[leg, 0],
                    rest_axis[leg, 1], rest_axis[leg, 2], up[0], up[1], up[2])
            else:
                ax1[s, 0], ax1[s, 1], ax1[s, 2] = axis[i, leg, 0], axis[i, leg, 1], axis[i, leg, 2]
    for leg in range(L):
        if has1[leg]:
            align_serial(rot[:n], par[:n], ax1[:n], nr[:n], w1[:n], lim[:n], out[:n], False)
            break


@jit
def stage_e(k0, k1, w, active, lp, lr, rig, sc, pose_p, pose_r, res):
    """The output pose of active characters ``k0:k1``: animated, with the written rotations."""
    alr, blr, w1, out = sc.tb_alr[w], sc.tb_blr[w], sc.ob_w[w], sc.ob_out[w]
    legs, has2, has1 = rig.legs, rig.has2, rig.has1
    L = legs.shape[0]
    # E: the output pose, animated + the written rotations
    nb = lp.shape[1]
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        for b in range(nb):
            for c in range(3):
                pose_p[i, b, c] = lp[i, b, c]
            for c in range(4):
                pose_r[i, b, c] = lr[i, b, c]
        for leg in range(L):
            s = kk * L + leg
            if has2[leg] and res.written2[i, leg]:
                for c in range(4):
                    pose_r[i, legs[leg, 0], c] = alr[s, c]
                    pose_r[i, legs[leg, 1], c] = blr[s, c]
            if has1[leg]:
                wrote = res.hit[i, leg] and w1[s] > 0.0
                res.w1[i, leg] = w1[s]
                res.written1[i, leg] = wrote
                if wrote:
                    for c in range(4):
                        pose_r[i, legs[leg, 2], c] = out[s, c]


@jit
def _chunk_hf(k0, k1, w, heights, grid, active, lp, lr, root_p, root_r, rig, p2, p1, axis,
              default_axis, up, eps, soften, sc, pose_p, pose_r, res):
    """One chunk on a height grid: every stage, the rays by ``hf_raycast``."""
    n = (k1 - k0) * rig.legs.shape[0]
    stage_fk(k0, k1, w, active, lp, lr, root_p, root_r, rig, sc)
    stage_a(k0, k1, w, active, rig, p2, p1, up, sc)
    hf_raycast(heights, grid, sc.r1o[w][:n], sc.r1d[w][:n], sc.r1m[w][:n], sc.r1hit[w][:n],
               sc.r1pt[w][:n], sc.r1n[w][:n], sc.r1t[w][:n])
    stage_b(k0, k1, w, rig, up, sc)
    hf_raycast(heights, grid, sc.r2o[w][:n], sc.r2d[w][:n], sc.r2m[w][:n], sc.r2hit[w][:n],
               sc.r2pt[w][:n], sc.r2n[w][:n], sc.r2t[w][:n])
    stage_c(k0, k1, w, active, lr, rig, p1, p2, up, eps, soften, sc, res)
    stage_d(k0, k1, w, active, lp, lr, root_r, rig, p1, p2, axis, default_axis, up, sc, res)
    stage_e(k0, k1, w, active, lp, lr, rig, sc, pose_p, pose_r, res)


@jit
def frame_serial(na, heights, grid, active, lp, lr, root_p, root_r, rig, p2, p1, axis,
                 default_axis, up, eps, soften, sc, pose_p, pose_r, res):
    """A whole frame on a height grid, chunk after chunk on one thread."""
    for k0 in range(0, na, CHUNK):
        _chunk_hf(k0, min(na, k0 + CHUNK), 0, heights, grid, active, lp, lr, root_p, root_r,
                  rig, p2, p1, axis, default_axis, up, eps, soften, sc, pose_p, pose_r, res)


@jit_parallel
def frame_parallel(na, heights, grid, active, lp, lr, root_p, root_r, rig, p2, p1, axis,
                   default_axis, up, eps, soften, sc, pose_p, pose_r, res):
    """``frame_serial`` with worker ``w`` taking chunks ``w, w + W, ...`` on its own scratch,
    every worker in the caller's floating-point mode: the same bits as serial."""
    nw = sc.fkp.shape[0]
    nchunks = (na + CHUNK - 1) // CHUNK
    mode = flush_denormals()            # (reads the caller's mode; put back at once)
    restore_fp_mode(mode)
    for w in prange(nw):
        own = flush_denormals()
        restore_fp_mode(mode)
        for c in range(w, nchunks, nw):
            k0 = c * CHUNK
            _chunk_hf(k0, min(na, k0 + CHUNK), w, heights, grid, active, lp, lr, root_p,
                      root_r, rig, p2, p1, axis, default_axis, up, eps, soften, sc, pose_p,
                      pose_r, res)
        restore_fp_mode(own)
