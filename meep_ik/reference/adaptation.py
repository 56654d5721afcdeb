"""Pure-Python reference of one terrain-adapted :class:`~meep_ik.crowd.Crowd` frame.

Plain floats, tuples and ``math``, one character and one leg at a time, following
``docs/adaptation.md`` step by step and built only from the other reference pieces
(:func:`~meep_ik.reference.crowd.forward_kinematics`,
:func:`~meep_ik.reference.crowd.clamp_delta`,
:func:`~meep_ik.reference.two_bone.solve_limb` in float64,
:func:`~meep_ik.reference.one_bone.align_bone`) and ``Terrain.raycast`` (one ray per
call): it shares no code with ``meep_ik/_kernels/adaptation.py``.  It reads the crowd's
tables and adaptation state as they are before ``Crowd.update(dt)`` and writes nothing;
:func:`adapted_frame` returns the output pose, the new state and the results.
"""
import math
from typing import NamedTuple

import numpy as np

from ._vec import add, cross, dot, qconj, qmul, qnormalize, scale, sub
from .crowd import _length, _ray, _rest_foot_world, _rotate, clamp_delta, forward_kinematics
from .one_bone import align_bone
from .two_bone import NON_FINITE, solve_limb

__all__ = ["adapted_frame", "AdaptedFrame"]

_MIN_COS = 0.2


class AdaptedFrame(NamedTuple):
    """``rotations`` / ``positions`` (m, n, 4) / (m, n, 3) float64: the output local pose;
    ``hit``, ``point`` (the target ankle), ``normal``, ``two_bone_written``,
    ``one_bone_written`` per leg; ``hip_drop`` per character; ``state``: a dict of the
    crowd's adaptation state arrays after the frame (``valid``, ``drop``, ``rate``,
    ``prev``, ``low``, ``planted``, ``lock``, ``lockw``, ``tilt``)."""
    rotations: np.ndarray
    positions: np.ndarray
    hit: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    two_bone_written: np.ndarray
    one_bone_written: np.ndarray
    hip_drop: np.ndarray
    state: dict


def _flat(v, up):
    """``v`` without its component along ``up``."""
    return sub(v, scale(up, dot(v, up)))


def _tilt(up, n, strength):
    """The shortest rotation from ``up`` onto ``n``, its angle scaled by ``strength``."""
    axis = cross(up, n)
    s = _length(axis)
    angle = math.atan2(s, dot(up, n)) * strength
    if not s > 1e-300:
        return (0.0, 0.0, 0.0, 1.0)
    k = math.sin(0.5 * angle) / s
    return (axis[0] * k, axis[1] * k, axis[2] * k, math.cos(0.5 * angle))


def _toward(a, b, limit):
    """``b`` turned at most ``limit`` radians away from ``a`` (shortest path)."""
    d = qmul(qconj(a), b)
    if d[3] < 0.0:
        d = tuple(-c for c in d)
    s = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    if not 2.0 * math.atan2(s, d[3]) > limit:
        return b
    k = math.sin(0.5 * limit) / s
    return qmul(a, (d[0] * k, d[1] * k, d[2] * k, math.cos(0.5 * limit)))


def _soft(d, da, hi):
    if d <= da:
        return d
    ds, x = hi - da, d - da
    return da + ds * x / (ds + x) if ds > 0.0 else hi


def adapted_frame(crowd, dt=None):
    """``crowd.update(dt)`` by the reference (``crowd.adaptation`` must be set)."""
    ad = crowd.adaptation
    if ad is None:
        raise ValueError("crowd: expected a Crowd with an adaptation (Crowd(adaptation=...))")
    dt = 0.0 if dt is None else float(dt)
    sk = crowd.skeleton
    parents = [int(p) for p in sk.parents]
    legs = [tuple(int(b) for b in row) for row in crowd.leg_bones]
    has2 = [bool(x) for x in crowd._rig.has2]
    has1 = [bool(x) for x in crowd._rig.has1]
    pelvis = (int(crowd._rig.fk_bones[crowd._pelvis]) if crowd._pelvis >= 0 else -1)
    up = tuple(float(c) for c in crowd.up)
    eps = float(crowd.eps)
    terrain = crowd.terrain
    rest_feet = [_rest_foot_world(sk, leg[2]) for leg in legs]
    m, L = len(crowd), len(legs)
    st0 = crowd._t["state"]
    state = {k: np.array(getattr(st0, k)[:m]) for k in
             ("valid", "drop", "rate", "prev", "low", "planted", "lock", "lockw", "tilt",
              "lean")}
    lean_bones = [int(b) for b in crowd._rig.lean]
    channel = st0.channel[:m]
    rotations = np.array(crowd.pose_rotations, np.float64)
    positions = np.array(crowd.pose_positions, np.float64)
    hit = np.zeros((m, L), np.bool_)
    point = np.zeros((m, L, 3))
    normal = np.zeros((m, L, 3))
    written2 = np.zeros((m, L), np.bool_)
    written1 = np.zeros((m, L), np.bool_)
    lock_mode = {None: 0, "auto": 1, "channels": 2}[ad.lock]
    step = dt / ad.lock_blend if ad.lock_blend > 0.0 else math.inf
    turn = ad.foot_rate * dt
    for i in range(m):
        if not (crowd.in_view[i] and dt > 0.0):
            state["valid"][i] = False
        if not crowd.in_view[i]:
            continue
        lp = [tuple(float(c) for c in row) for row in crowd.animated_positions[i]]
        lr = [tuple(float(c) for c in row) for row in crowd.animated_rotations[i]]
        out_rot, out_pos = list(lr), list(lp)
        if terrain is None:
            state["valid"][i] = False
            rotations[i], positions[i] = out_rot, out_pos
            continue
        root_p = tuple(float(c) for c in crowd.root_positions[i])
        root_r = tuple(float(c) for c in crowd.root_rotations[i])
        fresh = not state["valid"][i]
        state["valid"][i] = True
        wp, wr = forward_kinematics(parents, lp, lr, root_p, root_r)
        floor = dot(root_p, up)
        per = []
        need = must = 0.0
        for k, (ia, ib, ic) in enumerate(legs):
            A, B, C = wp[ia], wp[ib], wp[ic]
            limb = _length(sub(B, A)) + _length(sub(C, B))
            limb = limb if limb > 1e-6 else 1.0
            h = dot(C, up) - floor
            lw = 0.0
            if lock_mode:
                if fresh:
                    state["low"][i, k] = h
                    state["planted"][i, k] = False
                    speed = math.inf
                else:
                    speed = _length(_flat(sub(C, tuple(state["prev"][i, k])), up)) / dt
                    state["low"][i, k] = min(state["low"][i, k], h)
                low = state["low"][i, k]
                was = bool(state["planted"][i, k])
                if lock_mode == 2:
                    now = bool(channel[i, k])
                elif was:
                    now = h <= low + ad.release_height and speed <= ad.release_speed
                else:
                    now = h <= low + ad.plant_height and speed <= ad.plant_speed
                if now and not was:
                    state["lock"][i, k] = C
                state["planted"][i, k] = now
                target = 1.0 if now else 0.0
                if fresh:
                    lw = target
                else:
                    lw = float(state["lockw"][i, k])
                    lw += min(max(target - lw, -step), step)
                state["lockw"][i, k] = lw
            state["prev"][i, k] = C
            X = add(C, scale(_flat(sub(tuple(state["lock"][i, k]), C), up), lw))
            got, g, n = _ray(terrain, add(X, scale(up, 2.0 * limb)), scale(up, -1.0), 3.0 * limb)
            ok = got and dot(n, up) > 0.0
            toe = int(crowd._rig.toes[k])
            if ok and ad.toes and toe >= 0:
                # the toe moved as the ankle is; the ground along the foot from both contacts
                Xt = add(X, _rotate(wr[ic], lp[toe]))
                got_t, gt, nt = _ray(terrain, add(Xt, scale(up, 2.0 * limb)), scale(up, -1.0),
                                     3.0 * limb)
                along = _flat(sub(Xt, X), up)
                if got_t and dot(nt, up) > 0.0 and dot(along, along) > 1e-12:
                    chord = add(along, scale(up, dot(sub(gt, g), up)))
                    across = cross(up, along)
                    across = add(across, scale(up, -dot(n, across) / dot(n, up)))
                    m_ = cross(chord, across)
                    n = scale(m_, 1.0 / _length(m_))
            if ok:
                off = float((crowd.two_bone if has2[k] else crowd.one_bone).offset[i, k])
                lift = dot(sub(g, X), up) + (h + off) / max(dot(n, up), _MIN_COS)
                T = add(X, scale(up, lift))
            else:
                T, n = C, up
            hit[i, k], point[i, k], normal[i, k] = ok, T, n
            if ok and has2[k] and crowd.two_bone.strength[i, k] > 0.0 and pelvis >= 0:
                need = max(need, dot(sub(C, T), up))
                e = sub(A, T)
                v = dot(e, up)
                hz2 = max(dot(e, e) - v * v, 0.0)
                hi = limb - eps
                r = min(max(_length(sub(C, A)), hi * (1.0 - ad.knee_soften)), hi)
                if hz2 < r * r:
                    must = max(must, v - math.sqrt(r * r - hz2))
            per.append((limb, T, n, ok))
        drop = 0.0
        if ad.hips and pelvis >= 0:
            goal = max(need, must, 0.0)
            if fresh:
                drop, rate = goal, 0.0
            else:
                prev, v0 = float(state["drop"][i]), float(state["rate"][i])
                if ad.hip_smoothing > 0.0:
                    w = 1.0 / ad.hip_smoothing
                    y = prev - goal
                    kk = (v0 + w * y) * dt
                    ex = math.exp(-w * dt)
                    drop, rate = goal + (y + kk) * ex, (v0 - w * kk) * ex
                else:
                    drop, rate = goal, 0.0
                lim = ad.hip_speed * dt
                drop = min(max(drop, prev - lim), prev + lim)
                rate = min(max(rate, -ad.hip_speed), ad.hip_speed)
                floor_ = min(must, prev + lim)
                if drop < floor_:
                    drop, rate = floor_, (floor_ - prev) / dt
                drop = max(drop, 0.0)
            state["rate"][i] = rate
        state["drop"][i] = drop
        lowered = scale(up, -drop)
        for k, (ia, ib, ic) in enumerate(legs):
            limb, T, n, ok = per[k]
            A, B, C = wp[ia], wp[ib], wp[ic]
            e = sub(sub(T, A), lowered)
            d = _length(e)
            hi = limb - eps
            da = min(max(_length(sub(C, A)), hi * (1.0 - ad.knee_soften)), hi)
            ds = _soft(d, da, hi)
            if d > 0.0 and ds < d:
                v = dot(e, up)
                disc = v * v - d * d + ds * ds
                e = add(e, scale(up, -v - math.sqrt(disc))) if disc >= 0.0 and v < 0.0 \
                    else scale(e, ds / d)
            if ok and dot(sub(C, A), sub(C, A)) > 0.0 and state["planted"][i, k] \
                    and d > hi + 1e-4 and lock_mode == 1:
                state["planted"][i, k] = False
            a_old, b_old = qnormalize(lr[ia]), qnormalize(lr[ib])
            a_new, b_new, wrote = a_old, b_old, False
            if has2[k]:
                w2 = float(crowd.two_bone.strength[i, k]) * (1.0 if ok else 0.0)
                o = (0.0, 0.0, 0.0)
                sa, sb, status = solve_limb(o, sub(B, A), sub(C, A), e, eps, wr[ia], wr[ib],
                                            a_old, b_old, weight=w2)
                if ok and w2 > 0.0 and not status & NON_FINITE:
                    limit = float(crowd.two_bone.limit[i, k])
                    a_new = clamp_delta(a_old, sa, limit)[0]
                    b_new = clamp_delta(b_old, sb, limit)[0]
                    out_rot[ia], out_rot[ib] = a_new, b_new
                    wrote = True
            written2[i, k] = wrote
            if not has1[k] or ad.feet is None:
                continue
            a_par = wr[parents[ia]] if parents[ia] >= 0 else qnormalize(root_r)
            a_world = qmul(a_par, a_new)
            b_world = qmul(a_world, b_new)
            strength = float(crowd.one_bone.strength[i, k]) * (1.0 if ok else 0.0)
            c_old = qnormalize(lr[ic])
            limit1 = float(crowd.one_bone.limit[i, k])
            if ad.feet == "ground":
                tilt = _tilt(up, n, min(strength, 1.0))
                if not fresh and turn < math.pi:
                    tilt = _toward(tuple(state["tilt"][i, k]), tilt, turn)
                state["tilt"][i, k] = tilt
                local = qnormalize(qmul(qconj(b_world), qmul(tilt, wr[ic])))
                c_new = clamp_delta(c_old, local, limit1)[0]
                if ok and (strength > 0.0 or wrote):
                    out_rot[ic] = c_new
                    written1[i, k] = True
            else:
                if crowd.one_bone.default_axis[i, k]:
                    model_up = _rotate(qconj(qnormalize(root_r)), up)
                    axis = _rotate(qconj(rest_feet[k]), model_up)
                else:
                    axis = tuple(float(c) for c in crowd.one_bone.axis[i, k])
                if ok and strength > 0.0:
                    out_rot[ic] = align_bone(c_old, axis, n, strength, min(limit1, math.pi),
                                             b_world)
                    written1[i, k] = True
        if pelvis >= 0 and ad.lean > 0.0 and lean_bones:
            nsum = (0.0, 0.0, 0.0)
            for k in range(L):
                if per[k][3]:
                    nsum = add(nsum, per[k][2])
            level = _flat(nsum, up)
            sh, e = _length(level), dot(nsum, up)
            q = (0.0, 0.0, 0.0, 1.0)
            if sh > 0.0 and e > 0.0:
                q = _tilt(up, scale(add(scale(up, e), scale(level, -1.0)), 1.0 / _length(nsum)),
                          ad.lean)
            if not fresh and turn < math.pi:
                q = _toward(tuple(state["lean"][i]), q, turn)
            state["lean"][i] = q
            P = wr[pelvis]
            a = qmul(qconj(P), qmul(q, P))
            for c in lean_bones:
                out_rot[c] = qnormalize(qmul(a, qnormalize(lr[c])))
        if pelvis >= 0 and drop != 0.0:
            pp = parents[pelvis]
            par = wr[pp] if pp >= 0 else qnormalize(root_r)
            out_pos[pelvis] = add(lp[pelvis], _rotate(qconj(par), lowered))
        rotations[i], positions[i] = out_rot, out_pos
    return AdaptedFrame(rotations, positions, hit, point, normal, written2, written1,
                        state["drop"].copy(), state)
