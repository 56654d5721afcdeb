"""Terrain-adaptation stages of the crowd frame (njit only; ``docs/adaptation.md`` is the spec).

Per chunk of in-view characters, on the crowd frame's scratch (``crowd.Scratch``):

FK. ``crowd.stage_fk``: float64 forward kinematics of the animated pose;
A. per leg: the ankle's height ``h`` above the character's floor (the plane through its root
   position, normal up), foot-plant detection and the lock weight, the ankle's ground point
   (pulled sideways to the lock point by the lock weight), one vertical ray there (and one
   under the toe, moved alike);
C. per leg the target ankle: straight above that ground point at ``(h + offset) / (n . up)``
   (the animated height above the floor, measured along the ground normal ``n``: the
   ankle's, or with the toe's contact the heel-to-toe chord along the foot); per character
   the hip drop (a critically damped follower of the most any placed foot goes down, pushed
   lower where a target is out of reach, >= 0, rate-limited); the knee damped beyond the
   animation's extension; ``two_bone_batch`` from the lowered hips;
D. each bone's change clamped to its limit, forward kinematics of the moved leg, the foot:
   its animated world rotation tilted from up to the ground normal (rate-limited), or Meep's
   1BSA axis alignment, or left alone;
E. ``crowd.stage_e``, then the upper body leaned into the slope (optional) and the pelvis's
   local position lowered by the hip drop.

State that lives from frame to frame is one ``State`` tuple of per-character arrays
(``meep_ik.crowd`` keeps it in its tables).
"""
import math
from collections import namedtuple

import numpy as np
from numba import prange

from ._jit import jit, jit_parallel
from ._llvm import flush_denormals, restore_fp_mode
from .crowd import CHUNK, _clamp_delta, _default_axis, _unit_root, _used32, leg_fk, stage_fk
from .crowd import stage_two_bone
from .crowd import stage_e as crowd_stage_e
from .heightfield import hf_raycast
from .one_bone import align_serial, ground_contact
from .quat import q_from_unit_vectors, q_mul, q_rotate

#: Options, scalars.  ``hips``: lower the pelvis; ``hip_speed`` (m/s) its most change per
#: second, ``hip_tau`` (s) the time constant of its critically damped follower; ``lock``: 0 off, 1 plants detected
#: from the animation, 2 plants from ``State.channel``; ``plant_height`` / ``plant_speed``:
#: a foot plants when its ankle is at most that high above its lowest height so far and
#: moves slower than that (horizontally), ``release_height`` / ``release_speed`` the
#: thresholds that release it (hysteresis); ``lock_blend`` (s): the lock weight's ramp
#: time; ``feet``: 0 the foot's local rotation untouched, 1 ground-relative tilt, 2 Meep's
#: axis-to-normal (1BSA); ``foot_rate`` (rad/s): the most the tilt changes per second;
#: ``soften``: the knee's damping zone, as a fraction of the leg's reach; ``toes``: a
#: second contact under each foot's toe (``Rig.toes``), the foot's ground from both;
#: ``lean``: the fraction of the ground's slope the upper body (``Rig.lean``) leans into
#: (0: none), turning at most ``foot_rate``; ``dt``: seconds since the last frame (0: a cut,
#: every state starts again); ``pelvis``: the place in the FK bone list of the bone the hip
#: drop moves (-1: none, no hip drop).
Opts = namedtuple("Opts", "hips hip_speed hip_tau lock plant_height plant_speed release_height "
                          "release_speed lock_blend feet foot_rate soften toes lean dt pelvis")
#: Per character (m,) / per character and leg (m, L): ``valid`` the state continues from the
#: last frame; ``drop`` the hip drop (m, along -up) and ``rate`` its velocity (m/s); ``prev``
#: the animated ankle last frame (world, (m, L, 3)); ``low`` its lowest height above the
#: floor so far; ``planted`` the plant detector's state; ``lock`` the locked ankle position ((m, L, 3) world); ``lockw``
#: the lock weight in [0, 1]; ``tilt`` the foot tilt last frame ((m, L, 4)); ``channel``
#: the caller's plant channels (``lock`` 2); ``lean`` the upper body's lean last frame
#: ((m, 4)).
State = namedtuple("State", "valid drop rate prev low planted lock lockw tilt channel lean")

_MIN_COS = 0.2       # ground steeper than ~78 degrees is measured as if it were that steep


UNUSED_WINDOW = 1   # a distance window set: the adapted frame has none
UNUSED_OFFSET = 2   # a 1BSA offset other than its leg's 2BIK offset: the leg's is used


@jit
def unused_settings(in_view, count, rig, p2, p1, dmin0, dmax0):
    """The first setting of an in-view character that the adapted frame would not read:
    ``(code, character, leg, solver)`` (code 0: none; solver 0: 2BIK, 1: 1BSA)."""
    has2, has1 = rig.has2, rig.has1
    lo2, hi2, off2 = p2.dmin, p2.dmax, p2.offset
    lo1, hi1, off1 = p1.dmin, p1.dmax, p1.offset
    L = has2.shape[0]
    for i in range(count):
        if not in_view[i]:
            continue
        for leg in range(L):
            if has2[leg] and (lo2[i, leg] != dmin0 or hi2[i, leg] != dmax0):
                return UNUSED_WINDOW, i, leg, 0
            if has1[leg] and (lo1[i, leg] != dmin0 or hi1[i, leg] != dmax0):
                return UNUSED_WINDOW, i, leg, 1
            if has2[leg] and has1[leg] and off1[i, leg] != off2[i, leg]:
                return UNUSED_OFFSET, i, leg, 1
    return 0, 0, 0, 0


@jit
def begin(in_view, count, valid, dt):
    """Before a frame: a character out of view (or every one, for a cut, ``dt`` 0) starts
    its state again when it is next solved."""
    for i in range(count):
        valid[i] = valid[i] and in_view[i] and dt > 0.0


@jit
def stage_a(k0, k1, w, active, lp, root_p, rig, st, op, up, sc):
    """Ankle heights, plant detection and lock weights, one vertical ray per leg under the
    ankle (``r1*``) and, with ``toes``, one under the toe (``r2*``)."""
    fkp, fkr = sc.fkp[w], sc.fkr[w]
    climb, hgt, gx, fresh = sc.climb[w], sc.ad_h[w], sc.ad_x[w], sc.ad_new[w]
    o1, d1, m1 = sc.r1o[w], sc.r1d[w], sc.r1m[w]
    o2, d2, m2 = sc.r2o[w], sc.r2d[w], sc.r2m[w]
    fk_legs, toes = rig.fk_legs, rig.toes
    L = fk_legs.shape[0]
    ux, uy, uz = up[0], up[1], up[2]
    dt = op.dt
    step = dt / op.lock_blend if op.lock_blend > 0.0 else math.inf
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        new = not st.valid[i]
        fresh[kk] = new
        floor = root_p[i, 0] * ux + root_p[i, 1] * uy + root_p[i, 2] * uz
        for leg in range(L):
            s = kk * L + leg
            ja, jb, jc = fk_legs[leg, 0], fk_legs[leg, 1], fk_legs[leg, 2]
            ax, ay, az = fkp[kk, ja, 0], fkp[kk, ja, 1], fkp[kk, ja, 2]
            bx, by, bz = fkp[kk, jb, 0], fkp[kk, jb, 1], fkp[kk, jb, 2]
            cx, cy, cz = fkp[kk, jc, 0], fkp[kk, jc, 1], fkp[kk, jc, 2]
            limb = (math.sqrt((bx - ax) ** 2 + (by - ay) ** 2 + (bz - az) ** 2)
                    + math.sqrt((cx - bx) ** 2 + (cy - by) ** 2 + (cz - bz) ** 2))
            limb = limb if limb > 1e-6 else 1.0
            climb[s] = limb
            h = cx * ux + cy * uy + cz * uz - floor
            hgt[s] = h
            lw = 0.0
            if op.lock != 0:
                if new:
                    st.low[i, leg] = h
                    st.planted[i, leg] = False
                    speed = math.inf
                else:
                    ex, ey, ez = cx - st.prev[i, leg, 0], cy - st.prev[i, leg, 1], cz - st.prev[i, leg, 2]
                    e = ex * ux + ey * uy + ez * uz
                    ex, ey, ez = ex - e * ux, ey - e * uy, ez - e * uz
                    speed = math.sqrt(ex * ex + ey * ey + ez * ez) / dt
                    st.low[i, leg] = min(st.low[i, leg], h)
                was = st.planted[i, leg]
                if op.lock == 2:
                    now = st.channel[i, leg]
                elif was:
                    now = h <= st.low[i, leg] + op.release_height and speed <= op.release_speed
                else:
                    now = h <= st.low[i, leg] + op.plant_height and speed <= op.plant_speed
                if now and not was:
                    st.lock[i, leg, 0], st.lock[i, leg, 1], st.lock[i, leg, 2] = cx, cy, cz
                st.planted[i, leg] = now
                target = 1.0 if now else 0.0
                if new:
                    lw = target
                else:
                    lw = st.lockw[i, leg]
                    lw += min(max(target - lw, -step), step)
                st.lockw[i, leg] = lw
            st.prev[i, leg, 0], st.prev[i, leg, 1], st.prev[i, leg, 2] = cx, cy, cz
            # the ankle's ground point: the animated ankle moved sideways (in the ground
            # plane of up) toward the lock point by the lock weight
            ex, ey, ez = st.lock[i, leg, 0] - cx, st.lock[i, leg, 1] - cy, st.lock[i, leg, 2] - cz
            e = ex * ux + ey * uy + ez * uz
            px = cx + lw * (ex - e * ux)
            py = cy + lw * (ey - e * uy)
            pz = cz + lw * (ez - e * uz)
            gx[s, 0], gx[s, 1], gx[s, 2] = px, py, pz
            # one vertical ray: ground from two limbs above the ankle to one below
            o1[s, 0], o1[s, 1], o1[s, 2] = px + 2.0 * limb * ux, py + 2.0 * limb * uy, pz + 2.0 * limb * uz
            d1[s, 0], d1[s, 1], d1[s, 2] = -ux, -uy, -uz
            m1[s] = 3.0 * limb
            if op.toes:
                # the toe, moved as the ankle is (a zero-length ray where there is none)
                t = toes[leg]
                if t >= 0:
                    x, y, z = q_rotate(fkr[kk, jc, 0], fkr[kk, jc, 1], fkr[kk, jc, 2],
                                       fkr[kk, jc, 3], np.float64(lp[i, t, 0]),
                                       np.float64(lp[i, t, 1]), np.float64(lp[i, t, 2]))
                    m2[s] = 3.0 * limb
                else:
                    x, y, z = 0.0, 0.0, 0.0
                    m2[s] = 0.0
                o2[s, 0], o2[s, 1], o2[s, 2] = o1[s, 0] + x, o1[s, 1] + y, o1[s, 2] + z
                d2[s, 0], d2[s, 1], d2[s, 2] = -ux, -uy, -uz
        st.valid[i] = True


@jit
def _follow(x, v, goal, dt, tau, speed):
    """One step of ``dt`` of a critically damped follower (position ``x``, velocity ``v``,
    natural frequency ``1 / tau``) toward ``goal``, exact for a goal held over the step;
    the velocity kept within ``speed`` and the step within ``speed dt``.  ``tau`` 0: at the
    goal at once (still within ``speed dt``)."""
    if tau > 0.0:
        w = 1.0 / tau
        y = x - goal
        k = (v + w * y) * dt
        e = math.exp(-w * dt)
        nx = goal + (y + k) * e
        nv = (v - w * k) * e
    else:
        nx, nv = goal, 0.0
    lim = speed * dt
    nx = min(max(nx, x - lim), x + lim)
    return nx, min(max(nv, -speed), speed)


@jit
def _heel_toe_normal(nx, ny, nz, fx, fy, fz, gx, gy, gz, ux, uy, uz):
    """The foot's ground normal from two contacts: the ankle's ground normal ``n`` across the
    foot, and along it the chord from the ground under the ankle to the ground under the toe
    (``f``: ankle to toe, ``g``: ground point to ground point; both rays are vertical, so
    ``g`` is ``f`` in the ground plane plus the height change).  On planar ground: ``n``."""
    e = fx * ux + fy * uy + fz * uz
    fx, fy, fz = fx - e * ux, fy - e * uy, fz - e * uz          # along the foot, level
    f2 = fx * fx + fy * fy + fz * fz
    if not f2 > 1e-12:
        return nx, ny, nz
    rise = gx * ux + gy * uy + gz * uz
    tx, ty, tz = fx + rise * ux, fy + rise * uy, fz + rise * uz   # the chord
    lx, ly, lz = uy * fz - uz * fy, uz * fx - ux * fz, ux * fy - uy * fx   # across, level
    k = -(nx * lx + ny * ly + nz * lz) / (nx * ux + ny * uy + nz * uz)
    lx, ly, lz = lx + k * ux, ly + k * uy, lz + k * uz          # across, on the ankle's plane
    # n = chord x across (up x f = l, so f x l points up)
    mx, my, mz = ty * lz - tz * ly, tz * lx - tx * lz, tx * ly - ty * lx
    ln = math.sqrt(mx * mx + my * my + mz * mz)
    return mx / ln, my / ln, mz / ln


@jit
def _soft_reach(d, da, hi):
    """The damped distance for a target ``d`` from the hip: ``d`` up to ``da``, then
    ``da + ds x / (ds + x)`` (``x = d - da``, ``ds = hi - da``): it approaches ``hi``
    smoothly instead of snapping straight (the two-bone solver's soft IK)."""
    if d <= da:
        return d
    ds = hi - da
    x = d - da
    return da + ds * x / (ds + x) if ds > 0.0 else hi


@jit
def stage_c(k0, k1, w, active, lr, rig, p2, p1, st, op, up, eps, sc, res):
    """Targets, the hip drop, the knee damping and the two-bone batch."""
    off2_, lo2_, hi2_, st2_, lim2_ = p2
    off1_ = p1.offset
    fkp = sc.fkp[w]
    climb, hgt, gx, fresh = sc.climb[w], sc.ad_h[w], sc.ad_x[w], sc.ad_new[w]
    h1, q1, n1, o1 = sc.r1hit[w], sc.r1pt[w], sc.r1n[w], sc.r1o[w]
    h2, q2, n2, o2 = sc.r2hit[w], sc.r2pt[w], sc.r2n[w], sc.r2o[w]
    cs, cn = sc.cs[w], sc.cn[w]
    t32, w2 = sc.tb_t[w], sc.tb_w[w]
    legs, fk_legs, has2 = rig.legs, rig.fk_legs, rig.has2
    L = legs.shape[0]
    ux, uy, uz = up[0], up[1], up[2]
    f32 = np.float32
    dt = op.dt
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        need = 0.0
        must = 0.0
        for leg in range(L):
            s = kk * L + leg
            ja, jc = fk_legs[leg, 0], fk_legs[leg, 2]
            cx, cy, cz = fkp[kk, jc, 0], fkp[kk, jc, 1], fkp[kk, jc, 2]
            px, py, pz = gx[s, 0], gx[s, 1], gx[s, 2]
            hit = ground_contact(h1, n1, s, ux, uy, uz)
            if hit:
                sx, sy, sz = q1[s, 0], q1[s, 1], q1[s, 2]
                nx, ny, nz = n1[s, 0], n1[s, 1], n1[s, 2]
                if op.toes and ground_contact(h2, n2, s, ux, uy, uz):
                    nx, ny, nz = _heel_toe_normal(nx, ny, nz, o2[s, 0] - o1[s, 0],
                                                  o2[s, 1] - o1[s, 1], o2[s, 2] - o1[s, 2],
                                                  q2[s, 0] - sx, q2[s, 1] - sy, q2[s, 2] - sz,
                                                  ux, uy, uz)
                cos = max(nx * ux + ny * uy + nz * uz, _MIN_COS)
                off = off2_[i, leg] if has2[leg] else off1_[i, leg]
                # straight above the ground point, the animated height along the normal
                lift = (sx - px) * ux + (sy - py) * uy + (sz - pz) * uz + (hgt[s] + off) / cos
                tx, ty, tz = px + lift * ux, py + lift * uy, pz + lift * uz
                infl = 1.0
            else:
                sx, sy, sz, nx, ny, nz = cx, cy, cz, ux, uy, uz
                tx, ty, tz = cx, cy, cz
                infl = 0.0
            cs[s, 0], cs[s, 1], cs[s, 2] = tx, ty, tz
            cn[s, 0], cn[s, 1], cn[s, 2] = nx, ny, nz
            res.hit[i, leg] = hit
            res.point[i, leg, 0], res.point[i, leg, 1], res.point[i, leg, 2] = tx, ty, tz
            res.normal[i, leg, 0], res.normal[i, leg, 1], res.normal[i, leg, 2] = nx, ny, nz
            res.inf2[i, leg] = infl
            res.inf1[i, leg] = infl
            if hit and has2[leg] and st2_[i, leg] > 0.0 and op.pelvis >= 0:
                # the hips follow the foot that goes down the most (``need``: that leg keeps
                # its animated bend), and must go at least as low as lets every target be
                # reached without the knee damping (``must``)
                need = max(need, (cx - tx) * ux + (cy - ty) * uy + (cz - tz) * uz)
                ax, ay, az = fkp[kk, ja, 0], fkp[kk, ja, 1], fkp[kk, ja, 2]
                ex, ey, ez = ax - tx, ay - ty, az - tz
                v = ex * ux + ey * uy + ez * uz
                hz2 = max(ex * ex + ey * ey + ez * ez - v * v, 0.0)
                anim = math.sqrt((cx - ax) ** 2 + (cy - ay) ** 2 + (cz - az) ** 2)
                hi = climb[s] - eps
                r = min(max(anim, hi * (1.0 - op.soften)), hi)
                if hz2 < r * r:
                    must = max(must, v - math.sqrt(r * r - hz2))
        drop = 0.0
        if op.hips and op.pelvis >= 0:
            goal = max(need, must, 0.0)
            if fresh[kk]:
                drop, rate = goal, 0.0
            else:
                # smoothed toward the goal, pushed down (within hip_speed) where a target
                # would be out of reach: one state, so the hips never jump back up
                prev = st.drop[i]
                drop, rate = _follow(prev, st.rate[i], goal, dt, op.hip_tau, op.hip_speed)
                floor = min(must, prev + op.hip_speed * dt)
                if drop < floor:
                    drop, rate = floor, (floor - prev) / dt
                drop = max(drop, 0.0)
            st.rate[i] = rate
        st.drop[i] = drop
        for leg in range(L):
            s = kk * L + leg
            ja, jc = fk_legs[leg, 0], fk_legs[leg, 2]
            ax, ay, az = fkp[kk, ja, 0], fkp[kk, ja, 1], fkp[kk, ja, 2]
            cx, cy, cz = fkp[kk, jc, 0], fkp[kk, jc, 1], fkp[kk, jc, 2]
            # the target from the lowered hip, damped near full extension
            ex, ey, ez = cs[s, 0] - ax + drop * ux, cs[s, 1] - ay + drop * uy, cs[s, 2] - az + drop * uz
            d = math.sqrt(ex * ex + ey * ey + ez * ez)
            hi = climb[s] - eps
            anim = math.sqrt((cx - ax) ** 2 + (cy - ay) ** 2 + (cz - az) ** 2)
            da = min(max(anim, hi * (1.0 - op.soften)), hi)
            ds = _soft_reach(d, da, hi)
            if d > 0.0 and ds < d:
                # raised straight up to the damped distance (no sideways slip), or pulled
                # toward the hip where even that is too far sideways
                v = ex * ux + ey * uy + ez * uz
                disc = v * v - d * d + ds * ds
                if disc >= 0.0 and v < 0.0:
                    lift = -v - math.sqrt(disc)
                    ex, ey, ez = ex + lift * ux, ey + lift * uy, ez + lift * uz
                else:
                    sc_ = ds / d
                    ex, ey, ez = ex * sc_, ey * sc_, ez * sc_
            if res.inf2[i, leg] > 0.0 and (cx - ax) ** 2 + (cy - ay) ** 2 + (cz - az) ** 2 > 0.0:
                # a lock whose point stays out of reach lets go (it blends out from here)
                if st.planted[i, leg] and d > hi + 1e-4 and op.lock == 1:
                    st.planted[i, leg] = False
            w2[s] = f32(st2_[i, leg] * res.inf2[i, leg]) if has2[leg] else f32(0.0)
            t32[s, 0], t32[s, 1], t32[s, 2] = f32(ex), f32(ey), f32(ez)
    stage_two_bone(k0, k1, w, active, lr, rig, lim2_, eps, f32(0.0), sc, res)


@jit
def _limit_turn(ax, ay, az, aw, bx, by, bz, bw, ch, sh):
    """``b`` moved at most the angle ``2 acos(ch)`` from ``a`` (unit float64 quaternions;
    ``ch`` / ``sh``: the cosine and sine of half that angle), along the shortest path."""
    dx, dy, dz, dw = q_mul(-ax, -ay, -az, aw, bx, by, bz, bw)
    if dw < 0.0:
        dx, dy, dz, dw = -dx, -dy, -dz, -dw
    if not dw < ch:
        return bx, by, bz, bw
    k = sh / math.sqrt(dx * dx + dy * dy + dz * dz)
    return q_mul(ax, ay, az, aw, dx * k, dy * k, dz * k, ch)


@jit
def stage_d(k0, k1, w, active, lp, lr, root_r, rig, p2, p1, st, op, axis, default_axis, up, sc,
            res):
    """Forward kinematics of each moved leg (limited in ``stage_two_bone``) from the
    lowered hips, the feet."""
    st1_, lim1_ = p1.strength, p1.limit
    fkp, fkr = sc.fkp[w], sc.fkr[w]
    cn, fresh = sc.cn[w], sc.ad_new[w]
    alr, blr, alr0, blr0 = sc.tb_alr[w], sc.tb_blr[w], sc.tb_alr0[w], sc.tb_blr0[w]
    rot, par, ax1, nr = sc.ob_rot[w], sc.ob_par[w], sc.ob_axis[w], sc.ob_normal[w]
    w1, lim, out = sc.ob_w[w], sc.ob_limit[w], sc.ob_out[w]
    legs, fk_legs, has2, has1 = rig.legs, rig.fk_legs, rig.has2, rig.has1
    fk_parent, rest_axis, rest_foot = rig.fk_parent, rig.rest_axis, rig.rest_foot
    L = legs.shape[0]
    n = (k1 - k0) * L
    ux, uy, uz = up[0], up[1], up[2]
    f32 = np.float32
    turn = op.foot_rate * op.dt
    turn_c, turn_s = math.cos(0.5 * turn), math.sin(0.5 * turn)
    align = False
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        drop = st.drop[i]
        for leg in range(L):
            s = kk * L + leg
            ja, jc = fk_legs[leg, 0], fk_legs[leg, 2]
            wrote = has2[leg] and res.written2[i, leg]
            w1[s] = f32(0.0)
            if not has1[leg] or op.feet == 0:
                continue
            # the shin's world rotation after the two-bone write, from the lowered hip
            pa = fk_parent[ja]
            if pa < 0:
                pax, pay, paz, paw = _unit_root(root_r[i, 0], root_r[i, 1], root_r[i, 2],
                                                root_r[i, 3])
            else:
                pax, pay, paz, paw = fkr[kk, pa, 0], fkr[kk, pa, 1], fkr[kk, pa, 2], fkr[kk, pa, 3]
            b, c = legs[leg, 1], legs[leg, 2]
            if wrote:
                qa0, qa1, qa2, qa3 = alr[s, 0], alr[s, 1], alr[s, 2], alr[s, 3]
                qb0, qb1, qb2, qb3 = blr[s, 0], blr[s, 1], blr[s, 2], blr[s, 3]
            else:
                qa0, qa1, qa2, qa3 = alr0[s, 0], alr0[s, 1], alr0[s, 2], alr0[s, 3]
                qb0, qb1, qb2, qb3 = blr0[s, 0], blr0[s, 1], blr0[s, 2], blr0[s, 3]
            bwx, bwy, bwz, bww, kx, ky, kz, fx, fy, fz = leg_fk(
                pax, pay, paz, paw, fkp[kk, ja, 0] - drop * ux, fkp[kk, ja, 1] - drop * uy,
                fkp[kk, ja, 2] - drop * uz, qa0, qa1, qa2, qa3, qb0, qb1, qb2, qb3,
                lp[i, b, 0], lp[i, b, 1], lp[i, b, 2], lp[i, c, 0], lp[i, c, 1], lp[i, c, 2])
            strength = st1_[i, leg] * res.inf1[i, leg]
            q = _used32(lr[i, c, 0], lr[i, c, 1], lr[i, c, 2], lr[i, c, 3])
            if op.feet == 1:
                # ground-relative: the animated world rotation, tilted from up onto the
                # ground normal (by the strength), the tilt turning at most foot_rate
                tx, ty, tz, tw = q_from_unit_vectors(ux, uy, uz, cn[s, 0], cn[s, 1], cn[s, 2])
                if strength < 1.0:
                    ang = 2.0 * math.atan2(math.sqrt(tx * tx + ty * ty + tz * tz), tw) * strength
                    tx, ty, tz, tw = _axis_angle(tx, ty, tz, ang)
                if not fresh[kk] and turn < math.pi:
                    tx, ty, tz, tw = _limit_turn(st.tilt[i, leg, 0], st.tilt[i, leg, 1],
                                                 st.tilt[i, leg, 2], st.tilt[i, leg, 3],
                                                 tx, ty, tz, tw, turn_c, turn_s)
                st.tilt[i, leg, 0], st.tilt[i, leg, 1] = tx, ty
                st.tilt[i, leg, 2], st.tilt[i, leg, 3] = tz, tw
                gx, gy, gz, gw = q_mul(tx, ty, tz, tw, fkr[kk, jc, 0], fkr[kk, jc, 1],
                                       fkr[kk, jc, 2], fkr[kk, jc, 3])
                lx, ly, lz, lw = q_mul(-bwx, -bwy, -bwz, bww, gx, gy, gz, gw)
                nl = math.sqrt(lx * lx + ly * ly + lz * lz + lw * lw)
                ox, oy, oz, ow, _ = _clamp_delta(q[0], q[1], q[2], q[3], f32(lx / nl),
                                                 f32(ly / nl), f32(lz / nl), f32(lw / nl),
                                                 lim1_[i, leg])
                out[s, 0], out[s, 1], out[s, 2], out[s, 3] = ox, oy, oz, ow
                w1[s] = f32(1.0) if strength > 0.0 or wrote else f32(0.0)
            else:
                # Meep's 1BSA: the foot's axis turned onto the normal under the new shin
                align = True
                w1[s] = f32(st1_[i, leg]) * f32(res.inf1[i, leg])
                lim[s] = f32(min(lim1_[i, leg], np.pi))
                for cc in range(4):
                    rot[s, cc] = q[cc]
                par[s, 0], par[s, 1], par[s, 2], par[s, 3] = f32(bwx), f32(bwy), f32(bwz), f32(bww)
                nr[s, 0], nr[s, 1], nr[s, 2] = f32(cn[s, 0]), f32(cn[s, 1]), f32(cn[s, 2])
                if default_axis[i, leg]:
                    ax1[s, 0], ax1[s, 1], ax1[s, 2] = _default_axis(
                        root_r[i, 0], root_r[i, 1], root_r[i, 2], root_r[i, 3],
                        rest_foot[leg, 0], rest_foot[leg, 1], rest_foot[leg, 2],
                        rest_foot[leg, 3], rest_axis[leg, 0], rest_axis[leg, 1],
                        rest_axis[leg, 2], ux, uy, uz)
                else:
                    ax1[s, 0], ax1[s, 1], ax1[s, 2] = axis[i, leg, 0], axis[i, leg, 1], axis[i, leg, 2]
    if align:
        align_serial(rot[:n], par[:n], ax1[:n], nr[:n], w1[:n], lim[:n], out[:n], False)


@jit
def _axis_angle(x, y, z, angle):
    """The rotation of ``angle`` about the axis of the quaternion vector part ``(x, y, z)``
    (identity for a zero one)."""
    s = math.sqrt(x * x + y * y + z * z)
    if not s > 1e-300:
        return 0.0, 0.0, 0.0, 1.0
    k = math.sin(0.5 * angle) / s
    return x * k, y * k, z * k, math.cos(0.5 * angle)


@jit
def stage_e(k0, k1, w, active, lp, lr, root_r, rig, st, op, up, sc, pose_p, pose_r, res):
    """The output pose (``crowd.stage_e``), the upper body leaned into the slope, the
    pelvis lowered by the hip drop (its local position moved by the drop, turned into its
    parent's frame)."""
    crowd_stage_e(k0, k1, w, active, lp, lr, rig, sc, pose_p, pose_r, res)
    if op.pelvis < 0:
        return
    fkr, cn, fresh = sc.fkr[w], sc.cn[w], sc.ad_new[w]
    j = op.pelvis
    b = rig.fk_bones[j]
    pj = rig.fk_parent[j]
    L = rig.legs.shape[0]
    ux, uy, uz = up[0], up[1], up[2]
    lean_on = op.lean > 0.0 and rig.lean.shape[0] > 0
    turn = op.foot_rate * op.dt
    for kk in range(k1 - k0):
        i = active[k0 + kk]
        if lean_on:
            # the upper body leans into the slope: up turned toward the uphill side of the
            # feet's mean ground normal by lean x its slope angle, at most foot_rate
            nx = ny = nz = 0.0
            for leg in range(L):
                if res.hit[i, leg]:
                    s = kk * L + leg
                    nx, ny, nz = nx + cn[s, 0], ny + cn[s, 1], nz + cn[s, 2]
            e = nx * ux + ny * uy + nz * uz
            hx, hy, hz = nx - e * ux, ny - e * uy, nz - e * uz       # downhill, level
            sh = math.sqrt(hx * hx + hy * hy + hz * hz)
            ang = op.lean * math.atan2(sh, e) if sh > 0.0 and e > 0.0 else 0.0
            qx, qy, qz, qw = _axis_angle(hy * uz - hz * uy, hz * ux - hx * uz, hx * uy - hy * ux,
                                         ang)
            if not fresh[kk] and turn < math.pi:
                qx, qy, qz, qw = _limit_turn(st.lean[i, 0], st.lean[i, 1], st.lean[i, 2],
                                             st.lean[i, 3], qx, qy, qz, qw,
                                             math.cos(0.5 * turn), math.sin(0.5 * turn))
            st.lean[i, 0], st.lean[i, 1], st.lean[i, 2], st.lean[i, 3] = qx, qy, qz, qw
            # in the pelvis's frame: local' = P^-1 Q P local
            px, py, pz, pw = fkr[kk, j, 0], fkr[kk, j, 1], fkr[kk, j, 2], fkr[kk, j, 3]
            bx, by, bz, bw = q_mul(qx, qy, qz, qw, px, py, pz, pw)
            ax, ay, az, aw = q_mul(-px, -py, -pz, pw, bx, by, bz, bw)
            for c in rig.lean:
                x0, y0, z0, w0 = _used32(lr[i, c, 0], lr[i, c, 1], lr[i, c, 2], lr[i, c, 3])
                x, y, z, ww = q_mul(ax, ay, az, aw, np.float64(x0), np.float64(y0),
                                    np.float64(z0), np.float64(w0))
                n = math.sqrt(x * x + y * y + z * z + ww * ww)
                pose_r[i, c, 0], pose_r[i, c, 1] = np.float32(x / n), np.float32(y / n)
                pose_r[i, c, 2], pose_r[i, c, 3] = np.float32(z / n), np.float32(ww / n)
        d = st.drop[i]
        if d == 0.0:
            continue
        if pj < 0:
            rx, ry, rz, rw = _unit_root(root_r[i, 0], root_r[i, 1], root_r[i, 2], root_r[i, 3])
        else:
            rx, ry, rz, rw = fkr[kk, pj, 0], fkr[kk, pj, 1], fkr[kk, pj, 2], fkr[kk, pj, 3]
        x, y, z = q_rotate(-rx, -ry, -rz, rw, -d * ux, -d * uy, -d * uz)
        pose_p[i, b, 0] = np.float32(np.float64(lp[i, b, 0]) + x)
        pose_p[i, b, 1] = np.float32(np.float64(lp[i, b, 1]) + y)
        pose_p[i, b, 2] = np.float32(np.float64(lp[i, b, 2]) + z)


@jit
def _chunk_hf(k0, k1, w, heights, grid, active, lp, lr, root_p, root_r, rig, p2, p1, axis,
              default_axis, st, op, up, eps, sc, pose_p, pose_r, res):
    """One chunk on a height grid: every stage, the rays by ``hf_raycast``."""
    n = (k1 - k0) * rig.legs.shape[0]
    stage_fk(k0, k1, w, active, lp, lr, root_p, root_r, rig, sc)
    stage_a(k0, k1, w, active, lp, root_p, rig, st, op, up, sc)
    hf_raycast(heights, grid, sc.r1o[w][:n], sc.r1d[w][:n], sc.r1m[w][:n], sc.r1hit[w][:n],
               sc.r1pt[w][:n], sc.r1n[w][:n], sc.r1t[w][:n])
    if op.toes:
        hf_raycast(heights, grid, sc.r2o[w][:n], sc.r2d[w][:n], sc.r2m[w][:n],
                   sc.r2hit[w][:n], sc.r2pt[w][:n], sc.r2n[w][:n], sc.r2t[w][:n])
    stage_c(k0, k1, w, active, lr, rig, p2, p1, st, op, up, eps, sc, res)
    stage_d(k0, k1, w, active, lp, lr, root_r, rig, p2, p1, st, op, axis, default_axis, up,
            sc, res)
    stage_e(k0, k1, w, active, lp, lr, root_r, rig, st, op, up, sc, pose_p, pose_r, res)


@jit
def frame_serial(na, heights, grid, active, lp, lr, root_p, root_r, rig, p2, p1, axis,
                 default_axis, st, op, up, eps, sc, pose_p, pose_r, res):
    """A whole adapted frame on a height grid, chunk after chunk on one thread."""
    for k0 in range(0, na, CHUNK):
        _chunk_hf(k0, min(na, k0 + CHUNK), 0, heights, grid, active, lp, lr, root_p, root_r,
                  rig, p2, p1, axis, default_axis, st, op, up, eps, sc, pose_p, pose_r, res)


@jit_parallel
def frame_parallel(na, heights, grid, active, lp, lr, root_p, root_r, rig, p2, p1, axis,
                   default_axis, st, op, up, eps, sc, pose_p, pose_r, res):
    """``frame_serial`` with worker ``w`` taking chunks ``w, w + W, ...`` on its own scratch,
    in the caller's floating-point mode: the same bits as serial (a character's state is
    only read and written by the chunk that holds it)."""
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
                      root_r, rig, p2, p1, axis, default_axis, st, op, up, eps, sc, pose_p,
                      pose_r, res)
        restore_fp_mode(own)
