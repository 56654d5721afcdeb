"""Pure-Python reference of one :class:`~meep_ik.crowd.Crowd` frame: the slow, obvious truth.

Plain floats, tuples and ``math``, one character and one leg at a time, built only from the
other reference solvers (:func:`~meep_ik.reference.two_bone.solve_limb`,
:func:`~meep_ik.reference.one_bone.align_bone`,
:func:`~meep_ik.reference.one_bone.contact_influence`) and ``Terrain.raycast``: it shares no
code with the njit kernels of ``meep_ik/_kernels/crowd.py``.  There is no pure-Python
raycast reference, so the two rays of each contact go through ``crowd.terrain.raycast``, one
ray per call (float64 rays: the heightfield kernel or Embree, whichever the terrain uses).
Numpy appears only at the boundary: reading the crowd's tables, writing the result arrays.

Per character in view (``crowd.in_view``), per leg (thigh A, shin B, foot C):

1. forward kinematics in float64 of the animated pose under the character's root
   (``world = parent world * normalised local``; the root rotation used at unit length,
   as ``Skeleton.forward_kinematics`` and ``ecs.Mesh`` use it);
2. one contact: a two-bone leg casts ray 1 from A toward C with the two-bone offset and
   window, normalised by the whole limb ``|AB| + |BC|``; a 1BSA-only leg casts it from B
   with the 1BSA ones, normalised by ``|BC|``.  Ray 1 reaches
   ``max(distance_max, 1) * limb + |offset|`` past C; a hit whose normal has no upward
   component is no contact.  Ray 2 starts ``max(depth, 0) + limb`` above C along the ray-1
   normal and goes back down it; its contact (if any) refines ray 1's.  Influence:
   ``contact_influence(dot(C - surface, normal) - offset, limb, min, max)``;
3. two-bone IK (``solve_limb``, float64) to ``surface + offset * normal``, weighted by
   ``strength * influence``; each of A's and B's local rotation changes (``old^-1 new``,
   shortest path) cut to ``limit`` about its own axis; written where there is a contact,
   the weight is positive and the solve was finite;
4. 1BSA (``align_bone``): forward kinematics of the moved leg gives the knee, the foot and
   the shin's world rotation; the foot's influence is its own hover over the *same*
   contact (surface point and normal of step 2) with the 1BSA offset and window,
   normalised by ``|foot - knee|`` (a 1BSA-only leg: the contact's influence of step 2);
   weight ``strength * influence``, limit ``min(limit, pi)``; the axis is the table's
   ``axis`` where ``default_axis`` is False, else the foot's bone-local direction that
   points world-up in the rest pose as the root rotation places it; written where there
   is a contact and the weight is positive;
5. the output pose: the animated pose with the written rotations put in.

Characters out of view keep the crowd's current output rows (the crowd leaves them
untouched); with no terrain the output is the animated pose.
"""
import math
from typing import NamedTuple

import numpy as np

from ._vec import add, dot, qconj, qmul, qnormalize, scale, sub
from .one_bone import align_bone, contact_influence
from .two_bone import NON_FINITE, solve_limb

__all__ = ["crowd_frame", "CrowdFrame", "forward_kinematics", "clamp_delta", "leg_frame"]

IDENTITY = (0.0, 0.0, 0.0, 1.0)


class CrowdFrame(NamedTuple):
    """The reference frame's output.  ``rotations`` (m, n, 4) float64: output local
    rotations; ``positions`` (m, n, 3) float64: output local positions (the animated ones);
    per character and leg (m, L): ``hit`` bool, ``point`` / ``normal`` (m, L, 3) float64
    (contact point with the two-bone offset -- the 1BSA offset for a 1BSA-only leg -- and
    the unit normal), ``two_bone_influence`` (the contact's influence, of any leg) /
    ``one_bone_influence`` (the moved foot's, of a leg with 1BSA) and ``two_bone_weight`` /
    ``one_bone_weight`` (strength x influence) float64, ``two_bone_written`` /
    ``one_bone_written`` / ``two_bone_clamped`` bool."""
    rotations: np.ndarray
    positions: np.ndarray
    hit: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    two_bone_influence: np.ndarray
    two_bone_weight: np.ndarray
    two_bone_written: np.ndarray
    two_bone_clamped: np.ndarray
    one_bone_influence: np.ndarray
    one_bone_weight: np.ndarray
    one_bone_written: np.ndarray


def _rotate(q, v):
    """q v q* for a unit quaternion q (a 3-tuple out)."""
    p = qmul(qmul(q, (v[0], v[1], v[2], 0.0)), qconj(q))
    return (p[0], p[1], p[2])


def _length(v):
    return math.sqrt(dot(v, v))


def forward_kinematics(parents, local_positions, local_rotations, root_position, root_rotation):
    """World positions and rotations (lists of tuples, float64) of every bone, each bone after
    its parent: ``world_rot = parent_rot * unit(local_rot)``,
    ``world_pos = parent_pos + parent_rot (local_pos)``; roots hang from the root transform."""
    root_rotation = qnormalize(root_rotation)
    wp, wr = [], []
    for b, par in enumerate(parents):
        if par < 0:
            pp, pr = tuple(root_position), root_rotation
        else:
            pp, pr = wp[par], wr[par]
        wr.append(qmul(pr, qnormalize(local_rotations[b])))
        wp.append(add(pp, _rotate(pr, local_positions[b])))
    return wp, wr


def clamp_delta(old, new, limit):
    """``new`` limited to at most ``limit`` radians from ``old``: the change
    ``d = old^-1 new`` (shortest path) as axis and angle; where the angle exceeds the limit,
    ``old * rotation(axis, limit)``.  Returns ``(rotation, clamped)``."""
    d = qmul(qconj(old), new)
    if d[3] < 0.0:
        d = tuple(-c for c in d)
    s = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    angle = 2.0 * math.atan2(s, d[3])
    if not angle > limit:
        return new, False
    axis = (d[0] / s, d[1] / s, d[2] / s)
    half = 0.5 * limit
    turn = (axis[0] * math.sin(half), axis[1] * math.sin(half), axis[2] * math.sin(half),
            math.cos(half))
    return qnormalize(qmul(old, turn)), True


def _ray(terrain, origin, direction, max_distance):
    """One ray through ``Terrain.raycast``: ``(hit, point, normal)`` as plain floats."""
    hits = terrain.raycast(np.array([origin], np.float64), np.array([direction], np.float64),
                           np.array([max_distance], np.float64))
    return (bool(hits.hit[0]), tuple(float(c) for c in hits.point[0]),
            tuple(float(c) for c in hits.normal[0]))


def _contact(terrain, top, foot, limb, offset, dmin, dmax, up):
    """The two-ray contact step for one leg: ``(hit, surface, normal, influence)``."""
    reach = max(dmax, 1.0) * limb + abs(offset)
    to_foot = sub(foot, top)
    ln = _length(to_foot)
    if dot(to_foot, to_foot) > 1e-24:
        direction = scale(to_foot, 1.0 / ln)
    else:
        ln = 0.0
        direction = scale(up, -1.0)
    hit1, p1, n1 = _ray(terrain, top, direction, ln + reach)
    if not (hit1 and dot(n1, up) > 0.0):        # no hit, or the ground met from below
        return False, foot, up, 0.0
    depth = dot(sub(p1, foot), n1)
    lift = max(depth, 0.0) + limb
    hit2, p2, n2 = _ray(terrain, add(foot, scale(n1, lift)), scale(n1, -1.0), lift + reach)
    if hit2 and dot(n2, up) > 0.0:
        surface, normal = p2, n2
    else:
        surface, normal = p1, n1
    hover = dot(sub(foot, surface), normal) - offset
    return True, surface, normal, contact_influence(hover, limb, dmin, dmax)


def _rest_foot_world(skeleton, foot):
    """The foot's rest-pose world (model-space) rotation, by plain forward kinematics."""
    chain = []
    b = foot
    while b >= 0:
        chain.append(b)
        b = int(skeleton.parents[b])
    q = IDENTITY
    for b in reversed(chain):
        q = qmul(q, qnormalize(tuple(float(c) for c in skeleton.rest_rotations[b])))
    return q


def leg_frame(terrain, up, eps, soften, parents, lp, lr, root_position, root_rotation, leg,
              has2, has1, p2, p1, axis, rest_foot_world):
    """One leg of one character.  ``lp`` / ``lr``: the animated local pose (sequences of
    float tuples); ``leg``: (thigh, shin, foot) bone indices; ``p2`` / ``p1``: dicts of
    offset, distance_min, distance_max, strength, limit; ``axis``: the explicit 1BSA axis or
    None for the default.  Returns a dict of the leg's results and written rotations
    (``"a"``, ``"b"``, ``"c"``: new local rotations, present where written)."""
    ia, ib, ic = leg
    wp, wr = forward_kinematics(parents, lp, lr, root_position, root_rotation)
    A, B, C = wp[ia], wp[ib], wp[ic]
    limb2 = _length(sub(B, A)) + _length(sub(C, B))
    if has2:
        top, limb, prm = A, limb2, p2
    else:
        top, limb, prm = B, _length(sub(C, B)), p1
    if not limb > 1e-6:
        limb = 1.0
    hit, surface, normal, influence = _contact(terrain, top, C, limb, prm["offset"],
                                               prm["distance_min"], prm["distance_max"], up)
    off = prm["offset"] if hit else 0.0
    out = {"hit": hit, "normal": normal, "point": add(surface, scale(normal, off)),
           "inf2": influence, "inf1": 0.0, "w2": 0.0, "w1": 0.0, "written2": False,
           "written1": False, "clamped": False}

    # two-bone IK to the contact point, each bone's change clamped to the limit
    a_old, b_old = qnormalize(lr[ia]), qnormalize(lr[ib])
    a_new, b_new = a_old, b_old
    if has2:
        w2 = p2["strength"] * influence * (1.0 if limb2 > 1e-6 else 0.0)
        out["w2"] = w2
        sa, sb, status = solve_limb(A, B, C, out["point"], eps, wr[ia], wr[ib], a_old, b_old,
                                    weight=w2, soften=soften)
        if hit and w2 > 0.0 and not status & NON_FINITE:
            a_new, ca = clamp_delta(a_old, sa, p2["limit"])
            b_new, cb = clamp_delta(b_old, sb, p2["limit"])
            out["a"], out["b"] = a_new, b_new
            out["written2"] = True
            out["clamped"] = ca or cb
    if not has1:
        return out

    # the moved leg: A's world rotation, the knee, B's world rotation, the foot
    if out["written2"]:
        a_par = wr[parents[ia]] if parents[ia] >= 0 else qnormalize(root_rotation)
        a_world = qmul(a_par, a_new)
        knee = add(A, _rotate(a_world, lp[ib]))
        b_world = qmul(a_world, b_new)
        foot = add(knee, _rotate(b_world, lp[ic]))
    else:
        knee, b_world, foot = B, wr[ib], C
    length = _length(sub(foot, knee))
    ok = length > 1e-6
    if has2:
        if hit:
            hover = dot(sub(foot, surface), normal) - p1["offset"]
            infl1 = contact_influence(hover, length if ok else 1.0, p1["distance_min"],
                                      p1["distance_max"])
        else:
            infl1 = 0.0
    else:
        infl1 = influence
    w1 = p1["strength"] * (1.0 if ok else 0.0) * infl1
    out["inf1"], out["w1"] = infl1, w1
    if axis is None:
        # world up in model space, then in the foot's rest frame
        model_up = _rotate(qconj(qnormalize(root_rotation)), up)
        axis = _rotate(qconj(rest_foot_world), model_up)
    if hit and w1 > 0.0:
        c_old = qnormalize(lr[ic])
        out["c"] = align_bone(c_old, axis, normal, w1, min(p1["limit"], math.pi), b_world)
        out["written1"] = True
    return out


def _solver_params(table, i, leg):
    return {f: float(getattr(table, f)[i, leg])
            for f in ("offset", "distance_min", "distance_max", "strength", "limit")}


def crowd_frame(crowd):
    """One frame of ``crowd`` (a :class:`~meep_ik.crowd.Crowd`) by the reference, reading its
    tables and terrain and writing nothing to it.  Returns :class:`CrowdFrame`."""
    sk = crowd.skeleton
    m = len(crowd)
    legs = [tuple(int(b) for b in row) for row in crowd.leg_bones]
    L = len(legs)
    parents = [int(p) for p in sk.parents]
    # which solvers each leg has (the flags given to Crowd(two_bone=, one_bone=))
    has2 = [bool(x) for x in crowd._rig.has2]
    has1 = [bool(x) for x in crowd._rig.has1]
    up = tuple(float(c) for c in crowd.up)
    terrain = crowd.terrain
    rest_feet = [_rest_foot_world(sk, leg[2]) for leg in legs]

    rotations = np.array(crowd.pose_rotations, np.float64)      # out of view: untouched
    positions = np.array(crowd.pose_positions, np.float64)
    hit = np.zeros((m, L), np.bool_)
    point = np.zeros((m, L, 3))
    normal = np.zeros((m, L, 3))
    inf2 = np.zeros((m, L))
    inf1 = np.zeros((m, L))
    w2 = np.zeros((m, L))
    w1 = np.zeros((m, L))
    written2 = np.zeros((m, L), np.bool_)
    clamped = np.zeros((m, L), np.bool_)
    written1 = np.zeros((m, L), np.bool_)
    for i in range(m):
        if not crowd.in_view[i]:
            continue
        lp = [tuple(float(c) for c in row) for row in crowd.animated_positions[i]]
        lr = [tuple(float(c) for c in row) for row in crowd.animated_rotations[i]]
        out_rot = list(lr)
        positions[i] = lp
        if terrain is not None:
            root_p = tuple(float(c) for c in crowd.root_positions[i])
            root_r = tuple(float(c) for c in crowd.root_rotations[i])
            for k, leg in enumerate(legs):
                axis = None
                if has1[k] and not crowd.one_bone.default_axis[i, k]:
                    axis = tuple(float(c) for c in crowd.one_bone.axis[i, k])
                r = leg_frame(terrain, up, float(crowd.eps), float(crowd.soften), parents, lp, lr,
                              root_p, root_r, leg, has2[k], has1[k],
                              _solver_params(crowd.two_bone, i, k),
                              _solver_params(crowd.one_bone, i, k), axis, rest_feet[k])
                hit[i, k] = r["hit"]
                point[i, k] = r["point"]
                normal[i, k] = r["normal"]
                inf2[i, k], inf1[i, k] = r["inf2"], r["inf1"]
                w2[i, k], w1[i, k] = r["w2"], r["w1"]
                written2[i, k], written1[i, k] = r["written2"], r["written1"]
                clamped[i, k] = r["clamped"]
                for key, bone in zip("abc", leg):
                    if key in r:
                        out_rot[bone] = r[key]
        rotations[i] = out_rot
    return CrowdFrame(rotations, positions, hit, point, normal, inf2, w2, written2, clamped,
                      inf1, w1, written1)
